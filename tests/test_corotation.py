"""Co-rotational invariance, the eq. 8 polar iteration vs SVD, and the Warp kernels vs their NumPy reference."""

import numpy as np
import pytest
import warp as wp

from conftest import block_model, random_rotation, test_devices
from simulate import corotation
from simulate.kernels.elastic import elastic_kernels, element_forces, element_rotations


def _device_arrays(model, u, v, device, scalar):
    k = elastic_kernels(scalar)
    npd = np.float64 if scalar == wp.float64 else np.float32
    m = model.mesh
    A = lambda a, t=k.vec3: wp.array(np.ascontiguousarray(a, dtype=npd), dtype=t, device=device)  # noqa: E731
    arrs = dict(
        X=A(m.nodes), u=A(u), v=A(v),
        hexes=wp.array(m.hexes, dtype=wp.int32, device=device),
        material=wp.array(m.material, dtype=wp.int32, device=device),
        scale=wp.array(m.scale.astype(npd), dtype=scalar, device=device),
        K_table=wp.array(model.reference_stiffness().astype(npd), dtype=k.mat33, device=device),
        G_ref=A(model.reference_center_gradients()),
        R=wp.zeros(m.n_elements, dtype=k.mat33, device=device),
        f_int=wp.zeros(m.n_nodes, dtype=k.vec3, device=device),
        kv=wp.zeros(m.n_nodes, dtype=k.vec3, device=device),
        energy=wp.zeros(m.n_elements, dtype=scalar, device=device),
    )
    return arrs


def warp_forces(model, u, device="cpu", scalar=wp.float64, v=None):
    v = np.zeros_like(u) if v is None else v
    a = _device_arrays(model, u, v, device, scalar)
    element_rotations(a["X"], a["u"], a["hexes"], a["scale"], a["G_ref"], a["R"],
                      tol=1e-12 if scalar == wp.float64 else 1e-6)
    element_forces(a["X"], a["u"], a["v"], a["hexes"], a["material"], a["scale"], a["K_table"], a["R"],
                   a["f_int"], a["kv"], a["energy"])
    return a["f_int"].numpy().astype(np.float64), a["R"].numpy(), a["energy"].numpy(), a["kv"].numpy()


def numpy_forces(model, u):
    m = model.mesh
    G = model.reference_center_gradients()[None] / m.scale[:, None, None]
    X_e = m.nodes[m.hexes]
    x_e = X_e + u[m.hexes]
    R = corotation.polar_rotation(corotation.deformation_gradient(x_e, G))
    f_e, energy = corotation.corotated_forces(X_e, x_e, R, model.reference_stiffness()[0], m.scale)
    f = np.zeros_like(u)
    np.add.at(f, m.hexes.reshape(-1), f_e.reshape(-1, 3))
    return f, R, energy


@pytest.mark.parametrize("device", test_devices())
def test_rigid_rotation_gives_zero_elastic_force(device):
    model = block_model(shape=(4, 2, 3))
    X = model.mesh.nodes
    Q = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    u = X @ Q.T - X + np.array([0.3, -0.1, 0.2])
    f, R, energy, _ = warp_forces(model, u, device)
    scale = np.abs(model.reference_stiffness()).max() * np.abs(u).max()
    assert np.abs(f).max() <= 1e-10 * scale
    assert np.allclose(R, Q, atol=1e-12)
    assert np.abs(energy).max() <= 1e-12 * scale * np.abs(u).max()


@pytest.mark.parametrize("device", test_devices())
def test_rotating_a_deformed_body_rotates_its_forces(device, rng):
    model = block_model(shape=(3, 3, 2))
    X = model.mesh.nodes
    u = rng.normal(scale=1e-3, size=X.shape)
    f1, _, e1, _ = warp_forces(model, u, device)
    Q = random_rotation(rng)
    x2 = (X + u) @ Q.T
    f2, _, e2, _ = warp_forces(model, x2 - X, device)
    assert np.abs(f2 - f1 @ Q.T).max() <= 1e-9 * np.abs(f1).max()
    assert np.allclose(e2, e1, rtol=1e-9)


