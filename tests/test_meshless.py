"""Material-aware EFG building blocks: the cubic spline, MLS partition of unity and linear reproduction,
the material distance's direction, and the overlap's EFG matrices (groundwork of the coupling issue)."""

import numpy as np
import pytest

from simulate import meshless as ml
from simulate.model import Material, Model
from simulate.overlap import build_overlap, element_subdomains, interface_nodes
from simulate.voxel_mesh import voxel_hex_mesh


def test_cubic_spline_is_eq4_smooth_and_compact():
    r = np.linspace(0, 1.2, 1201)
    w = ml.cubic_spline(r)
    assert w[0] == pytest.approx(2 / 3) and np.all(w[r > 1] == 0) and np.all(np.diff(w) <= 1e-15)
    # C1 at r = 1/2 and r = 1 (values and slopes meet), derivative matches finite differences
    for r0 in (0.5, 1.0):
        lo, hi = ml.cubic_spline(np.array([r0 - 1e-9, r0 + 1e-9]))
        assert abs(lo - hi) < 1e-8
    fd = np.gradient(w, r)
    assert np.allclose(fd[5:-5], ml.cubic_spline_derivative(r)[5:-5], atol=2e-3)


def _grid(n=5, h=1.0):
    return np.stack(np.meshgrid(*[np.arange(n) * h] * 3, indexing="ij"), -1).reshape(-1, 3)


def test_mls_partition_of_unity_and_linear_reproduction_at_random_points(rng):
    pts = _grid(6, 0.01) + rng.normal(scale=1e-3, size=(216, 3))  # irregular sampling points
    radius = np.full(len(pts), 0.025)
    for _ in range(20):
        x = 0.01 + rng.random(3) * 0.03
        d = np.linalg.norm(pts - x, axis=1)
        s = d < radius
        phi, dphi = ml.mls_shape_functions(x, pts[s], d[s], radius[s], (x - pts[s]) / d[s][:, None], scale=0.01)
        assert abs(phi.sum() - 1.0) < 1e-10
        assert np.max(np.abs(phi @ pts[s] - x)) < 1e-10 * 0.01
        assert np.max(np.abs(dphi.sum(axis=0))) < 1e-8  # gradients of a constant vanish
        assert np.max(np.abs(dphi.T @ pts[s] - np.eye(3))) < 1e-8  # gradient of x is the identity


def test_mls_gradients_match_finite_differences(rng):
    pts = _grid(5)
    radius = np.full(len(pts), 2.2)
    x = np.array([1.7, 2.2, 1.4])
    d = np.linalg.norm(pts - x, axis=1)
    s = d < radius
    _, dphi = ml.mls_shape_functions(x, pts[s], d[s], radius[s], (x - pts[s]) / d[s][:, None])
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1e-6
        dp = np.linalg.norm(pts[s] - (x + e), axis=1)
        dm = np.linalg.norm(pts[s] - (x - e), axis=1)
        fp, _ = ml.mls_shape_functions(x + e, pts[s], dp, radius[s])
        fm, _ = ml.mls_shape_functions(x - e, pts[s], dm, radius[s])
        assert np.allclose((fp - fm) / 2e-6, dphi[:, k], atol=1e-7)


def test_material_parameter_is_compliance_weighted_and_capped():
    m = ml.material_parameter(np.array([1e9, 1e9 / 16, 1e3]))
    assert m[0] == 1.0 and m[1] == pytest.approx(2.0) and m[2] == ml.M_CAP


def _bar(contrast: float, n=12):
    labels = np.ones((n, 4, 4), np.int32)
    labels[n // 2:] = 2  # soft left half, stiff right half
    mats = (Material("soft", 1, 1e6, 0.3, 1000.0), Material("stiff", 2, 1e6 * contrast, 0.3, 1000.0))
    return Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1}), mats)


