"""A cut patches the multigrid hierarchy locally (simulate.hierarchy_patch): the patched hierarchy must span the
same coarse spaces with the same Galerkin operators as one built anew on the cut model, never glue pieces the
cut separated, and precondition the run after the cut as well."""

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

from simulate import cutting as ct
from simulate import refinement as rf
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, resolve
from simulate import hierarchy_patch
from simulate.hierarchy_patch import patch_hierarchy, with_crack_smoothing
from simulate.refined_hierarchy_patch import patch_refined_hierarchy
from simulate.index_ranges import any_flagged
from simulate.model import Material, Model
from simulate.multigrid import (assembled_operator, build_hierarchy, cell_keys, copied_lattice_nodes,
                                crack_neighbourhood, rotation_map)
from simulate.octree import octree_hex_mesh
from simulate.row_patched import RowPatched, spliced_rows, whole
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
    P = whole(h.prolongations[0])
    for k in range(1, levels):
        P = P @ whole(h.prolongations[k])
    A = whole(h.operators[levels - 1])
    return (P @ A @ P.T).tocsr(), (P @ P.T).tocsr()


def _rebuilt(model, patched, smooth: bool, **kw):
    """The hierarchy built anew on ``model``, with the patched one's smoothing weights (a patch keeps them)."""
    return build_hierarchy(*_arguments(model), smooth=smooth, smoothing_weights=patched.smoothing if smooth else (),
                           **kw)


def _probed_space(h, levels: int, X: np.ndarray):
    """(P A_l P^T X, P P^T X): :func:`_fine_space` applied to the columns of X, for meshes too large for it."""
    Ps = [whole(h.prolongations[k]) for k in range(levels)]
    Y = X
    for P in Ps:
        Y = P.T @ Y
    F, S = whole(h.operators[levels - 1]) @ Y, Y
    for P in reversed(Ps):
        F, S = P @ F, P @ S
    return F, S


def _assert_same_hierarchy(patched, rebuilt, model, probes: int = 0):
    """``probes``: compare the coarse spaces on that many random fine vectors, not as matrices (large meshes)."""
    assert patched is not None
    # the rotation map, spliced in the rows of the coarse nodes the cut touched, is the one listed whole
    rows, elements = rotation_map(patched.fine_coarsening)
    assert np.array_equal(patched.rotation_rows, rows) and np.array_equal(patched.rotation_elements, elements)
    assert patched.level_nodes() == rebuilt.level_nodes()
    assert patched.smoothing == rebuilt.smoothing
    # the cell keys each coarsening carries through the patch are those of its fine lattice as it is now
    lattice = patched.fine_lattice
    for step in (patched.fine_coarsening, *patched.coarsenings):
        assert step.cell_key is not None
        assert np.array_equal(step.cell_key, cell_keys(lattice.origin, step.cell, lattice.size < step.cell))
        lattice = step.coarse
    X = np.random.default_rng(0).standard_normal((patched.prolongations[0].shape[0], probes))
    for levels in range(1, rebuilt.n_levels):
        if probes:
            (Fp, Sp), (Fr, Sr) = _probed_space(patched, levels, X), _probed_space(rebuilt, levels, X)
            assert abs(Sp - Sr).max() <= 1e-14 * abs(Sr).max(), levels
        else:
            (Fp, Sp), (Fr, Sr) = _fine_space(patched, levels), _fine_space(rebuilt, levels)
            assert abs(Sp - Sr).max() <= 1e-14, levels
        assert abs(Fp - Fr).max() <= 1e-12 * abs(Fr).max(), levels
    # and level 1 is the Galerkin product of the cut model's assembled fine operator
    a = _arguments(model)
    A0 = assembled_operator(a[1], a[2], a[3], a[4], a[5], a[6], a[7], C_MASS, C_STIFF)
    P = whole(patched.prolongations[0])
    if patched.smoothing[0]:  # smoothed aggregation's P_s = (I - omega D^-1 A) P, D the point diagonal
        d = A0.diagonal()
        dinv = np.divide(1.0, d, out=np.ones_like(d), where=d > 0)
        P = P - patched.smoothing[0] * (sparse.diags(dinv) @ (A0 @ P))
    G = (P.T @ A0 @ P).tocsr()
    live = G.diagonal() > 0
    diff = (whole(patched.operators[0]) - G).tocsr()[live][:, live]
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


