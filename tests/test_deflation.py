"""Deflation of small stiff clusters (simulate.deflation): which clusters, a symmetric positive definite
preconditioner around Jacobi and the multigrid cycle, the same answer, and fewer iterations on hinged clusters."""

import numpy as np
import pytest
import warp as wp

from simulate import multigrid as mg
from simulate.deflation import DeflatedPreconditioner, build_deflation, stiff_clusters, stiff_components
from simulate.kernels.pcg import PCG, JacobiPreconditioner
from simulate.model import Material, Model
from simulate.operator import ElementData, WarpedStiffnessOperator
from simulate.preconditioner import MultigridPreconditioner
from simulate.voxel_mesh import voxel_hex_mesh

SPACING = np.array([0.01, 0.01, 0.01])
SOFT, STIFF = 1e3, 1e9  # contrast 1e6, as white matter in CSF


def _hinged_labels(n=12) -> np.ndarray:
    """A soft block on a stiff slab (z = 0..2) and, above it, chains of stiff single voxels along diagonals: each
    voxel touches the next only by an edge (the hinges of a segmentation), each chain a soft mechanism."""
    lab = np.ones((n, n, n), np.int32)
    lab[:, :, :2] = 2
    t = np.arange(2, n - 2)
    for z in (3, 5, 7, 9):
        lab[t, t, z] = 2
        lab[t, n - 1 - t, z] = 2
    return lab


def _model(lab, nu=0.45) -> Model:
    mesh = voxel_hex_mesh(lab, SPACING, np.zeros(3), np.eye(3), {1: 0, 2: 1})
    mats = (Material("soft", 1, SOFT, nu, 1000.0), Material("stiff", 2, STIFF, nu, 1000.0))
    return Model(mesh=mesh, materials=mats)


def _mask(model) -> np.ndarray:
    """Clamped at z = 0 (the slab is held; the single voxels are not)."""
    mask = np.ones((model.mesh.n_nodes, 3))
    mask[model.mesh.nodes[:, 2] < 1e-9] = 0.0
    return mask


def _moduli(model):
    return np.array([m.E for m in model.materials])


def test_the_clusters_are_the_face_connected_stiff_pieces_next_to_soft_tissue():
    lab = np.ones((6, 6, 6), np.int32)
    lab[1, 1, 1] = 2
    lab[2, 2, 1] = 2  # shares an edge with (1, 1, 1): a cluster of its own
    lab[4, 4, 3:5] = 2  # two voxels sharing a face: one cluster
    model = _model(lab)
    mesh = model.mesh
    clusters = stiff_clusters(mesh.hexes, mesh.material, _moduli(model), mesh.n_nodes)
    assert sorted(len(c) for c in clusters) == [1, 1, 2]
    assert all((mesh.material[c] == 1).all() for c in clusters)
    # 99x softer neighbours only: no cluster; a size limit when asked
    mats = (Material("soft", 1, STIFF / 99.0, 0.3, 1000.0), Material("stiff", 2, STIFF, 0.3, 1000.0))
    assert stiff_clusters(mesh.hexes, mesh.material, np.array([m.E for m in mats]), mesh.n_nodes) == []
    assert sorted(len(c) for c in stiff_clusters(mesh.hexes, mesh.material, _moduli(model), mesh.n_nodes,
                                                 max_elements=1)) == [1, 1]


def test_the_components_updated_after_cuts_give_the_clusters_found_anew():
    """StiffComponents.after_cut (a cut's local update: the softest moduli at the cloned nodes, the components
    holding a cut element split anew) against stiff_components of each cut mesh: the same clusters in the same
    order and the same softest moduli, for cuts that split the stiff slab into fragments, cut between a chain's
    hinged voxels, and miss every stiff element."""
    from simulate import cutting as ct
    from tests.test_hierarchy_patch import _square

    n = 12
    lab = _hinged_labels(n)
    lab[2:10, 2:10, 2] = 2  # a stiff plate on the slab, one voxel thick, face-connected to it
    model = _model(lab)
    mesh = model.mesh
    components = stiff_components(mesh.hexes, mesh.material, _moduli(model), mesh.n_nodes)
    h = SPACING[0]
    cuts = [_square(0, 4.0 * h, hi=(1.0, 0.1)),  # through the slab and the plate, on a lattice plane: fragments
            _square(1, 6.0 * h, lo=(-1.0, -1.0), hi=(4.0 * h, 0.1)),  # across the first, down to the slab's base
            _square(2, 10.5 * h, lo=(0.0, 0.0), hi=(0.05, 0.05)),  # through the top chains' layer only
            _square(2, 11.5 * h, lo=(0.0, 0.0), hi=(0.02, 0.02))]  # soft material only
    sizes_seen = []
    for triangles in cuts:
        found = ct.find_cut(mesh, triangles)
        cloning = ct.clone_nodes(mesh.hexes, mesh.n_nodes, found)
        model = ct.cut_model(model, cloning)
        mesh = model.mesh
        components = components.after_cut(mesh.hexes, cloning.node_parent)
        fresh = stiff_components(mesh.hexes, mesh.material, _moduli(model), mesh.n_nodes)
        assert np.array_equal(components.softest, fresh.softest)
        assert components.smallest() == fresh.smallest() == min(len(c) for c in fresh.clusters())
        for limit in (None, 64):
            got, expected = components.clusters(limit), fresh.clusters(limit)
            assert len(got) == len(expected)
            assert all(np.array_equal(a, b) for a, b in zip(got, expected, strict=True))
        sizes_seen.append(sorted(len(c) for c in fresh.clusters()))
    assert sizes_seen[0] != sizes_seen[1]  # the cuts did split stiff clusters