def test_kernel_reaches_further_through_stiff_material():
    model = _bar(contrast=256.0)  # m: stiff 1, soft 256^(1/4) = 4 -> capped at 2.5
    mesh = model.mesh
    m_elem = ml.material_parameter(np.array([1e6, 2.56e8]))[mesh.material]
    ip, ind, w = ml.element_graph(mesh.hexes, mesh.nodes, m_elem)
    x = mesh.nodes
    mid = np.flatnonzero((np.isclose(x[:, 0], 0.055)) & np.isclose(x[:, 1], 0.015) & np.isclose(x[:, 2], 0.015))
    assert mid.size == 1  # a node on the interface plane
    radius = np.full(mesh.n_nodes, 0.05)
    src, dst, dist = ml.bounded_dijkstra(ip, ind, w, mid.astype(np.int64), radius[mid])
    reached = x[dst]
    along = reached[:, 0] - x[mid[0], 0]
    reach_stiff, reach_soft = along.max(), -along.min()
    assert reach_stiff == pytest.approx(0.05, abs=1e-9)  # m = 1: material distance = Euclidean
    assert reach_soft == pytest.approx(0.02, abs=1e-9)  # m = 2.5: 0.05 / 2.5
    # on the axis, distance grows 2.5x faster into the soft side
    on_axis = np.isclose(reached[:, 1], 0.015) & np.isclose(reached[:, 2], 0.015)
    for dx, d in zip(along[on_axis], dist[on_axis], strict=True):
        assert d == pytest.approx(abs(dx) * (1.0 if dx >= 0 else 2.5), abs=1e-12)


def test_overlap_matrices_reproduce_linear_fields_and_have_rigid_null_space(rng):
    model = _bar(contrast=30.0)
    assert len(np.unique(element_subdomains(model))) == 2
    ov = build_overlap(model, layers=2)
    assert interface_nodes(model)[ov.nodes].sum() == ov.interface.sum() > 0
    X = model.mesh.nodes[ov.nodes]
    # E maps EFG parameters to FE node values; parameters of a linear field are the field itself
    A = rng.normal(size=(3, 3))
    assert np.allclose(ov.E @ (X @ A.T), X @ A.T, atol=1e-12)
    assert np.allclose(np.asarray(ov.E.sum(axis=1)).ravel(), 1.0, atol=1e-12)
    # the EFG stiffness does no work on rigid motions
    W = rng.normal(size=3)
    Wx = np.array([[0, -W[2], W[1]], [W[2], 0, -W[0]], [-W[1], W[0], 0]])
    rigid = (X @ Wx.T + rng.normal(size=3)).reshape(-1)
    assert np.linalg.norm(ov.K @ rigid) <= 1e-9 * abs(ov.K).sum(axis=1).max() * np.linalg.norm(rigid)
    # a uniform strain's EFG energy equals the exact integral over the overlap's hexahedra
    eps_field = (X @ np.diag([1e-3, 0, 0]).T).reshape(-1)
    energy = 0.5 * eps_field @ (ov.K @ eps_field)
    from simulate import hex8

    vol = hex8.element_volume(model.mesh.reference_hex)
    C = [hex8.isotropic_elasticity(m.E, m.nu)[0, 0] for m in model.materials]
    exact = 0.5 * 1e-6 * vol * sum(C[k] for k in model.mesh.material[ov.elements])
    assert energy == pytest.approx(exact, rel=1e-8)


def test_numba_twin_agrees_with_the_numpy_reference(rng):
    pts = _grid(5) + rng.normal(scale=0.05, size=(125, 3))
    radius = np.full(len(pts), 2.3)
    for _ in range(5):
        x = 1.0 + 2.0 * rng.random(3)
        d = np.linalg.norm(pts - x, axis=1)
        s = d < radius
        dd = (x - pts[s]) / d[s][:, None]
        phi, dphi = ml.mls_shape_functions(x, pts[s], d[s], radius[s], dd, scale=1.3)
        phi2, dphi2 = np.empty(s.sum()), np.empty((s.sum(), 3))
        ml._mls_one(x, pts[s], d[s], radius[s], dd, 1.3, True, phi2, dphi2)
        assert np.allclose(phi2, phi, atol=1e-13) and np.allclose(dphi2, dphi, atol=1e-12)


