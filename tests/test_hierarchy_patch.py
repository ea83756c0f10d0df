"""A cut patches the multigrid hierarchy locally (simulate.hierarchy_patch): the patched hierarchy must span the
same coarse spaces with the same Galerkin operators as one built anew on the cut model, never glue pieces the
cut separated, and precondition the run after the cut as well."""

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

from simulate import cutting as ct
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, resolve
from simulate import hierarchy_patch
from simulate.hierarchy_patch import patch_hierarchy
from simulate.model import Material, Model
from simulate.multigrid import assembled_operator, build_hierarchy
from simulate.octree import octree_hex_mesh
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.voxel_mesh import voxel_hex_mesh

H = 0.01
C_MASS, C_STIFF = 1.0, 1e-4  # a dynamic step's operator: c_mass M + c_stiff K
HELD = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))


def _layered(n: int) -> Model:
    labels = np.ones((n, n, n), np.int32)
    labels[:, :, ::4] = 2  # one-voxel stiff layers, contrast 1e3
    mesh = voxel_hex_mesh(labels, np.full(3, H), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    return Model(mesh, (Material("soft", 1, 1e5, 0.4, 1000.0), Material("stiff", 2, 1e8, 0.3, 1500.0)))


def _square(axis: int, at: float, lo=(-1.0, -1.0), hi=(1.0, 1.0)) -> np.ndarray:
    """Two triangles spanning [lo, hi] in the plane x_axis = at."""
    others = [d for d in range(3) if d != axis]

    def point(a, b):
        p = np.zeros(3)
        p[axis], p[others[0]], p[others[1]] = at, a, b
        return p

    a, b, c, d = point(lo[0], lo[1]), point(hi[0], lo[1]), point(hi[0], hi[1]), point(lo[0], hi[1])
    return np.array([[a, b, c], [a, c, d]])


def _arguments(model: Model):
    mesh = model.mesh
    c = model.constraints
    mass = model.lumped_mass()
    free = np.asarray(resolve(mesh, HELD, mass).free_mask, np.float64).copy()
    C = c.matrix(mesh.n_nodes) if c.count else None
    if c.count:
        free[c.node] = 0.0  # hanging DoFs are not solved for; their masses sit on their masters
        mass = C.T @ mass
    return (mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(), mass, free, C,
            C_MASS, C_STIFF)


def _fine_space(h, levels: int):
    """The coarse correction of ``levels`` levels down in fine DoFs: (P A_l^+ P^T-free forms) P A_l P^T and P P^T."""
    P = h.prolongations[0]
    for k in range(1, levels):
        P = P @ h.prolongations[k]
    A = h.operators[levels - 1]
    return (P @ A @ P.T).tocsr(), (P @ P.T).tocsr()


def _rebuilt(model, patched, smooth: bool, **kw):
    """The hierarchy built anew on ``model``, with the patched one's smoothing weights (a patch keeps them)."""
    return build_hierarchy(*_arguments(model), smooth=smooth, smoothing_weights=patched.smoothing if smooth else (),
                           **kw)


def _assert_same_hierarchy(patched, rebuilt, model):
    assert patched is not None
    assert patched.level_nodes() == rebuilt.level_nodes()
    assert patched.smoothing == rebuilt.smoothing
    for levels in range(1, rebuilt.n_levels):
        (Fp, Sp), (Fr, Sr) = _fine_space(patched, levels), _fine_space(rebuilt, levels)
        assert abs(Fp - Fr).max() <= 1e-12 * abs(Fr).max(), levels
        assert abs(Sp - Sr).max() <= 1e-14, levels
    # and level 1 is the Galerkin product of the cut model's assembled fine operator
    a = _arguments(model)
    A0 = assembled_operator(a[1], a[2], a[3], a[4], a[5], a[6], a[7], C_MASS, C_STIFF)
    P = patched.prolongations[0]
    if patched.smoothing[0]:  # smoothed aggregation's P_s = (I - omega D^-1 A) P, D the point diagonal
        d = A0.diagonal()
        dinv = np.divide(1.0, d, out=np.ones_like(d), where=d > 0)
        P = P - patched.smoothing[0] * (sparse.diags(dinv) @ (A0 @ P))
    G = (P.T @ A0 @ P).tocsr()
    live = G.diagonal() > 0
    diff = (patched.operators[0] - G).tocsr()[live][:, live]
    assert abs(diff).max() <= 1e-12 * abs(G).max()


def _cut(model, triangles):
    found = ct.find_cut(model.mesh, triangles)
    cloning = ct.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
    return ct.cut_model(model, cloning), cloning, found


@pytest.mark.parametrize("smooth", [False, True], ids=["trilinear", "smoothed"])
def test_cut_after_cut_the_patched_hierarchy_is_the_one_built_anew(smooth):
    n = 12
    model = _layered(n)
    h = build_hierarchy(*_arguments(model), smooth=smooth)
    assert bool(h.smoothing[0]) == smooth
    cuts = [_square(0, (n // 2 + 0.5) * H),  # through the middle of a row of cells, all the way: two pieces
            _square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)),  # partial, meeting the first
            _square(1, (n // 3 + 1.5) * H, lo=((n // 4) * H, -1.0))]  # a second partial one beside it
    for triangles in cuts:
        cut, cloning, found = _cut(model, triangles)
        assert found.n_cut > 0 and cloning.n_clones > 0
        patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut))
        _assert_same_hierarchy(patched, _rebuilt(cut, patched, smooth), cut)
        model, h = cut, patched


@pytest.mark.parametrize("smooth", [False, True], ids=["trilinear", "smoothed"])
def test_the_levels_below_level_1_are_patched_too(smooth, monkeypatch):
    """Four levels (a coarsest level of at most 60 nodes, before the cuts and after): every level's coarsening
    and operator patched, none built anew, and still the hierarchy built anew on the cut model."""
    n = 12
    model = _layered(n)
    h = build_hierarchy(*_arguments(model), smooth=smooth, coarsest_nodes=60)
    assert h.n_levels >= 4 and len(h.coarsenings) == h.n_levels - 2

    def built_anew(*args, **kw):
        raise AssertionError("a level below level 1 was built anew")

    monkeypatch.setattr(hierarchy_patch, "galerkin_levels", built_anew)
    for triangles in (_square(0, (n // 2 + 0.5) * H),  # all the way through: two pieces on every level
                      _square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H))):
        cut, cloning, found = _cut(model, triangles)
        patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut), coarsest_nodes=60)
        _assert_same_hierarchy(patched, _rebuilt(cut, patched, smooth, coarsest_nodes=60), cut)
        assert len(patched.coarsenings) == patched.n_levels - 2
        model, h = cut, patched


