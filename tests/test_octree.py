"""Material-aware octree domains: coverage, 2:1 balance, hanging-node constraints, the patch test across
two and three levels, and agreement with the uniform grid on the same voxels."""

import numpy as np
import pytest

from conftest import constant_strain_stress, random_rotation, test_devices
from simulate.boundary import prescribed_on_hull
from simulate.model import Material, Model
from simulate.octree import FACE_AND_EDGE_OFFSETS, OctreeError, decompose, leaf_levels, octree_hex_mesh
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.stress import element_stress

STATIC64 = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-13,
                          max_iterations=20000, precision="float64")


def _two_materials(n=16):
    """A cube of material 0 with a smaller cube of material 1 in one corner (voxel units)."""
    mat = np.zeros((n, n, n), np.int32)
    mat[: n // 4, : n // 4, : n // 4] = 1
    return mat


def _octree(mat, max_level=3, spacing=(1e-3, 1e-3, 1e-3), direction=None, origin=(0, 0, 0), refine=None):
    direction = np.eye(3) if direction is None else direction
    return octree_hex_mesh(mat, mat + 1, np.asarray(spacing), np.asarray(origin, float), direction, max_level,
                           refine=refine)


def test_leaves_cover_exactly_the_labelled_voxels_and_never_straddle_materials():
    rng = np.random.default_rng(0)
    mat = _two_materials(32)
    mat[tuple(rng.integers(0, 32, size=(3, 4)))] = -1  # a few scattered void voxels
    mat[26:, 26:, :] = -1
    om = _octree(mat, max_level=3)
    m = om.mesh
    covered = np.zeros(mat.shape, np.int32)
    origins = m.node_grid_index[m.hexes[:, 0]]  # node 0 of the VTK order is the leaf's lattice origin
    for o, lev, sub in zip(origins, m.level, om.subdomain, strict=True):
        s = 1 << int(lev)
        block = (slice(o[0], o[0] + s), slice(o[1], o[1] + s), slice(o[2], o[2] + s))
        covered[block] += 1
        assert np.all(om.subdomains.ids[block] == sub)  # one sub-domain, so one material
    assert np.array_equal(covered, (mat >= 0).astype(np.int32))  # every labelled voxel once, no void
    assert (8.0 ** m.level.astype(float)).sum() == (mat >= 0).sum()
    assert set(np.unique(m.level).tolist()) == {0, 1, 2, 3}


def test_two_to_one_balance_across_faces_and_edges():
    om = _octree(_two_materials(32), max_level=4)
    lv = np.full((32, 32, 32), -1)
    m = om.mesh
    origins = m.node_grid_index[m.hexes[:, 0]]
    for o, lev in zip(origins, m.level, strict=True):
        s = 1 << int(lev)
        lv[o[0]:o[0] + s, o[1]:o[1] + s, o[2]:o[2] + s] = lev
    for off in FACE_AND_EDGE_OFFSETS:
        a = lv[tuple(slice(max(0, o), 32 + min(0, o)) for o in off)]
        b = lv[tuple(slice(max(0, -o), 32 + min(0, -o)) for o in off)]
        both = (a >= 0) & (b >= 0)
        assert np.all(np.abs(a - b)[both] <= 1), off


def test_hanging_nodes_sit_on_edges_and_faces_of_coarser_leaves():
    om = _octree(_two_materials(16), max_level=3)
    c = om.constraints
    counts = np.diff(c.row_ptr)
    assert c.count > 0 and set(np.unique(counts)) >= {2, 4}  # edge and face hanging nodes (plus chains)
    assert np.allclose(np.add.reduceat(c.weight, c.row_ptr[:-1]), 1.0)
    x = om.mesh.nodes
    P = c.matrix(om.mesh.n_nodes)
    assert np.allclose(P @ x, x)  # each hanging node is the interpolation of its masters' positions
    assert not np.isin(c.master, c.node).any()  # masters are independent


def _patch_model(om, E=(1e6, 1e6), nu=(0.3, 0.3)):
    mats = tuple(Material(name=f"m{i}", label=i + 1, E=E[i], nu=nu[i], density=1000.0) for i in range(2))
    return Model(mesh=om.mesh, materials=mats, constraints=om.constraints)


@pytest.mark.parametrize("device", test_devices())
@pytest.mark.parametrize("max_level", [1, 2])
def test_patch_test_exact_with_hanging_nodes(device, max_level, rng):
    # two and three levels on a rotated, anisotropic grid; the linear field on the hull only
    Q = random_rotation(rng)
    mat = _two_materials(16)
    om = _octree(mat, max_level=max_level, spacing=(0.01, 0.007, 0.013), direction=Q, origin=(0.1, -0.2, 0.05))
    assert om.constraints.count > 0 and int(om.mesh.level.max()) == max_level
    model = _patch_model(om)
    A = rng.normal(scale=1e-3, size=(3, 3))
    c = rng.normal(scale=1e-4, size=3)
    exact = model.mesh.nodes @ A.T + c
    sim = Simulation(model, prescribed_on_hull(model.mesh, exact), STATIC64, device=device)
    sim.step()
    u = sim.displacement()
    assert np.max(np.abs(u - exact)) <= 1e-10 * np.max(np.abs(exact))
    sigma = element_stress(model, u, corotational=False)
    want = constant_strain_stress(A)
    assert np.max(np.abs(sigma - want)) <= 1e-9 * np.max(np.abs(want))  # stress output unaffected


def test_small_components_merge_into_their_neighbour_or_drop():
    mat = np.zeros((10, 10, 10), np.int32)
    mat[4, 4, 4] = 1  # a lone voxel of material 1 inside material 0
    mat[0, 0, 0] = 2  # a lone voxel of material 2 in a corner (touches only material 0)
    merged = decompose(mat, min_voxels=2, small="merge")
    assert merged.count == 1 and merged.merged_voxels == 2 and np.all(merged.ids == 0)
    dropped = decompose(mat, min_voxels=2, small="drop")
    assert dropped.ids[4, 4, 4] == -1 and dropped.ids[0, 0, 0] == -1 and dropped.count == 1


def test_subdomain_adjacency_counts_shared_faces():
    mat = np.zeros((4, 4, 4), np.int32)
    mat[2:] = 1
    sd = decompose(mat)
    assert sd.count == 2 and sd.adjacency.tolist() == [[0, 1]] and sd.interface_faces.tolist() == [16]
    mat[:, :, 0] = -1
    mat[0, 0, 1] = 1  # a second, separate piece of material 1
    sd = decompose(mat)
    assert sd.count == 3 and sorted(sd.voxels.tolist()) == [1, 23, 24]


def test_max_level_larger_than_the_volume_is_an_error():
    with pytest.raises(OctreeError, match="use at most 3"):
        leaf_levels(np.zeros((8, 8, 6), np.int32), 4)


def test_a_single_voxel_is_one_level_0_element():
    mat = np.full((3, 3, 3), -1, np.int32)
    mat[1, 1, 1] = 0
    om = _octree(mat, max_level=1)
    assert om.mesh.n_elements == 1 and om.mesh.level.tolist() == [0] and om.constraints.count == 0


@pytest.mark.parametrize("device", test_devices())
def test_octree_cantilever_matches_uniform_grid(device):
    from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, resolve
    from simulate.voxel_mesh import voxel_hex_mesh

    mat = np.zeros((48, 16, 16), np.int32)
    mat[:, :, 8:] = 1  # two layers, stiff on top
    spacing = np.full(3, 0.004)
    mats = (Material("soft", 1, 1e7, 0.3, 1000.0), Material("stiff", 2, 3e8, 0.3, 1000.0))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -1e4)),))
    settings = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-11,
                              max_iterations=20000, precision="float64")

    def solve(model):
        sim = Simulation(model, resolve(model.mesh, bc, model.lumped_mass()), settings, device=device)
        sim.step()
        return sim.displacement()

    uniform = Model(voxel_hex_mesh(mat + 1, spacing, np.zeros(3), np.eye(3), {1: 0, 2: 1}), mats)
    om = octree_hex_mesh(mat, mat + 1, spacing, np.zeros(3), np.eye(3), max_level=2)
    octree = Model(om.mesh, mats, constraints=om.constraints)
    assert octree.mesh.n_elements < 0.7 * uniform.mesh.n_elements
    u_uni, u_oct = solve(uniform), solve(octree)
    # compare at the octree's nodes (all are uniform-grid nodes too)
    key = {tuple(g): i for i, g in enumerate(uniform.mesh.node_grid_index)}
    idx = np.array([key[tuple(g)] for g in octree.mesh.node_grid_index])
    err = np.linalg.norm(u_oct - u_uni[idx]) / np.linalg.norm(u_uni[idx])
    assert err < 0.05, err  # coarser interior elements are stiffer; measured ~1e-2 (benchmarks/RESULTS.md)