def _assert_crack_smoothed(patched, model, rings: int):
    """``patched`` smooths its fine transfer at the nodes a cut copied and ``rings`` rings around them, P_s =
    (I - omega S D^-1 A) P with A the cut model's assembled operator, and every level is the Galerkin product of
    the one above through its transfer."""
    mesh = model.mesh
    core = copied_lattice_nodes(mesh.node_grid_index)
    assert core.size > 0 and np.array_equal(patched.crack_core, core)
    S = crack_neighbourhood(core, mesh.hexes, rings, mesh.n_nodes)
    assert np.array_equal(patched.fine_smoothing_nodes, S) and 0 < S.sum() < mesh.n_nodes
    a = _arguments(model)
    A0 = assembled_operator(a[1], a[2], a[3], a[4], a[5], a[6], a[7], C_MASS, C_STIFF)
    d = A0.diagonal()
    B = sparse.diags(np.repeat(S, 3) * np.divide(1.0, d, out=np.ones_like(d), where=d > 0)) @ A0
    assert abs(patched.fine_smoothing_matrix - B).max() <= 1e-12 * abs(B).max()
    omega = patched.smoothing[0]
    assert 0.0 < omega <= 4.0 / 3.0  # 4 / (3 lambda_max) of D^-1 A, whose lambda_max is at least 1 (e_i^T D^-1 A e_i)
    P = whole(patched.prolongations[0])
    Ps = P - omega * (B @ P)
    assert abs(Ps - P)[np.repeat(~S, 3)].max() == 0.0  # rows away from the crack stay trilinear
    above = A0
    for level, (Pl, G) in enumerate(zip((Ps, *map(whole, patched.prolongations[1:])), patched.operators,
                                                   strict=True)):
        want = (Pl.T @ above @ Pl).tocsr()
        live = want.diagonal() > 0
        diff = (whole(G) - want).tocsr()[live][:, live]
        assert abs(diff).max() <= 1e-12 * abs(want).max(), level
        above = whole(G)
    assert not any(patched.smoothing[1:])  # the coarse transfers stay trilinear


