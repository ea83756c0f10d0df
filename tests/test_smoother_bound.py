"""The Chebyshev smoothers' bound on lambda_max(D^-1 A): the top Ritz value of a few CG steps (Lanczos), on the
device and its NumPy twin (simulate.preconditioner), and the bound a cut run keeps (simulate.simulation)."""

import numpy as np
import pytest
import warp as wp
from scipy import sparse
from scipy.sparse import linalg as splinalg

from benchmarks.bench_cut import layered_block
from benchmarks.smoother_bound_after_cuts import HELD, SETTINGS, H, spectrum_top, square
from simulate import cutting
from simulate.boundary import resolve
from simulate.kernels.pcg import JacobiPreconditioner
from simulate.multigrid import assembled_operator, point_inverse_diagonal
from simulate.preconditioner import SparseOperator, lanczos_estimate
from simulate.spectrum import host_lanczos_estimate, ritz_top
from simulate.simulation import Simulation


def _block_operator(n: int):
    """The layered block's rest operator c_mass M + c_stiff K on its free DoFs, and its point inverse diagonal."""
    model = layered_block(n)
    mesh = model.mesh
    free = np.asarray(resolve(mesh, HELD, model.lumped_mass()).free_mask, np.float64)
    A = assembled_operator(mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(), model.lumped_mass(),
                           free, None, 1.0, 1e-4)
    keep = free.reshape(-1) > 0
    A = A[keep][:, keep].tocsr()
    return A, point_inverse_diagonal(A)


def test_the_ritz_top_of_the_whole_krylov_space_is_the_spectrums_top(rng):
    """With as many steps as the dimension the Lanczos tridiagonal is A's (D = I here), so its top is A's; every
    shorter run is below it, and more steps never lower it (the Krylov spaces are nested)."""
    eigenvalues = np.sort(rng.uniform(0.5, 4.0, 12))
    Q, _ = np.linalg.qr(rng.standard_normal((12, 12)))
    A = sparse.csr_matrix(Q @ np.diag(eigenvalues) @ Q.T)
    start = rng.standard_normal(12)
    estimates = [host_lanczos_estimate(A, lambda r: r, start, steps=k) for k in range(1, 13)]
    assert estimates[-1] == pytest.approx(eigenvalues[-1], rel=1e-10)
    assert all(e <= eigenvalues[-1] * (1 + 1e-12) for e in estimates)
    assert all(b >= a * (1 - 1e-12) for a, b in zip(estimates, estimates[1:], strict=False))
    assert ritz_top([], []) == 0.0


def test_the_estimate_is_within_a_percent_below_the_top_on_a_layered_block():
    """One-voxel stiff layers (contrast 1e3), held at one face: LANCZOS_STEPS steps from random, against eigsh of
    D^-1/2 A D^-1/2: 0.04% under measured (10 steps: 4.1% under)."""
    A, d = _block_operator(10)
    half = sparse.diags(np.sqrt(d))
    top = float(splinalg.eigsh(half @ A @ half, k=1, which="LA", return_eigenvectors=False)[0])
    estimate = host_lanczos_estimate(A, lambda r: d * r, np.random.default_rng(0).standard_normal(A.shape[0]))
    assert 0.0 <= 1.0 - estimate / top <= 0.01


@pytest.mark.parametrize("scalar", [wp.float64, wp.float32])
def test_the_device_estimate_is_its_numpy_twin(scalar):
    """The same CG steps from the same seeded start on Warp arrays (a BSR operator, the Jacobi diagonal) and on
    NumPy ones: one estimate, to float64 rounding (float32 vectors: to their rounding)."""
    A, d = _block_operator(6)
    n = A.shape[0] // 3
    np_dtype = np.float64 if scalar == wp.float64 else np.float32
    vec3 = wp.types.vector(3, scalar)
    operator = SparseOperator(A, np_dtype, "cpu")
    diagonal = JacobiPreconditioner(wp.array(d.reshape(n, 3).astype(np_dtype), dtype=vec3, device="cpu"))
    support = np.zeros(n, bool)
    support[n // 3: n // 2] = True
    for kwargs in ({}, {"support": support}):
        device = lanczos_estimate(operator, diagonal, n, vec3, "cpu", seed=3, **kwargs)
        if "support" in kwargs:  # drawn on the support alone
            start = np.zeros((n, 3))
            start[support] = np.random.default_rng(3).standard_normal((int(support.sum()), 3))
        else:
            start = np.random.default_rng(3).standard_normal((n, 3))
        host = host_lanczos_estimate(A, lambda r: d * r, start.reshape(-1))
        assert device == pytest.approx(host, rel=1e-10 if scalar == wp.float64 else 1e-4)


def test_after_a_cut_that_leaves_a_lamella_the_kept_bound_stays_within_a_percent_of_the_top():
    """The three cuts of benchmarks.smoother_bound_after_cuts (through, partial, and a partial one a voxel from
    it that leaves a one-element lamella, which raises the top by 4%): the bound the cut run keeps (the one before,
    raised by Lanczos from the cut's nodes) is within 1% of the top each time, against the block smoother's
    eigsh. Measured 0.55 / 0.26 / 0.11% under; 6 power iterations from the vector before the cut were 1.5 / 1.6 /
    5.3% under, and a bound more than ~9% under leaves the top outside the smoother's interval."""
    n = 12
    model = layered_block(n)
    sim = Simulation(model, resolve(model.mesh, HELD, model.lumped_mass()), SETTINGS, device="cpu")
    assert abs(1.0 - sim.fine_smoother_bound / spectrum_top(model, sim)) <= 0.01
    cuts = [square(0, (n // 2 + 0.5) * H), square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)),
            square(1, (n // 3 + 1.5) * H, lo=((n // 4) * H, -1.0))]
    bounds = [sim.fine_smoother_bound]
    for triangles in cuts:
        found = cutting.find_cut(model.mesh, triangles)
        cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
        model = cutting.cut_model(model, cloning)
        sim = Simulation.continued_after_cut(sim, model, resolve(model.mesh, HELD, model.lumped_mass()),
                                             cloning.node_parent)
        assert abs(1.0 - sim.fine_smoother_bound / spectrum_top(model, sim)) <= 0.01
        bounds.append(sim.fine_smoother_bound)
    assert bounds == sorted(bounds)  # never lowered
    assert bounds[-1] / bounds[-2] > 1.03  # the lamella's mode was found



@pytest.mark.parametrize("scalar", [wp.float64, wp.float32])
def test_a_coarse_level_bound_from_the_device_products_is_the_host_one(scalar):
    """A coarse level's bound on a GPU: the preconditioner draws the start on the host as before and runs the same
    steps with the level's device operator and block-Jacobi inverse (SparseOperator, BlockJacobi). Run here on the
    CPU device: the host estimate from that start, to float64 rounding (float32 vectors: to their rounding)."""
    from simulate.preconditioner import BlockJacobi

    A, _ = _block_operator(6)
    n = A.shape[0] // 3
    np_dtype = np.float64 if scalar == wp.float64 else np.float32
    operator, blocks = SparseOperator(A, np_dtype, "cpu"), BlockJacobi(A, np_dtype, "cpu")
    start = np.random.default_rng(5).standard_normal(3 * n)
    device = lanczos_estimate(operator, blocks, n, wp.types.vector(3, scalar), "cpu", start=start)
    B = blocks.inverse_np
    host = host_lanczos_estimate(A, lambda r: np.einsum("nij,nj->ni", B, r.reshape(-1, 3)).reshape(-1), start)
    assert device == pytest.approx(host, rel=1e-10 if scalar == wp.float64 else 1e-4)
