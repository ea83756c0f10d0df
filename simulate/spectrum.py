"""The top of a preconditioned operator's spectrum, lambda_max(D^-1 A), from below: the top Ritz value of a few
preconditioned CG steps (Lanczos; Saad, Iterative Methods for Sparse Linear Systems, 6.7.3), what the Chebyshev
smoothers need (simulate.preconditioner). The CG loop is written once over vector operations, so the device
estimate (simulate.preconditioner.lanczos_estimate, Warp arrays) and this module's host twin run the same steps.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

#: CG steps of a Lanczos estimate of lambda_max(D^-1 A). The Ritz value lies below the top and reaches
#: it fastest where a mode stands apart, as the lamella a cut leaves does: within 0.7% of eigsh after 15-20 steps
#: from random on the layered blocks of benchmarks.smoother_bound_after_cuts, where 30 power iterations were
#: 1.1% under and 6 from the vector before the cut 7.0% under (PETSc's Chebyshev takes 10 CG steps)
LANCZOS_STEPS = 20


def ritz_top(alphas, betas) -> float:
    """The largest eigenvalue of the Lanczos tridiagonal that k steps of preconditioned CG build from their step
    lengths alpha_j and direction updates beta_j (Saad, Iterative Methods, 6.7.3): the top Ritz value of D^-1 A
    on the Krylov space, never above the spectrum's top; 0.0 when no step was taken."""
    alphas, betas = np.asarray(alphas, np.float64), np.asarray(betas, np.float64)
    m = alphas.size
    if m == 0:
        return 0.0
    diagonal = 1.0 / alphas
    diagonal[1:] += betas[:m - 1] / alphas[:m - 1]
    off = np.sqrt(betas[:m - 1]) / alphas[:m - 1]
    T = np.diag(diagonal) + np.diag(off, 1) + np.diag(off, -1)
    return float(np.linalg.eigvalsh(T)[-1])


def cg_lanczos_coefficients(r, apply_a, apply_inverse, dot, axpby, zeros_like, steps: int) -> tuple[list, list]:
    """(alphas, betas) of ``steps`` preconditioned CG steps for A x = r from x = 0 (``r`` is overwritten), on
    either kind of vector: ``apply_a(x, out)``, ``apply_inverse(r, z)`` (z = D^-1 r), ``dot(a, b)`` -> float,
    ``axpby(x, y, a, b)``: y = a x + b y. Stops early where the Krylov space is exhausted (its Ritz values are
    then exact) or the operator is not positive along a direction."""
    z, p, q = zeros_like(r), zeros_like(r), zeros_like(r)
    apply_inverse(r, z)
    axpby(z, p, 1.0, 0.0)
    rz = rz0 = dot(r, z)
    alphas, betas = [], []
    for _ in range(steps):
        if not rz > 1e-28 * rz0:
            break
        apply_a(p, q)
        pq = dot(p, q)
        if not pq > 0.0:
            break
        alpha = rz / pq
        axpby(q, r, -alpha, 1.0)
        apply_inverse(r, z)
        rz_new = dot(r, z)
        alphas.append(alpha)
        betas.append(rz_new / rz)
        axpby(z, p, 1.0, rz_new / rz)
        rz = rz_new
    return alphas, betas


def coefficients_from_products(rz: np.ndarray, pq: np.ndarray) -> tuple[list, list]:
    """(alphas, betas) of :func:`cg_lanczos_coefficients` from its inner products, recorded as the steps ran:
    ``rz`` (k + 1,) r.z before each step and after the last, ``pq`` (k,) p.Ap of each. The same early stops
    (the Krylov space exhausted, the operator not positive along a direction) and the same float64 ratios."""
    rz0 = float(rz[0])
    alphas, betas = [], []
    for j in range(len(pq)):
        r_z, p_q = float(rz[j]), float(pq[j])
        if not r_z > 1e-28 * rz0 or not p_q > 0.0:
            break
        alphas.append(r_z / p_q)
        betas.append(float(rz[j + 1]) / r_z)
    return alphas, betas


def host_lanczos_estimate(A: sparse.spmatrix, apply_inverse, start: np.ndarray, steps: int = LANCZOS_STEPS) -> float:
    """simulate.preconditioner.lanczos_estimate on the host (its NumPy twin): A a sparse matrix,
    ``apply_inverse(r)`` -> D^-1 r on flat vectors, from ``start`` (flat, not changed)."""

    def axpby(x, y, a, b):
        y *= b
        y += a * x

    def apply_a(x, out):
        out[:] = A @ x

    def apply_d(r, z):
        z[:] = apply_inverse(r)

    alphas, betas = cg_lanczos_coefficients(np.array(start, np.float64), apply_a, apply_d,
                                            lambda a, b: float(a @ b), axpby, np.zeros_like, steps)
    return ritz_top(alphas, betas)