@pytest.mark.parametrize("octree", [False, True], ids=["voxels", "octree"])
def test_a_cut_smooths_the_fine_transfer_around_the_crack(octree):
    """solver.crack_smoothing: after each cut the fine transfer is smoothed at every node a cut copied so far and
    two rings around them, the levels below are Galerkin products of it, and nothing glues the crack: the
    coarse space still splits where the trilinear patch splits it."""
    if octree:
        lab = np.ones((16, 8, 8), np.int32)
        lab[:, :, 5:] = 2
        refine = np.zeros(lab.shape, bool)
        refine[5:11] = True
        om = octree_hex_mesh(lab - 1, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=2, refine=refine)
        model = Model(om.mesh, (Material("a", 1, 1e5, 0.3, 1000.0), Material("b", 2, 1e8, 0.3, 1500.0)),
                      constraints=om.constraints)
        cuts = [_square(0, 7.7 * H, hi=(1.0, 0.055))]
    else:
        n = 12
        model = _layered(n)
        cuts = [_square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)),  # partial
                _square(1, (n // 3 + 1.5) * H, lo=((n // 4) * H, -1.0)),  # a second partial one beside it
                _square(0, (n // 2 + 0.5) * H)]  # all the way through, meeting both
    h = build_hierarchy(*_arguments(model), coarsest_nodes=60)
    h_trilinear = h
    for triangles in cuts:
        cut, cloning, found = _cut(model, triangles)
        assert found.n_cut > 0 and cloning.n_clones > 0
        patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut), coarsest_nodes=60, crack_rings=2)
        _assert_crack_smoothed(patched, cut, 2)
        h_trilinear = patch_hierarchy(h_trilinear, cloning.node_parent, *_arguments(cut), coarsest_nodes=60)
        assert patched.level_nodes() == h_trilinear.level_nodes()
        assert abs(whole(patched.prolongations[0]) - whole(h_trilinear.prolongations[0])).max() == 0.0
        model, h = cut, patched
    # patched without crack rings, the smoothed hierarchy is not patched at all (the caller builds anew)
    cut, cloning, _ = _cut(model, _square(2, 3.5 * H))
    assert patch_hierarchy(h, cloning.node_parent, *_arguments(cut), coarsest_nodes=60) is None
    # built anew on the cut model (after a refinement, or a cut no patch takes): smoothed as the patches left it
    anew = with_crack_smoothing(build_hierarchy(*_arguments(model), coarsest_nodes=60), *_arguments(model), 2,
                                coarsest_nodes=60)
    _assert_crack_smoothed(anew, model, 2)
    assert anew.level_nodes() == h.level_nodes()


def test_the_device_transfer_applies_the_crack_smoothed_prolongation_and_its_transpose():
    """preconditioner.CrackSmoothedTransfer (Warp, float64, CPU) against P_s = (I - omega B) P and P_s^T on the
    host, for a crack-smoothed hierarchy after a cut."""
    import warp as wp

    from simulate.preconditioner import CrackSmoothedTransfer, Transfer

    n = 12
    model = _layered(n)
    h = build_hierarchy(*_arguments(model))
    cut, cloning, _ = _cut(model, _square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)))
    patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut), crack_rings=2)
    P = whole(patched.prolongations[0])
    Ps = P - patched.smoothing[0] * (patched.fine_smoothing_matrix @ P)
    device = wp.get_device("cpu")
    n_fine, n_coarse = P.shape[0] // 3, P.shape[1] // 3
    t = CrackSmoothedTransfer(Transfer(patched.weights[0], patched.fine_mask, np.float64, device),
                              patched.fine_smoothing_matrix, patched.smoothing[0], np.float64, n_fine, wp.vec3d,
                              device)
    rng = np.random.default_rng(1)
    e, r, base = rng.standard_normal(3 * n_coarse), rng.standard_normal(3 * n_fine), rng.standard_normal(3 * n_fine)
    fine = wp.array(base.reshape(-1, 3), dtype=wp.vec3d, device=device)
    t.prolong_add(wp.array(e.reshape(-1, 3), dtype=wp.vec3d, device=device), fine)
    want = base + Ps @ e
    assert abs(fine.numpy().reshape(-1) - want).max() <= 1e-12 * abs(want).max()
    coarse = wp.zeros(n_coarse, dtype=wp.vec3d, device=device)
    t.restrict(wp.array(r.reshape(-1, 3), dtype=wp.vec3d, device=device), coarse)
    want = Ps.T @ r
    assert abs(coarse.numpy().reshape(-1) - want).max() <= 1e-12 * abs(want).max()
    assert abs(Ps - P).max() > 1e-3 * abs(P).max()  # the smoothing does change the transfer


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
    W = whole(patched.weights[0]).tocsc()
    for k in range(1, patched.n_levels):
        for col in range(W.shape[1]):
            rows = W.indices[W.indptr[col]:W.indptr[col + 1]]
            assert np.unique(piece_of_node[rows]).size <= 1, (k, col)
        if k < len(patched.weights):
            W = (W @ whole(patched.weights[k])).tocsc()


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


def _dominant(rng, n: int) -> np.ndarray:
    """Symmetric and strictly diagonally dominant (so definite, whatever rows and columns another replaces)."""
    A = rng.uniform(-1.0, 1.0, (n, n))
    return 0.5 * (A + A.T) + 2.0 * n * np.eye(n)