class _Problem:
    def __init__(self, model, mask):
        mesh = model.mesh
        mass = model.lumped_mass()
        dev = "cpu"
        self.data = ElementData(wp.float64, dev, wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device=dev),
                                wp.array(mesh.material.astype(np.int32), dtype=wp.int32, device=dev), mesh.scale,
                                model.reference_stiffness(), mass, model.constraints, 0.0, 1.0)
        self.mask = self.data.vec3(mask)
        self.A = WarpedStiffnessOperator(self.data, self.mask)
        inv = self.data.vec3(np.ones((mesh.n_nodes, 3)))
        self.data.jacobi_inverse(self.mask, inv)
        self.jacobi = JacobiPreconditioner(inv)
        self.n = mesh.n_nodes
        self.space = build_deflation(mesh.nodes, mesh.hexes, mesh.material, _moduli(model), mask, None, self.host_apply)
        H = mg.build_hierarchy(mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale,
                               model.reference_stiffness(), mass, mask, None, 0.0, 1.0)
        self.mg = MultigridPreconditioner(H, self.A, self.jacobi, wp.float64, dev)

    def host_apply(self, x):
        out = self.data.vec3(np.zeros((self.n, 3)))
        self.A.apply(self.data.vec3(x), out)
        return out.numpy()

    def apply(self, M, r):
        z = self.data.vec3(np.zeros((self.n, 3)))
        M.apply(self.data.vec3(r), z)
        return z.numpy()

    def solve(self, M, b, tol=1e-8, maxiter=20000):
        x = self.data.vec3(np.zeros((self.n, 3)))
        res = PCG(self.n, wp.float64, "cpu").solve(self.A.apply, M, self.data.vec3(b), x, tol, maxiter)
        return x.numpy(), res


@pytest.fixture(scope="module")
def hinged():
    model = _model(_hinged_labels())
    return model, _Problem(model, _mask(model))


def test_the_deflation_space_holds_each_clusters_rigid_motions(hinged):
    model, p = hinged
    space = p.space
    # the slab and the chains' voxels (where two chains cross, four voxels share faces: one cluster)
    assert space.n_vectors == 6 * space.n_clusters
    assert sorted(space.cluster_elements) == [1] * 48 + [4] * 4 + [12 * 12 * 2]
    Z = space.Z.toarray()
    G = Z.T @ Z  # orthonormal per cluster (clusters share hinge nodes); the clamped slab keeps six modes
    for c in range(space.n_clusters):
        assert np.allclose(G[6 * c:6 * c + 6, 6 * c:6 * c + 6], np.eye(6), atol=1e-10)
    # a mechanism is in the span exactly: the two end voxels of the lowest chain turning about their hinge
    # edges with the chain's inner voxels at rest (hinge nodes shared by two clusters take half of each)
    mesh = model.mesh
    centre = mesh.nodes[mesh.hexes].mean(axis=1)
    mech = np.zeros((p.n, 3))
    for cell, neighbour in (((2, 2, 3), (3, 3, 3)), ((9, 9, 3), (8, 8, 3))):
        e, f = (int(np.argmin(np.linalg.norm(centre - np.array(c) * SPACING, axis=1))) for c in (cell, neighbour))
        hinge = np.intersect1d(mesh.hexes[e], mesh.hexes[f])
        assert hinge.size == 2  # an edge
        corners = mesh.hexes[e]
        mech[corners] = np.cross([0.0, 0.0, 1.0], mesh.nodes[corners] - mesh.nodes[hinge[0]])
    mech *= _mask(model)
    coef, *_ = np.linalg.lstsq(Z, mech.reshape(-1), rcond=None)
    assert np.abs(mech).max() > 0
    assert np.allclose(Z @ coef, mech.reshape(-1), atol=1e-12 * np.abs(mech).max() + 1e-14)


