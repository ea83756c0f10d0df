"""Co-rotational (warped stiffness) element physics: NumPy reference of what the Warp kernels do.

Per element with rest nodes X_a, current nodes x_a, centre gradients G_a = dN_a/dX (for the element's
size) and nodal stiffness blocks K_ab:

* average deformation gradient  F = sum_a x_a (x) G_a    (= I + sum_a u_a (x) G_a, the paper's eq. 8, i = 0)
* rotation R = polar(F) by the iteration R <- (R + R^-T) / 2 (eq. 8, i > 0)
* co-rotated displacement d_a = R^T x_a - X_a
* elastic force f_a = R sum_b K_ab d_b  (eq. 7 moved to the left-hand side)
* tangent (warped stiffness) K_R = R K R^T, applied blockwise.

These functions take batches: leading axis E for elements.
"""

from __future__ import annotations

import numpy as np

#: Iteration cap and stopping tolerance of the polar iteration; the scaled iteration converges
#: quadratically, so 12 steps reach float64 round-off for stretches up to ~1e3.
POLAR_MAX_ITERATIONS = 12
POLAR_TOLERANCE = 1e-12


def deformation_gradient(x_e: np.ndarray, G_e: np.ndarray) -> np.ndarray:
    """F (E, 3, 3) from current nodes x_e (E, 8, 3) and centre gradients G_e (E, 8, 3) or (8, 3)."""
    return np.einsum("eai,eaj->eij", x_e, np.broadcast_to(G_e, x_e.shape))


def polar_rotation(F: np.ndarray, iterations: int = POLAR_MAX_ITERATIONS, scaled: bool = True) -> np.ndarray:
    """Rotation factor of F (E, 3, 3) by the averaging iteration of eq. 8.

    ``scaled`` applies the determinant scaling gamma = |det R|^(-1/3) to each step (Higham's scaled Newton
    iteration), which converges in far fewer steps for stretched elements and has the same fixed point.
    Elements with det F <= 0 (inverted) get the identity: there the polar factor is not a rotation.
    """
    R = np.array(F, dtype=np.float64, copy=True)
    det = np.linalg.det(R)
    bad = ~(det > 0.0) | ~np.isfinite(det)
    R[bad] = np.eye(3)
    for _ in range(iterations):
        Rinv_T = np.linalg.inv(R).transpose(0, 2, 1)
        if scaled:
            g = np.abs(np.linalg.det(R)) ** (-1.0 / 3.0)
            R_next = 0.5 * (g[:, None, None] * R + Rinv_T / g[:, None, None])
        else:
            R_next = 0.5 * (R + Rinv_T)
        change = np.max(np.abs(R_next - R))
        R = R_next
        if change < POLAR_TOLERANCE:
            break
    return R


def polar_rotation_svd(F: np.ndarray) -> np.ndarray:
    """Reference rotation factor through the SVD: F = U S V^T -> R = U V^T (det F > 0 assumed)."""
    U, _, Vt = np.linalg.svd(F)
    return U @ Vt


def corotated_forces(
    X_e: np.ndarray, x_e: np.ndarray, R: np.ndarray, K_blocks: np.ndarray, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Elastic nodal forces f (E, 8, 3) and elastic energy (E,) of each element.

    K_blocks: (E, 8, 8, 3, 3) or (8, 8, 3, 3) nodal blocks of the reference element, scaled by ``scale`` (E,).
    """
    d = np.einsum("eji,eaj->eai", R, x_e) - X_e  # R^T x_a - X_a
    if K_blocks.ndim == 4:
        Kd = np.einsum("abij,ebj->eai", K_blocks, d)
    else:
        Kd = np.einsum("eabij,ebj->eai", K_blocks, d)
    Kd *= np.asarray(scale)[:, None, None]
    f = np.einsum("eij,eaj->eai", R, Kd)
    energy = 0.5 * np.einsum("eai,eai->e", d, Kd)
    return f, energy


def warped_stiffness_apply(R: np.ndarray, K_blocks: np.ndarray, scale: np.ndarray, p_e: np.ndarray) -> np.ndarray:
    """(R K R^T) p per element: p_e (E, 8, 3) -> (E, 8, 3)."""
    q = np.einsum("eji,eaj->eai", R, p_e)
    Kq = np.einsum("abij,ebj->eai", K_blocks, q) * np.asarray(scale)[:, None, None]
    return np.einsum("eij,eaj->eai", R, Kq)
