"""Element stress from a displacement field (NumPy): co-rotated small strain, Cauchy stress, von Mises.

At the element centre: d_a = R^T x_a - X_a (the displacement with the element's rotation removed),
eps = sym(sum_a d_a (x) G_a), sigma_local = C : eps, and the Cauchy stress in the world frame is
sigma = R sigma_local R^T. With rotations off R = I and this is linear elasticity's stress.
"""

from __future__ import annotations

import numpy as np

from simulate import corotation, hex8
from simulate.model import Model


def element_rotations(model: Model, u: np.ndarray) -> np.ndarray:
    """(E, 3, 3) rotations of the polar iteration (the same one the Warp kernel runs)."""
    mesh = model.mesh
    G = model.reference_center_gradients()[None] / mesh.scale[:, None, None]
    x_e = (mesh.nodes + u)[mesh.hexes]
    return corotation.polar_rotation(corotation.deformation_gradient(x_e, G))


def element_stress(model: Model, u: np.ndarray, corotational: bool, chunk: int = 200_000) -> np.ndarray:
    """(E, 3, 3) Cauchy stress at element centres [Pa]."""
    mesh = model.mesh
    C = np.stack([hex8.isotropic_elasticity(m.E, m.nu) for m in model.materials])  # (M, 6, 6)
    G_ref = model.reference_center_gradients()
    out = np.empty((mesh.n_elements, 3, 3))
    for start in range(0, mesh.n_elements, chunk):
        sl = slice(start, min(start + chunk, mesh.n_elements))
        hexes = mesh.hexes[sl]
        G = G_ref[None] / mesh.scale[sl, None, None]
        X_e = mesh.nodes[hexes]
        x_e = X_e + u[hexes]
        if corotational:
            R = corotation.polar_rotation(corotation.deformation_gradient(x_e, G))
        else:
            R = np.broadcast_to(np.eye(3), (len(hexes), 3, 3))
        d = np.einsum("eji,eaj->eai", R, x_e) - X_e
        H = np.einsum("eai,eaj->eij", d, G)  # displacement gradient in the rotated frame
        eps = 0.5 * (H + H.transpose(0, 2, 1))
        voigt = np.stack(
            [eps[:, 0, 0], eps[:, 1, 1], eps[:, 2, 2], 2 * eps[:, 0, 1], 2 * eps[:, 1, 2], 2 * eps[:, 2, 0]], axis=1
        )
        s = np.einsum("eij,ej->ei", C[mesh.material[sl]], voigt)
        local = np.stack(
            [s[:, [0, 3, 5]], s[:, [3, 1, 4]], s[:, [5, 4, 2]]], axis=1
        )  # rows: [xx xy zx], [xy yy yz], [zx yz zz]
        out[sl] = np.einsum("eij,ejk,elk->eil", R, local, R)
    return out


def von_mises(sigma: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) equivalent stress sqrt(3/2 s:s), s the deviator."""
    tr = np.trace(sigma, axis1=-2, axis2=-1)
    dev = sigma - tr[..., None, None] / 3.0 * np.eye(3)
    return np.sqrt(1.5 * np.einsum("...ij,...ij->...", dev, dev))
