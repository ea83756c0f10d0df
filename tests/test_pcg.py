"""The Jacobi PCG on its own: against a direct solve, exact iteration counts whatever check_every is."""

import numpy as np
import pytest
import warp as wp

from conftest import test_devices
from simulate.kernels import pcg as pcg_module
from simulate.kernels.pcg import PCG, JacobiPCG, inner_product


def _spd_system(rng, n):
    """A random sparse-ish SPD matrix on vec3 unknowns, applied through a Warp-free callback."""
    m = 3 * n
    B = rng.normal(size=(m, m)) * (rng.random((m, m)) < 0.05)
    A = B @ B.T + np.diag(rng.uniform(1.0, 100.0, size=m))
    return A, rng.normal(size=m)


@pytest.mark.parametrize("device", test_devices())
@pytest.mark.parametrize("check_every", [1, 8])
def test_pcg_matches_direct_solve(device, check_every, rng):
    n = 40
    A, b = _spd_system(rng, n)
    x_ref = np.linalg.solve(A, b)
    vec = lambda a: wp.array(np.asarray(a, np.float64).reshape(n, 3), dtype=wp.vec3d, device=device)  # noqa: E731

    def apply(x, out):  # host round trip: the solver must only rely on apply(x, out) semantics
        out.assign(vec(A @ x.numpy().reshape(-1)))

    inv_diag = vec(1.0 / np.diag(A))
    x = vec(np.zeros(3 * n))
    pcg = JacobiPCG(n, wp.float64, device, check_every=check_every)
    res = pcg.solve(apply, inv_diag, vec(b), x, tol=1e-12, maxiter=1000)
    assert res.relative_residual <= 1e-12
    assert np.linalg.norm(x.numpy().reshape(-1) - x_ref) <= 1e-9 * np.linalg.norm(x_ref)
    # the same count whether the host checks every iteration or every 8th (the device counts)
    x1 = vec(np.zeros(3 * n))
    res1 = JacobiPCG(n, wp.float64, device, check_every=1).solve(apply, inv_diag, vec(b), x1, 1e-12, 1000)
    assert res.iterations == res1.iterations
    assert np.array_equal(x.numpy(), x1.numpy())


@pytest.mark.parametrize("device", test_devices())
def test_inner_product_accumulates_in_float64(device, rng):
    n = 100_003
    a = rng.normal(size=(n, 3)).astype(np.float32)
    b = rng.normal(size=(n, 3)).astype(np.float32)
    out = wp.zeros(3, dtype=wp.float64, device=device)
    inner_product(wp.array(a, dtype=wp.vec3, device=device), wp.array(b, dtype=wp.vec3, device=device), out, 2)
    ref = float(np.sum(a.astype(np.float64) * b))
    assert abs(out.numpy()[2] - ref) <= 1e-6 * np.sqrt(np.sum((a.astype(np.float64) * b) ** 2))
    assert out.numpy()[0] == 0.0 and out.numpy()[1] == 0.0


def test_zero_rhs_returns_zero_without_iterating():
    n = 5
    pcg = JacobiPCG(n, wp.float32, "cpu")
    x = wp.array(np.ones((n, 3), np.float32), dtype=wp.vec3)
    res = pcg.solve(lambda p, out: out.assign(p), wp.array(np.ones((n, 3), np.float32), dtype=wp.vec3),
                    wp.zeros(n, dtype=wp.vec3), x, 1e-6, 100)
    assert res.iterations == 0 and np.all(x.numpy() == 0.0)


def _mixed_solve(eps: float, rng):
    """A float32 operator S A S off the float64 one A by eps (S = 1 +- eps), solved by solve_reliable to 1e-8."""
    n = 300
    m = 3 * n
    B = rng.normal(size=(m, m)) * (rng.random((m, m)) < 0.05)
    A = B @ B.T + np.diag(rng.uniform(0.01, 100.0, size=m))
    S = np.diag(1.0 + eps * rng.uniform(-1.0, 1.0, m))
    A32 = S @ A @ S
    b = rng.normal(size=m)
    vec64 = lambda a: wp.array(np.asarray(a, np.float64).reshape(n, 3), dtype=wp.vec3d, device="cpu")  # noqa: E731
    vec32 = lambda a: wp.array(np.asarray(a, np.float32).reshape(n, 3), dtype=wp.vec3, device="cpu")  # noqa: E731

    def apply32(x, out):
        out.assign(vec32(A32 @ x.numpy().reshape(-1).astype(np.float64)))

    def residual(y, out):
        out.assign(vec64(b - A @ y.numpy().reshape(-1)))

    y, r = vec64(np.zeros(m)), vec64(np.zeros(m))
    res = PCG(n, wp.float32, "cpu").solve_reliable(apply32, vec32(1.0 / np.diag(A)), residual, y, r,
                                                   float(np.linalg.norm(b)), 1e-8, 2000)
    return res, np.linalg.norm(b - A @ y.numpy().reshape(-1)) / np.linalg.norm(b)


def test_a_stalled_mixed_precision_update_restarts_the_directions(monkeypatch):
    # each reliable update replaces the float32 residual by a true one that differs by more than rounding here,
    # and the direction kept can stall CG. Measured (seed 123): at eps 0.03 kept directions break down after
    # 195 iterations at 9.3e-4; with the stall restart the solve converges in 72 (2 restarts). At eps 0.01 no
    # update stalls, and both are the same 34 iterations.
    restarted, rel = _mixed_solve(0.03, np.random.default_rng(123))
    assert restarted.converged and rel <= 1e-8 and restarted.restarts > 0
    healthy, _ = _mixed_solve(0.01, np.random.default_rng(123))
    monkeypatch.setattr(pcg_module, "_STALL_FACTOR", 1e9)  # never stalls: the directions always kept
    kept, rel_kept = _mixed_solve(0.03, np.random.default_rng(123))
    assert kept.restarts == 0 and not kept.converged and rel_kept > 1e3 * rel
    kept_healthy, _ = _mixed_solve(0.01, np.random.default_rng(123))
    assert healthy.restarts == 0 and healthy.iterations == kept_healthy.iterations and healthy.converged
