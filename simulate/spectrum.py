"""The top of a preconditioned operator's spectrum, lambda_max(D^-1 A), from below: the top Ritz value of a few
preconditioned CG steps (Lanczos; Saad, Iterative Methods for Sparse Linear Systems, 6.7.3), what the Chebyshev
smoothers need (simulate.preconditioner). The CG loop (:func:`cg_products`) is written once over vector
operations, so the device estimate (simulate.preconditioner.lanczos_estimate, Warp arrays) and this module's host
twin run the same steps.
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


#: where a CG log's history starts: slots 0..3 are the step's own (1, r.z, p.Ap, r.z after)
LOG_HEAD = 4


def log_size(steps: int) -> int:
    """The length of the log :func:`cg_products` writes for ``steps`` steps."""
    return LOG_HEAD + 2 * steps + 1


def run_steps(step, steps: int) -> None:
    """How :func:`cg_products` repeats its step by default: ``steps`` calls, one after another."""
    for _ in range(steps):
        step()


def cg_products(r, apply_a, apply_inverse, inner, scaled_add_logged, record, zeros_like, log, steps: int,
                repeat=run_steps) -> None:
    """``steps`` preconditioned CG steps for A x = r from x = 0 (``r`` is overwritten), on either kind of vector,
    their inner products written into ``log`` (:func:`log_size` float64, all 1 on entry). A step writes its
    products at fixed places (log[1]: r.z before, log[2]: p.Ap, log[3]: r.z after) and ``record(log)`` appends
    them to the history from :data:`LOG_HEAD` (r.z before step j at LOG_HEAD + 2j, its p.Ap after it) and
    carries r.z on, so every step is the same calls with the same arguments: ``repeat(step, steps)`` may run it
    as a replayed capture (simulate.preconditioner.lanczos_estimate on CUDA: a step's ~10 launches cost their
    Python once, not 20 times).

    ``apply_a(x, out)``, ``apply_inverse(r, z)`` (z = D^-1 r), ``inner(a, b, log, slot)``: log[slot] = a.b;
    ``scaled_add_logged(x, y, log, (i, j, sign), (k, l))``: y = sign log[i] / log[j] x + log[k] / log[l] y.
    Each step takes its ratios from ``log`` where they were written, so on a device nothing comes back to the
    host until the end (on an H200 the two read-backs per step were most of the coarse levels' 139 ms in a
    1M-element cut's update). Steps past a breakdown run on: :func:`coefficients_from_products` drops them."""
    z, p, q = zeros_like(r), zeros_like(r), zeros_like(r)
    apply_inverse(r, z)
    scaled_add_logged(z, p, log, (0, 0, 1.0), (0, 0))  # p = z (p is zero)
    inner(r, z, log, 1)

    def step():
        apply_a(p, q)
        inner(p, q, log, 2)
        scaled_add_logged(q, r, log, (1, 2, -1.0), (0, 0))  # r -= (rz / pq) q
        apply_inverse(r, z)
        inner(r, z, log, 3)
        scaled_add_logged(z, p, log, (0, 0, 1.0), (3, 1))  # p = z + (rz_new / rz) p
        record(log)

    repeat(step, steps)


def coefficients_from_products(log: np.ndarray, steps: int) -> tuple[list, list]:
    """(alphas, betas) of the CG steps :func:`cg_products` logged (``log`` as it wrote it): alpha_j = r.z / p.Ap,
    beta_j = r.z after / r.z before. Stops where the Krylov space is exhausted (its Ritz values are then exact) or
    the operator is not positive along a direction."""
    history = np.asarray(log, np.float64)[LOG_HEAD:]
    rz, pq = history[0::2], history[1::2][:steps]
    alphas, betas = [], []
    for j in range(len(pq)):
        if not rz[j] > 1e-28 * rz[0] or not pq[j] > 0.0:
            break
        alphas.append(float(rz[j] / pq[j]))
        betas.append(float(rz[j + 1] / rz[j]))
    return alphas, betas


def host_lanczos_estimate(A: sparse.spmatrix, apply_inverse, start: np.ndarray, steps: int = LANCZOS_STEPS) -> float:
    """simulate.preconditioner.lanczos_estimate on the host (its NumPy twin): A a sparse matrix,
    ``apply_inverse(r)`` -> D^-1 r on flat vectors, from ``start`` (flat, not changed)."""

    def inner(a, b, log, slot):
        log[slot] = float(a @ b)

    def scaled_add_logged(x, y, log, alpha, beta):
        y *= log[beta[0]] / log[beta[1]]
        y += alpha[2] * (log[alpha[0]] / log[alpha[1]]) * x

    def apply_a(x, out):
        out[:] = A @ x

    def apply_d(r, z):
        z[:] = apply_inverse(r)

    recorded = [0]

    def record(log):
        c = LOG_HEAD + 2 * recorded[0]
        log[c:c + 3] = log[1:4]
        log[1] = log[3]
        recorded[0] += 1

    log = np.ones(log_size(steps))
    with np.errstate(all="ignore"):  # the steps past a breakdown, dropped below
        cg_products(np.array(start, np.float64), apply_a, apply_d, inner, scaled_add_logged, record, np.zeros_like,
                    log, steps)
    return ritz_top(*coefficients_from_products(log, steps))
