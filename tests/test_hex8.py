"""The reference hexahedron: partition of unity, gradients, stiffness symmetry and rigid-body null space."""

import numpy as np

from simulate import hex8


def test_shape_functions_partition_of_unity_and_linear_reproduction(rng):
    xi = rng.uniform(-1, 1, size=(50, 3))
    N = hex8.shape_functions(xi)
    assert np.allclose(N.sum(axis=1), 1.0, atol=1e-14)
    # trilinear interpolation reproduces the reference coordinates exactly
    assert np.allclose(N @ hex8.HEX_CORNERS, xi, atol=1e-14)
    assert np.allclose(hex8.shape_functions(hex8.HEX_CORNERS), np.eye(8), atol=1e-15)


def test_gradients_match_finite_differences(rng):
    xi = rng.uniform(-0.9, 0.9, size=(5, 3))
    G = hex8.shape_gradients_reference(xi)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (hex8.shape_functions(xi + e) - hex8.shape_functions(xi - e)) / (2 * h)
        assert np.allclose(G[..., k], fd, atol=1e-9)


def test_element_stiffness_symmetric_with_six_rigid_modes():
    X = (hex8.HEX_CORNERS + 1) / 2 * np.array([0.02, 0.01, 0.015])
    K = hex8.element_stiffness(X, 1e6, 0.3)
    assert np.allclose(K, K.T, rtol=0, atol=1e-9 * np.abs(K).max())
    w = np.linalg.eigvalsh(K)
    assert np.sum(np.abs(w) < 1e-9 * w.max()) == 6  # 3 translations + 3 rotations
    assert np.all(w > -1e-9 * w.max())


def test_stiffness_scales_linearly_with_size():
    X = (hex8.HEX_CORNERS + 1) / 2 * 0.01
    K1 = hex8.element_stiffness(X, 2e6, 0.25)
    K2 = hex8.element_stiffness(2 * X, 2e6, 0.25)
    assert np.allclose(K2, 2 * K1, rtol=1e-12)
    assert np.isclose(hex8.element_volume(2 * X), 8 * hex8.element_volume(X), rtol=1e-14)


def test_uniform_strain_energy_matches_continuum():
    # a constant strain eps stores 1/2 eps:C:eps * V exactly
    X = (hex8.HEX_CORNERS + 1) / 2 * np.array([0.02, 0.01, 0.015])
    E, nu = 3e6, 0.35
    A = np.array([[1e-3, 2e-4, 0], [2e-4, -5e-4, 1e-4], [0, 1e-4, 3e-4]])
    u = X @ A.T
    K = hex8.element_stiffness(X, E, nu)
    eps = 0.5 * (A + A.T)
    voigt = np.array([eps[0, 0], eps[1, 1], eps[2, 2], 2 * eps[0, 1], 2 * eps[1, 2], 2 * eps[2, 0]])
    C = hex8.isotropic_elasticity(E, nu)
    assert np.isclose(0.5 * u.ravel() @ K @ u.ravel(), 0.5 * voigt @ C @ voigt * hex8.element_volume(X), rtol=1e-12)
