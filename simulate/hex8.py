"""The 8-node trilinear hexahedron: shape functions, quadrature, element matrices (NumPy reference).

Local node order is VTK_HEXAHEDRON (cell type 12), drawn once here and used everywhere::

            7-----------6
           /|          /|           zeta
          4-----------5 |            |   eta
          | |         | |            |  /
          | 3---------|-2            | /
          |/          |/             |/
          0-----------1              +------ xi

    node:   0   1   2   3   4   5   6   7
    xi:    -1  +1  +1  -1  -1  +1  +1  -1
    eta:   -1  -1  +1  +1  -1  -1  +1  +1
    zeta:  -1  -1  -1  -1  +1  +1  +1  +1

Voigt order for strain and stress: ``[xx, yy, zz, xy, yz, zx]`` with engineering shear strains.
"""

from __future__ import annotations

import numpy as np

#: (8, 3) reference coordinates of the nodes, in the order drawn above.
HEX_CORNERS = np.array(
    [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
    dtype=np.float64,
)

#: Node permutation that mirrors a hex in xi; used when the index-to-world map flips orientation.
MIRROR_XI = np.array([1, 0, 3, 2, 5, 4, 7, 6], dtype=np.int64)


def shape_functions(xi: np.ndarray) -> np.ndarray:
    """Trilinear shape functions at reference points ``xi`` (..., 3) -> (..., 8)."""
    xi = np.asarray(xi, dtype=np.float64)
    return 0.125 * np.prod(1.0 + xi[..., None, :] * HEX_CORNERS, axis=-1)


def shape_gradients_reference(xi: np.ndarray) -> np.ndarray:
    """d N_a / d xi_k at reference points ``xi`` (..., 3) -> (..., 8, 3)."""
    xi = np.asarray(xi, dtype=np.float64)
    f = 1.0 + xi[..., None, :] * HEX_CORNERS  # (..., 8, 3)
    grads = np.empty(f.shape, dtype=np.float64)
    for k in range(3):
        others = [m for m in range(3) if m != k]
        grads[..., k] = 0.125 * HEX_CORNERS[:, k] * f[..., others[0]] * f[..., others[1]]
    return grads


def gauss_2x2x2() -> tuple[np.ndarray, np.ndarray]:
    """2x2x2 Gauss-Legendre rule on [-1, 1]^3: points (8, 3), weights (8,).

    Exact for the trilinear stiffness integrand on affine (parallelepiped) elements.
    """
    g = 1.0 / np.sqrt(3.0)
    return HEX_CORNERS * g, np.ones(8)


def physical_gradients(X: np.ndarray, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shape-function gradients in world coordinates and Jacobian determinants.

    X: (8, 3) node coordinates; xi: (Q, 3) reference points.
    Returns dN/dX (Q, 8, 3) and det J (Q,).
    """
    dN = shape_gradients_reference(xi)  # (Q, 8, 3)
    J = np.einsum("ai,qak->qik", X, dN)  # J_ik = dX_i / dxi_k
    detJ = np.linalg.det(J)
    if np.any(detJ <= 0.0):
        raise ValueError("hexahedron has a non-positive Jacobian (inverted or degenerate node order)")
    Jinv = np.linalg.inv(J)
    return np.einsum("qak,qki->qai", dN, Jinv), detJ


def center_gradients(X: np.ndarray) -> np.ndarray:
    """dN/dX at the element centre (8, 3): F = sum_a x_a (x) G_a is the average deformation gradient."""
    G, _ = physical_gradients(X, np.zeros((1, 3)))
    return G[0]


def lame_parameters(E: float, nu: float) -> tuple[float, float]:
    """(lambda, mu) from Young's modulus and Poisson's ratio."""
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = E / (2.0 * (1.0 + nu))
    return lam, mu


def isotropic_elasticity(E: float, nu: float) -> np.ndarray:
    """(6, 6) Voigt elasticity matrix of an isotropic material (engineering shear strains)."""
    lam, mu = lame_parameters(E, nu)
    C = np.zeros((6, 6))
    C[:3, :3] = lam
    C[np.arange(3), np.arange(3)] += 2.0 * mu
    C[np.arange(3, 6), np.arange(3, 6)] = mu
    return C


def strain_displacement(G: np.ndarray) -> np.ndarray:
    """B matrix (..., 6, 3n) from shape gradients G (..., n, 3); DoF order [u0x, u0y, u0z, u1x, ...]."""
    G = np.asarray(G)
    B = np.zeros(G.shape[:-2] + (6, 3 * G.shape[-2]))  # any number of nodes (EFG supports too)
    gx, gy, gz = G[..., 0], G[..., 1], G[..., 2]
    B[..., 0, 0::3] = gx
    B[..., 1, 1::3] = gy
    B[..., 2, 2::3] = gz
    B[..., 3, 0::3] = gy
    B[..., 3, 1::3] = gx
    B[..., 4, 1::3] = gz
    B[..., 4, 2::3] = gy
    B[..., 5, 0::3] = gz
    B[..., 5, 2::3] = gx
    return B


#: Element formulations of :func:`element_stiffness` (the scene key ``mesh.element``, pipeline.scene.ELEMENTS).
ELEMENTS = ("hex8", "hex8-bbar")


def mean_dilatation_bbar(B: np.ndarray, w: np.ndarray) -> np.ndarray:
    """B-bar of the mean-dilatation element (Hughes 1980): B_bar = B - B_vol + mean(B_vol).

    B: (Q, 6, 24) strain-displacement matrices at the quadrature points, w: (Q,) weights times det J.
    B_vol = (1/3) m m^T B with m = [1, 1, 1, 0, 0, 0]: each normal row carries a third of the divergence
    row b = B_xx + B_yy + B_zz; B_bar replaces it by a third of its volume mean int b dV / V, so the
    dilatation is one constant per element while the deviatoric strain is still the full trilinear one.
    """
    div = B[:, 0] + B[:, 1] + B[:, 2]  # (Q, 24) divergence of each DoF's shape function
    mean = np.einsum("q,qi->i", w, div) / np.sum(w)
    Bb = np.array(B, dtype=np.float64, copy=True)
    Bb[:, :3] += ((mean - div) / 3.0)[:, None, :]
    return Bb


def element_stiffness(X: np.ndarray, E: float, nu: float, element: str = "hex8") -> np.ndarray:
    """k_e = int B^T C B dV (24, 24) by 2x2x2 Gauss quadrature (paper eq. 2).

    ``element`` (one of :data:`ELEMENTS`): ``"hex8"`` full integration; ``"hex8-bbar"`` the mean-dilatation
    B-bar element, k_e = sum_q B_bar^T C B_bar w_q det J_q (:func:`mean_dilatation_bbar`), free of volumetric
    locking as nu -> 1/2 (benchmarks/RESULTS.md, locking-free element). Both pass the patch test and have
    exactly the 6 rigid-body zero modes.
    """
    pts, wts = gauss_2x2x2()
    G, detJ = physical_gradients(X, pts)
    B = strain_displacement(G)
    C = isotropic_elasticity(E, nu)
    if element == "hex8-bbar":
        B = mean_dilatation_bbar(B, wts * detJ)
    elif element != "hex8":
        raise ValueError(f"unknown element {element!r}: expected one of {', '.join(ELEMENTS)}")
    return np.einsum("q,qji,jk,qkl->il", wts * detJ, B, C, B)


def element_volume(X: np.ndarray) -> float:
    pts, wts = gauss_2x2x2()
    _, detJ = physical_gradients(X, pts)
    return float(np.sum(wts * detJ))


def stiffness_blocks(K: np.ndarray) -> np.ndarray:
    """(24, 24) -> (8, 8, 3, 3) nodal blocks K[a, b] coupling node a's force to node b's displacement."""
    return K.reshape(8, 3, 8, 3).transpose(0, 2, 1, 3).copy()