def test_bounded_dijkstra_matches_scipy_within_each_radius(rng):
    """The numba search (indexed heap, threads over chunks of sources) finds exactly the nodes that
    scipy.sparse.csgraph.dijkstra puts within each source's radius, at the same distances."""
    from scipy import sparse
    from scipy.sparse.csgraph import dijkstra

    labels = np.ones((12, 10, 9), np.int32)
    mesh = voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0})
    m = rng.uniform(1.0, 2.5, mesh.n_elements)
    ip, ind, w = ml.element_graph(mesh.hexes, mesh.nodes, m)
    radius = rng.uniform(0.01, 0.05, mesh.n_nodes)
    src, dst, dist = ml.node_distances(ip, ind, w, radius, min_chunk=300)  # several chunks on threads
    G = sparse.csr_matrix((w, ind, ip), shape=(mesh.n_nodes, mesh.n_nodes))
    picked = rng.choice(mesh.n_nodes, 40, replace=False)
    D = dijkstra(G, indices=picked)
    for k, i in enumerate(picked):
        mine = src == i
        assert set(dst[mine]) == set(np.flatnonzero(D[k] <= radius[i]))
        assert np.allclose(dist[mine], D[k][dst[mine]], rtol=1e-12, atol=0)


def test_gauss_shape_functions_on_threads_equal_the_serial_ones():
    from simulate import hex8

    labels = np.ones((8, 6, 5), np.int32)
    mesh = voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0})
    m = np.linspace(1.0, 2.0, mesh.n_elements)
    ip, ind, w = ml.element_graph(mesh.hexes, mesh.nodes, m)
    radius = np.full(mesh.n_nodes, 0.025)
    src, dst, dist = ml.node_distances(ip, ind, w, radius)
    order = np.lexsort((src, dst))
    src, dst, dist = src[order], dst[order], dist[order]
    indptr = np.searchsorted(dst, np.arange(mesh.n_nodes + 1)).astype(np.int64)
    N = hex8.shape_functions(hex8.gauss_2x2x2()[0])
    h = np.full(mesh.n_elements, 0.01)
    args = (mesh.hexes.astype(np.int64), mesh.nodes, m, radius, h, indptr, src, dist, N)
    serial = ml.gauss_shape_functions(*args, min_chunk=10**9)
    threaded = ml.gauss_shape_functions(*args, min_chunk=50)
    for a, b in zip(serial, threaded, strict=True):
        assert np.array_equal(a, b)


def test_efg_stiffness_blocks_equal_the_voigt_product_at_every_gauss_point(rng):
    """The block assembly (lam g_I g_J^T + mu g_J g_I^T + mu g_I.g_J 1, straight into sparse form)
    equals sum_q B_q^T C_q B_q w_q formed with the FE strain-displacement matrix, for two isotropic
    materials of different Poisson ratio; the lumped mass equals sum_q rho_q phi_q w_q."""
    from scipy import sparse

    from simulate import hex8

    n, q_count = 30, 12
    sup_lists = [np.sort(rng.choice(n, rng.integers(5, 12), replace=False)) for _ in range(q_count)]
    gp_ptr = np.concatenate([[0], np.cumsum([len(s) for s in sup_lists])]).astype(np.int64)
    sup = np.concatenate(sup_lists).astype(np.int64)
    phi, dphi = rng.random(sup.size), rng.normal(size=(sup.size, 3))
    wq, rho = rng.uniform(0.5, 2.0, q_count), rng.uniform(900, 1100, q_count)
    E, nu = rng.uniform(1e6, 1e8, q_count), rng.choice([0.25, 0.45], q_count)
    lam_mu = np.array([hex8.lame_parameters(e, v) for e, v in zip(E, nu, strict=True)])
    indptr, cols, blocks, mass = ml.efg_stiffness(gp_ptr, sup, phi, dphi, wq, lam_mu[:, 0], lam_mu[:, 1], rho, n,
                                                  min_chunk=7)  # several chunks on threads
    K = sparse.bsr_matrix((blocks, cols, indptr), shape=(3 * n, 3 * n)).toarray()
    K_ref, M_ref = np.zeros((3 * n, 3 * n)), np.zeros(n)
    for g in range(q_count):
        lo, hi = gp_ptr[g], gp_ptr[g + 1]
        B = hex8.strain_displacement(dphi[lo:hi][None])[0]
        dofs = (3 * sup[lo:hi, None] + np.arange(3)).reshape(-1)
        K_ref[np.ix_(dofs, dofs)] += B.T @ hex8.isotropic_elasticity(E[g], nu[g]) @ B * wq[g]
        M_ref[sup[lo:hi]] += rho[g] * phi[lo:hi] * wq[g]
    assert np.abs(K - K_ref).max() <= 1e-12 * np.abs(K_ref).max()
    assert np.allclose(mass, M_ref, rtol=1e-13, atol=0)