def test_eq8_polar_iteration_matches_svd(rng):
    F = np.array([random_rotation(rng) @ (np.eye(3) + 0.3 * rng.normal(size=(3, 3))) for _ in range(200)])
    F = F[np.linalg.det(F) > 0.05]
    R_ref = corotation.polar_rotation_svd(F)
    assert np.abs(corotation.polar_rotation(F) - R_ref).max() < 1e-12
    # the unscaled iteration of the paper converges to the same factor, only more slowly
    assert np.abs(corotation.polar_rotation(F, iterations=60, scaled=False) - R_ref).max() < 1e-10
    R = corotation.polar_rotation(F)
    assert np.allclose(np.einsum("eji,ejk->eik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_inverted_element_keeps_identity_rotation():
    F = np.diag([1.0, 1.0, -0.5])[None]
    assert np.allclose(corotation.polar_rotation(F), np.eye(3))


@pytest.mark.parametrize("device", test_devices())
@pytest.mark.parametrize("scalar", [wp.float64, wp.float32])
def test_warp_element_forces_agree_with_numpy_reference(device, scalar, rng):
    # random large displacement: rotations of tens of degrees plus stretch
    model = block_model(shape=(3, 2, 2), spacing=(0.01, 0.012, 0.008))
    X = model.mesh.nodes
    Q = random_rotation(rng)
    u = (X - X.mean(0)) @ (Q @ (np.eye(3) + 0.05 * rng.normal(size=(3, 3)))).T + X.mean(0) - X
    u += rng.normal(scale=2e-4, size=X.shape)
    f_ref, R_ref, e_ref = numpy_forces(model, u)
    f, R, e, _ = warp_forces(model, u, device, scalar)
    tol = 1e-10 if scalar == wp.float64 else 2e-4
    assert np.abs(R - R_ref).max() < (1e-12 if scalar == wp.float64 else 1e-5)
    assert np.linalg.norm(f - f_ref) <= tol * np.linalg.norm(f_ref)
    assert np.allclose(e, e_ref, rtol=tol * 10)


@pytest.mark.parametrize("device", test_devices())
def test_warped_stiffness_product_matches_numpy(device, rng):
    model = block_model(shape=(2, 2, 2))
    X = model.mesh.nodes
    Q = random_rotation(rng)
    u = X @ Q.T - X
    v = rng.normal(size=X.shape)
    _, R, _, kv = warp_forces(model, u, device, wp.float64, v=v)
    m = model.mesh
    ref_e = corotation.warped_stiffness_apply(R, model.reference_stiffness()[0], m.scale, v[m.hexes])
    ref = np.zeros_like(v)
    np.add.at(ref, m.hexes.reshape(-1), ref_e.reshape(-1, 3))
    assert np.linalg.norm(kv - ref) <= 1e-12 * np.linalg.norm(ref)


def test_float32_forces_do_not_depend_on_where_the_body_sits(rng):
    """The kernel never subtracts world coordinates in float32 (it works relative to node 0 and
    builds F = I + sum u (x) G), so a body 1 km from the origin gets the same forces as one at it.
    Subtracting world positions instead loses ~eps * |X| / |u| = 6e-8 * 1e3 / 1e-4, i.e. everything."""
    near = block_model(shape=(3, 2, 2))
    far = block_model(shape=(3, 2, 2), origin=(1000.0, -1000.0, 500.0))
    u = rng.normal(scale=1e-4, size=near.mesh.nodes.shape)
    f64, _, _, _ = warp_forces(near, u, "cpu", wp.float64)
    f_far, _, _, _ = warp_forces(far, u, "cpu", wp.float32)
    assert np.linalg.norm(f_far - f64) <= 1e-4 * np.linalg.norm(f64)