def test_the_coarsest_inverse_updated_in_the_rows_a_cut_changed_is_the_inverse(rng):
    """S is S_old with rows and columns changed, others appended, and a DoF no fine DoF reaches (zero row) in both:
    the update is dense_spd_inverse(S) to rounding. Changing nothing gives the old inverse; a smaller S, one with
    most rows changed, or an indefinite one is refused (None: the caller inverts anew)."""
    from simulate.multigrid import dense_spd_inverse, updated_spd_inverse

    n_old, n = 60, 66
    S = _dominant(rng, n)
    S_old = S[:n_old, :n_old].copy()
    other = _dominant(rng, n_old)
    moved = np.array([3, 11, 12, 40])  # rows and columns the cut summed anew
    S_old[moved, :] = other[moved, :]
    S_old[:, moved] = other[:, moved]
    for A in (S, S_old):
        A[:, 7] = A[7, :] = 0.0  # dead in both
    inv_old = dense_spd_inverse(S_old)
    updated = updated_spd_inverse(sparse.csr_matrix(S_old), inv_old, sparse.csr_matrix(S))
    expected = dense_spd_inverse(S)
    assert updated is not None and np.array_equal(updated, updated.T)
    assert abs(updated - expected).max() <= 1e-12 * abs(expected).max()
    assert np.all(updated[7] == 0.0) and np.all(updated[:, 7] == 0.0)
    same = updated_spd_inverse(sparse.csr_matrix(S_old), inv_old, sparse.csr_matrix(S_old))
    assert np.array_equal(same, inv_old)
    assert updated_spd_inverse(sparse.csr_matrix(S), expected, sparse.csr_matrix(S_old)) is None  # smaller
    most = S_old + np.diag(np.where(np.arange(n_old) == 7, 0.0, 1.0))  # every live row changed
    assert updated_spd_inverse(sparse.csr_matrix(S_old), inv_old, sparse.csr_matrix(most)) is None
    indefinite = S.copy()
    indefinite[n - 1, n - 1] = -1.0
    assert updated_spd_inverse(sparse.csr_matrix(S_old), inv_old, sparse.csr_matrix(indefinite)) is None


def test_an_update_of_an_ill_conditioned_coarsest_inverse_is_never_worse_than_the_bar(rng):
    """Condition number 1e8, the spectrum spread evenly: the update's downdate (B_RR - B_RO B_OO^-1 B_OR) cancels
    digits, and its probe residual can be many times that of an inverse made anew. The hierarchy's bar (UPDATE_GROWTH
    times the residual of the inverse before) must refuse such an update (None: made anew), never return it."""
    from simulate import multigrid
    from simulate.multigrid import dense_spd_inverse, probe_residual, updated_spd_inverse

    n_old, n = 80, 83
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    S = (Q * np.logspace(-8, 0, n)) @ Q.T
    S = 0.5 * (S + S.T)
    S_old = S[:n_old, :n_old].copy()
    S_old[5, 5] *= 1.5  # one row of it changed by the cut, three appended
    inv_old = dense_spd_inverse(S_old)
    bar = max(multigrid.UPDATE_RESIDUAL, multigrid.UPDATE_GROWTH * probe_residual(sparse.csr_matrix(S_old), inv_old))
    updated = updated_spd_inverse(sparse.csr_matrix(S_old), inv_old, sparse.csr_matrix(S), bar)
    assert updated is None or probe_residual(sparse.csr_matrix(S), updated) <= bar