@pytest.mark.parametrize("smooth", [False, True], ids=["trilinear", "smoothed"])
def test_an_octree_with_hanging_nodes_is_patched_as_it_is_built(smooth):
    lab = np.ones((16, 8, 8), np.int32)
    lab[:, :, 5:] = 2
    refine = np.zeros(lab.shape, bool)
    refine[5:11] = True  # the blade's path at level 0, coarse elements and hanging nodes around it
    om = octree_hex_mesh(lab - 1, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=2, refine=refine)
    model = Model(om.mesh, (Material("a", 1, 1e5, 0.3, 1000.0), Material("b", 2, 1e8, 0.3, 1500.0)),
                  constraints=om.constraints)
    assert model.constraints.count > 0 and model.mesh.level.max() > 0
    h = build_hierarchy(*_arguments(model), smooth=smooth)
    cut, cloning, found = _cut(model, _square(0, 7.7 * H, hi=(1.0, 0.055)))
    assert found.n_cut > 0 and found.coarse_crossed.size == 0
    patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut))
    _assert_same_hierarchy(patched, _rebuilt(cut, patched, smooth), cut)


def test_a_patched_hierarchy_never_glues_the_pieces_a_cut_separates():
    n = 12
    model = _layered(n)
    h = build_hierarchy(*_arguments(model))
    cut, cloning, _ = _cut(model, _square(0, (n // 2 + 0.5) * H))  # through cells, all the way
    patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut))
    hexes = cut.mesh.hexes
    E = hexes.shape[0]
    adj = sparse.coo_matrix((np.ones(E * 8), (np.repeat(np.arange(E), 8), hexes.reshape(-1))),
                            shape=(E, cut.mesh.n_nodes)).tocsr()
    count, piece_of_element = csgraph.connected_components(adj @ adj.T, directed=False)
    assert count == 2
    piece_of_node = np.zeros(cut.mesh.n_nodes, np.int64)
    piece_of_node[hexes.reshape(-1)] = np.repeat(piece_of_element, 8)
    # every coarse node of every level draws on fine nodes of one piece only
    W = patched.weights[0].tocsc()
    for k in range(1, patched.n_levels):
        for col in range(W.shape[1]):
            rows = W.indices[W.indptr[col]:W.indptr[col + 1]]
            assert np.unique(piece_of_node[rows]).size <= 1, (k, col)
        if k < len(patched.weights):
            W = (W @ patched.weights[k]).tocsc()


def test_the_run_after_a_cut_preconditions_as_well_as_one_built_anew():
    n = 12
    model = _layered(n)
    settings = SolverSettings(analysis="dynamic", corotational=True, dt=1e-3, steps=4, precision="float64",
                              tolerance=1e-8, preconditioner="multigrid")
    sim = Simulation(model, resolve(model.mesh, HELD, model.lumped_mass()), settings, device="cpu")
    sim.step()
    cut, cloning, _ = _cut(model, _square(0, (n // 2 + 0.5) * H, hi=(1.0, 0.07)))
    boundary = resolve(cut.mesh, HELD, cut.lumped_mass())
    after = Simulation.continued_after_cut(sim, cut, boundary, cloning.node_parent)
    fresh = Simulation(cut, boundary, settings, device="cpu")
    fresh.restore(sim.step_index, sim.time, sim.external_work, sim.displacement()[cloning.node_parent],
                  sim.velocity()[cloning.node_parent], guess=sim.solver_guess()[cloning.node_parent])
    assert after.hierarchy.fine_coarsening.coarse.n_nodes == fresh.hierarchy.fine_coarsening.coarse.n_nodes
    # the smoother's bound: Lanczos from the cut's nodes, never below the bound before it, near a fresh one
    assert after.fine_smoother_bound >= sim.fine_smoother_bound
    assert after.fine_smoother_bound == pytest.approx(fresh.fine_smoother_bound, rel=0.05)
    a, b = after.step(), fresh.step()
    assert a.converged and b.converged
    assert abs(a.cg_iterations - b.cg_iterations) <= 2, (a.cg_iterations, b.cg_iterations)
    du = np.abs(after.displacement() - fresh.displacement()).max()
    assert du <= 1e-6 * np.abs(fresh.displacement()).max()