@pytest.mark.parametrize("inner", ["jacobi", "multigrid"])
def test_the_deflated_preconditioner_is_symmetric_positive_definite(hinged, inner, rng):
    model, p = hinged
    M = DeflatedPreconditioner(p.jacobi if inner == "jacobi" else p.mg, p.space, p.n, wp.float64, "cpu")
    mask = _mask(model)
    for _ in range(3):
        x, y = rng.standard_normal((2, p.n, 3)) * mask
        Mx, My = p.apply(M, x), p.apply(M, y)
        assert abs(np.vdot(y, Mx) - np.vdot(x, My)) <= 1e-10 * np.linalg.norm(Mx) * np.linalg.norm(y)
        assert np.vdot(x, Mx) > 0.0


def test_deflation_gives_the_same_answer_in_far_fewer_iterations(hinged, rng):
    """Measured here (12^3 voxels, 8 hinged single voxels at contrast 1e6, nu 0.45): Jacobi 2,165 -> 284 CG
    iterations, multigrid 104 -> 33; the test asks for a factor 2.5 on each."""
    model, p = hinged
    b = rng.standard_normal((p.n, 3)) * _mask(model)
    results = {}
    for name, inner in (("jacobi", p.jacobi), ("multigrid", p.mg)):
        x0, r0 = p.solve(inner, b)
        x1, r1 = p.solve(DeflatedPreconditioner(inner, p.space, p.n, wp.float64, "cpu"), b)
        assert r0.converged and r1.converged
        assert np.linalg.norm(x1 - x0) <= 1e-5 * np.linalg.norm(x0)
        results[name] = (r0.iterations, r1.iterations)
    print(results)
    for before, after in results.values():
        assert after * 2.5 <= before


def test_the_modes_follow_the_rotations_and_keep_the_iterations(hinged, rng):
    """The whole body turned rigidly (every element's rotation R): the turned problem R b takes the iterations of
    the unturned one (within 10%) once the deflation has turned its modes and probed A_R Z again, and the
    rest-state modes (no refresh) do far worse."""
    from simulate.deflation import DeflatedPreconditioner as Deflated

    model, p = hinged
    b = rng.standard_normal((p.n, 3)) * _mask(model)
    base = p.solve(Deflated(p.jacobi, p.space, p.n, wp.float64, "cpu"), b)[1].iterations
    R = np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])  # about 1.2 rad
    p.data.R.assign(np.tile(R, (model.mesh.n_elements, 1, 1)))
    inv = p.data.vec3(np.ones((p.n, 3)))
    p.data.jacobi_inverse(p.mask, inv)
    jacobi = JacobiPreconditioner(inv)
    stale = Deflated(jacobi, p.space, p.n, wp.float64, "cpu")  # no product given: the rest-state modes
    fresh = Deflated(jacobi, p.space, p.n, wp.float64, "cpu", apply_current=p.host_apply)
    fresh.update_rotations(p.data.R)
    assert fresh.refreshes == 1
    fresh.update_rotations(p.data.R)
    assert fresh.refreshes == 1  # unchanged rotations: nothing probed again
    turned_b = b @ R.T
    r_fresh = p.solve(fresh, turned_b)[1]
    # (point Jacobi itself is not rotation invariant: diag(R K R^T) is not R diag(K) R^T)
    assert r_fresh.converged and abs(r_fresh.iterations - base) <= 0.1 * base
    # measured: 288 unturned, 303 turned and refreshed, not converged in 20,000 with the stale modes
    r_stale = p.solve(stale, turned_b, maxiter=3 * r_fresh.iterations)[1]
    assert not r_stale.converged
    # a further turn is seen (the rotations read back are a copy, not a view of the device array: on the CPU a
    # view made every later state look like the last refreshed one, and nothing was probed again)
    p.data.R.assign(np.tile(R @ R, (model.mesh.n_elements, 1, 1)))
    fresh.update_rotations(p.data.R)
    assert fresh.refreshes == 2
    p.data.R.assign(np.tile(np.eye(3), (model.mesh.n_elements, 1, 1)))
    p.data.jacobi_inverse(p.mask, p.jacobi.inv_diag)