def test_a_patched_hierarchy_updates_the_coarsest_inverse_of_the_one_before(monkeypatch):
    """Cut after cut, the patched hierarchy's coarsest inverse is the inverse of its coarsest operator, taken by the
    update from the one before (not made anew: updated_spd_inverse accepts the pair) while the coarsest level stays
the same one, made anew when the cut adds a level. The block's coarsest level is
    level 1, where these cuts change a third of the rows: the share allowed is raised to let the update run."""
    from simulate import multigrid
    from simulate.multigrid import dense_spd_inverse, updated_spd_inverse

    monkeypatch.setattr(multigrid, "UPDATE_SHARE", 0.6)

    n = 12
    model = _layered(n)
    h = build_hierarchy(*_arguments(model))
    for triangles in (_square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)),
                      _square(1, (n // 3 + 1.5) * H, lo=((n // 4) * H, -1.0)),
                      _square(0, (n // 2 + 0.5) * H)):
        cut, cloning, _ = _cut(model, triangles)
        patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut))
        S_old, inverse_old, reference = patched.coarsest_before
        assert S_old is h.operators[-1] and inverse_old is h.coarsest_inverse and reference == h.coarsest[1]
        if len(patched.operators) == len(h.operators):  # the same coarsest level, grown: the update takes it
            assert updated_spd_inverse(S_old, inverse_old, patched.operators[-1]) is not None
        else:  # the full cut makes the level too large to stop at: a new coarsest level, inverted anew
            assert updated_spd_inverse(S_old, inverse_old, patched.operators[-1]) is None
        S = patched.operators[-1].toarray()
        expected = dense_spd_inverse(S)
        assert abs(patched.coarsest_inverse - expected).max() <= 1e-10 * abs(expected).max()
        model, h = cut, patched


def test_rows_and_columns_replaced_by_splicing_are_the_dense_replacement(rng):
    """_with_rows_replaced splices the changed rows into the kept ones: against the dense operation (rows and
    columns ``rows`` of A set from R and its transpose, a unit diagonal where a replaced row is left without one),
    with the replaced rows in runs and alone, the first and the last row among them, and new rows appended."""
    n = 40
    dense = rng.standard_normal((n, n)) * (rng.random((n, n)) < 0.2)
    dense = dense + dense.T + 10.0 * np.eye(n)
    dense[25:, 25:] = 0.0  # rows 30.. are the appended ones: empty in A
    dense[:, 30:] = dense[30:, :] = 0.0
    rows = np.array([0, 1, 2, 9, 17, 18, 31, 32, 39])
    fresh = rng.standard_normal((n, n)) * (rng.random((n, n)) < 0.3)
    fresh = fresh + fresh.T + 5.0 * np.eye(n)
    fresh[9, :] = fresh[:, 9] = 0.0  # a replaced row that nothing reaches any more
    expected = dense.copy()
    expected[rows, :] = fresh[rows, :]
    expected[:, rows] = fresh[:, rows]
    expected[9, 9] = 1.0
    A = sparse.csr_matrix(dense[:30, :30])
    grown = RowPatched.of(A, (n, n))
    patched, differ = hierarchy_patch._with_rows_replaced(grown, rows, sparse.csr_matrix(fresh[rows]))
    out = patched.tocsr()
    assert out.has_canonical_format and np.all(out.data != 0.0)
    assert np.array_equal(out.toarray(), expected)
    # the rows it names as changed hold every difference (the consumer copies the others as they were)
    same = np.setdiff1d(np.arange(n), differ)
    assert np.all(np.isin(rows, differ))
    kept_rows = grown.take(same)
    assert np.array_equal(out[same].indptr, kept_rows.indptr) and np.array_equal(out[same].indices, kept_rows.indices)
    assert np.array_equal(out[same].data, kept_rows.data)
    kept = np.setdiff1d(np.arange(n), rows)
    spliced = spliced_rows(A, kept[:5], sparse.csr_matrix(fresh[kept[:5]]), shape=(n, n))
    assert np.array_equal(spliced.toarray()[kept[:5]], fresh[kept[:5]])
    assert np.array_equal(np.delete(spliced.toarray(), kept[:5], axis=0), np.delete(dense, kept[:5], axis=0))


# ----------------------------------------------------------------------------------------- after a refinement
def _coarse_octree(shape=(24, 24, 24), max_level=2, stiff: float = 1e8, nu: float = 0.3) -> Model:
    """Two materials (halves along z; E 1e5 and ``stiff``) meshed as an octree of leaves up to ``max_level``: a
    block whose middle holds elements of every level, and hanging nodes where they meet."""
    lab = np.ones(shape, np.int32)
    lab[:, :, shape[2] // 2:] = 2
    om = octree_hex_mesh(lab - 1, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=max_level)
    return Model(om.mesh, (Material("a", 1, 1e5, nu, 1000.0), Material("b", 2, stiff, nu, 1500.0)),
                 constraints=om.constraints)


def _refined_patch(model, h, refinement, cut=None, **kw):
    """patch_refined_hierarchy of ``refinement`` of ``model`` (cut after it where ``cut`` is given)."""
    after = refinement.model if cut is None else cut
    C_before = model.constraints.matrix(model.mesh.n_nodes) if model.constraints.count else None
    return patch_refined_hierarchy(h, refinement.element_parent, C_before, *_arguments(after), **kw)


def test_a_refinement_patches_every_level_as_it_is_built(monkeypatch):
    """Elements of the top level split to level 0 (twice, the second from the first's patch): every level is
    regrouped where they were, none built anew, and the coarse spaces and operators are those built anew."""
    model = _coarse_octree()
    assert model.mesh.level.max() >= 2 and model.constraints.count > 0  # elements larger than a coarse cell
    h = build_hierarchy(*_arguments(model), coarsest_nodes=60)
    assert h.n_levels >= 4

    def built_anew(*args, **kw):
        raise AssertionError("a level was built anew")

    monkeypatch.setattr(hierarchy_patch, "galerkin_levels", built_anew)
    rng = np.random.default_rng(3)
    for _ in range(2):
        top = np.flatnonzero(model.mesh.level == model.mesh.level.max())
        r = rf.refine(model, rng.choice(top, size=2, replace=False))
        assert r.model.mesh.n_elements > model.mesh.n_elements
        patched = _refined_patch(model, h, r, coarsest_nodes=60)
        assert patched.changes.source == h.token and patched.changes.weight_rows[0] is None  # made whole
        _assert_same_hierarchy(patched, _rebuilt(r.model, patched, False, coarsest_nodes=60), r.model, probes=4)
        model, h = r.model, patched


def test_a_refinement_and_the_cut_after_it_are_patched_in_one():
    """The sweep's refinement and its cut (clones of the refined mesh's nodes) patched from the hierarchy before
    both, as the run makes them; then a refinement of a cut mesh (the earlier cut kept)."""
    model = _coarse_octree()
    h = build_hierarchy(*_arguments(model))
    blade = _square(0, 6.0 * H, lo=(-1.0, -1.0), hi=(1.0, 0.075))  # between voxel columns 5 and 6
    found = ct.find_cut(model.mesh, blade, coarse_pairs=rf.coarse_neighbour_pairs(model.mesh))
    assert found.coarse_crossed.size
    r = rf.refine(model, found.coarse_crossed)
    cut, cloning, found = _cut(r.model, blade)
    assert found.n_cut > 0 and cloning.n_clones > 0 and found.coarse_crossed.size == 0
    patched = _refined_patch(model, h, r, cut)
    _assert_same_hierarchy(patched, _rebuilt(cut, patched, False), cut, probes=4)
    # a second refinement, of the cut mesh: its cut faces kept, nothing cut anew
    coarse = np.flatnonzero(cut.mesh.level > 0)
    again = rf.refine(cut, coarse[:3])
    patched2 = _refined_patch(cut, patched, again)
    _assert_same_hierarchy(patched2, _rebuilt(again.model, patched2, False), again.model, probes=4)


@pytest.mark.parametrize("stiff, nu", [(1e8, 0.3), (1e11, 0.49)], ids=["contrast1e3", "contrast1e6-nu0.49"])
def test_a_refined_run_preconditions_as_well_as_one_built_anew(stiff, nu):
    """The step after a refinement with the patched hierarchy, against a run made anew on the refined mesh: the
    same iterations (measured equal in both cases, float64 and float32: benchmarks/RESULTS.md, "Refinement on contact")
    and the same displacements, at a stiffness contrast of 1e6 and nu 0.49 too."""
    model = _coarse_octree(stiff=stiff, nu=nu)
    settings = SolverSettings(analysis="dynamic", corotational=True, dt=1e-3, steps=4, precision="float64",
                              tolerance=1e-8, preconditioner="multigrid")
    sim = Simulation(model, resolve(model.mesh, HELD, model.lumped_mass()), settings, device="cpu")
    sim.step()
    r = rf.refine(model, np.flatnonzero(model.mesh.level == 2)[:3])
    boundary = resolve(r.model.mesh, HELD, r.model.lumped_mass())
    after = Simulation.continued_after_refinement(sim, r.model, boundary, r, np.arange(r.model.mesh.n_nodes))
    assert after.hierarchy.changes is not None and after.hierarchy.changes.source == sim.hierarchy.token  # patched
    fresh = Simulation(r.model, boundary, settings, device="cpu")
    fresh.restore(sim.step_index, sim.time, sim.external_work, r.transfer @ sim.displacement(),
                  r.transfer @ sim.velocity(), guess=r.transfer @ sim.solver_guess())
    assert after.hierarchy.level_nodes() == fresh.hierarchy.level_nodes()
    a, b = after.step(), fresh.step()
    assert a.converged and b.converged
    assert abs(a.cg_iterations - b.cg_iterations) <= 1, (a.cg_iterations, b.cg_iterations)
    du = np.abs(after.displacement() - fresh.displacement()).max()
    assert du <= 1e-10 * np.abs(fresh.displacement()).max()


def test_a_refinement_that_joins_clones_again_is_patched_as_it_is_built():
    """A crack that ends at a coarse element's face clones the hanging nodes there (the coarse element does not
    hold them); refining that element joins each node's two copies again, and with them the copies and coarse
    nodes of the pieces they parted. The patch merges those (the ids left over taken by new ones) and is the
    hierarchy built anew; the run's hierarchy is patched."""
    model = _coarse_octree()
    blade = _square(0, 6.0 * H, lo=(-1.0, -1.0), hi=(1.0, 0.055))
    found = ct.find_cut(model.mesh, blade, coarse_pairs=rf.coarse_neighbour_pairs(model.mesh))
    cut, cloning, _ = _cut(rf.refine(model, found.coarse_crossed).model, blade)
    holds_clone = np.zeros(cut.mesh.n_nodes, bool)
    holds_clone[cloning.n_old:] = True
    holds_clone = any_flagged(holds_clone, cut.mesh.hexes)
    pairs = rf.coarse_neighbour_pairs(cut.mesh)
    coarse = cut.mesh.level > 0
    beside = np.concatenate([pairs[holds_clone[pairs[:, 0]] & coarse[pairs[:, 1]], 1],
                             pairs[holds_clone[pairs[:, 1]] & coarse[pairs[:, 0]], 0]])
    r = rf.refine(cut, np.unique(beside)[:1])

    def copies(m):  # the nodes beyond one per lattice point: the clones
        return m.mesh.n_nodes - np.unique(m.mesh.node_grid_index, axis=0).shape[0]

    assert 0 < copies(r.model) < copies(cut)  # some of the clones joined
    h = build_hierarchy(*_arguments(cut))
    patched = _refined_patch(cut, h, r)
    _assert_same_hierarchy(patched, _rebuilt(r.model, patched, False), r.model, probes=4)
    settings = SolverSettings(analysis="dynamic", dt=1e-3, steps=2, precision="float64", preconditioner="multigrid")
    sim = Simulation(cut, resolve(cut.mesh, HELD, cut.lumped_mass()), settings, device="cpu")
    after = Simulation.continued_after_refinement(sim, r.model, resolve(r.model.mesh, HELD, r.model.lumped_mass()),
                                                  r, np.arange(r.model.mesh.n_nodes))
    assert after.hierarchy.changes is not None and after.hierarchy.changes.source == sim.hierarchy.token
    assert after.step().converged
