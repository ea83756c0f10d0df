"""The Jacobi diagonal of the matrix-free operator with hanging nodes: diag(C^T K_R C), not diag(K_R).

A master node also carries what its hanging nodes see; diag(K_R) alone missed it, and on the MNI152 octree at
contrast 1e6 a master whose only stiff neighbour sat behind a hanging node got a diagonal 556x too small, the
Jacobi-scaled spectrum bound read 1283 instead of 14.8, and the multigrid's Chebyshev smoother (whose interval
comes from that bound) stopped smoothing: 3,441 CG iterations for one static solve, 440 after the fix."""

import dataclasses

import numpy as np
import pytest
import warp as wp
from scipy import sparse

from simulate import multigrid as mg
from simulate.model import Material, Model
from simulate.octree import octree_hex_mesh
from simulate.operator import ElementData, WarpedStiffnessOperator, constrained_diagonal_terms
from tests.conftest import random_rotation

SPACING = np.array([0.01, 0.01, 0.01])


def _octree_with_random_materials(rng) -> Model:
    """An octree with hanging nodes whose elements get random materials of contrast 1e6, so that stiff
    elements sit behind hanging nodes of soft masters and the other way round."""
    lab = np.ones((16, 16, 16), np.int32)
    lab[6:9, 5:11, 4:12] = 2
    om = octree_hex_mesh(lab - 1, lab, SPACING, np.zeros(3), np.eye(3), max_level=3)
    assert om.constraints.count > 0
    material = rng.integers(0, 3, om.mesh.n_elements).astype(np.int32)
    mesh = dataclasses.replace(om.mesh, material=material)
    mats = (Material("soft", 1, 1e3, 0.3, 1000.0), Material("mid", 2, 5e4, 0.45, 1000.0),
            Material("stiff", 3, 1e9, 0.49, 1000.0))
    return Model(mesh=mesh, materials=mats, constraints=om.constraints)


def _assembled_diagonal(model, R: np.ndarray) -> np.ndarray:
    """diag(C^T K_R C), (N, 3), from the assembled rotated element matrices R K R^T (node-block-wise)."""
    mesh = model.mesh
    blocks = model.reference_stiffness()[mesh.material] * mesh.scale[:, None, None, None, None]
    blocks = np.einsum("exy,eabyz,ewz->eabxw", R, blocks, R)
    K = mg.assemble_elements(mesh.hexes.astype(np.int64), blocks, mesh.n_nodes)
    C3 = sparse.kron(model.constraints.matrix(mesh.n_nodes), sparse.identity(3), format="csr")
    return (C3.T @ K @ C3).diagonal().reshape(-1, 3)


@pytest.mark.parametrize("deterministic", [True, False])
@pytest.mark.parametrize("scalar", [wp.float64, wp.float32])
@pytest.mark.parametrize("rotated", [False, True])
def test_the_jacobi_diagonal_is_that_of_the_constrained_operator(deterministic, scalar, rotated, rng):
    model = _octree_with_random_materials(rng)
    mesh = model.mesh
    n = mesh.n_nodes
    R = np.stack([random_rotation(rng) for _ in range(mesh.n_elements)]) if rotated else \
        np.tile(np.eye(3), (mesh.n_elements, 1, 1))
    data = ElementData(scalar, "cpu", wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device="cpu"),
                       wp.array(mesh.material, dtype=wp.int32, device="cpu"), mesh.scale, model.reference_stiffness(),
                       model.lumped_mass(), model.constraints, 0.0, 1.0, deterministic=deterministic)
    data.R.assign(R.astype(data.np_dtype))
    mask = np.ones((n, 3))
    mask[model.constraints.node] = 0.0
    inv = data.vec3(np.zeros((n, 3)))
    data.jacobi_inverse(data.vec3(mask), inv)
    expected = _assembled_diagonal(model, R)
    independent = mask > 0
    rtol = 1e-12 if scalar == wp.float64 else 2e-6
    got = 1.0 / inv.numpy()[independent]
    assert np.allclose(got, expected[independent], rtol=rtol, atol=0.0)
    assert np.all(inv.numpy()[~independent] == 1.0)  # hanging DoFs: not solved for


def test_without_the_hanging_terms_the_diagonal_would_be_wrong(rng):
    """The terms exist and matter here: diag(K_R) alone differs from diag(C^T K_R C) at the masters."""
    model = _octree_with_random_materials(rng)
    mesh = model.mesh
    masters, ptr, *_ = constrained_diagonal_terms(mesh.hexes, model.constraints, mesh.n_nodes)
    assert masters.size == np.unique(model.constraints.master).size
    blocks = model.reference_stiffness()[mesh.material] * mesh.scale[:, None, None, None, None]
    plain = mg.assemble_elements(mesh.hexes.astype(np.int64), blocks, mesh.n_nodes).diagonal().reshape(-1, 3)
    full = _assembled_diagonal(model, np.tile(np.eye(3), (mesh.n_elements, 1, 1)))
    ratio = full[masters] / plain[masters]
    assert ratio.max() > 10.0  # stiff elements behind hanging nodes of masters with softer neighbours


def test_the_jacobi_scaled_spectrum_bound_of_the_octree_stays_that_of_its_elements(rng):
    """lambda_max(D^-1 A) of the constrained operator with its true diagonal is bounded by the element-wise
    bound (at most 8 corners x lambda_max of one element's D_e^-1 K_e, about 2.5 for hex8): it was 87x that on
    the MNI152 octree."""
    from simulate.kernels.pcg import JacobiPreconditioner
    from simulate.preconditioner import lanczos_estimate

    model = _octree_with_random_materials(rng)
    mesh = model.mesh
    data = ElementData(wp.float64, "cpu", wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device="cpu"),
                       wp.array(mesh.material, dtype=wp.int32, device="cpu"), mesh.scale, model.reference_stiffness(),
                       model.constraints.matrix(mesh.n_nodes).T @ model.lumped_mass(), model.constraints, 0.0, 1.0)
    mask = np.ones((mesh.n_nodes, 3))
    mask[mesh.nodes[:, 0] < 1e-9] = 0.0
    mask[model.constraints.node] = 0.0
    m = data.vec3(mask)
    inv = data.vec3(np.zeros((mesh.n_nodes, 3)))
    data.jacobi_inverse(m, inv)
    lam = lanczos_estimate(WarpedStiffnessOperator(data, m), JacobiPreconditioner(inv), mesh.n_nodes, data.k.vec3,
                              data.device)
    assert lam < 20.0


@pytest.mark.parametrize("scalar", [wp.float64, wp.float32])
@pytest.mark.parametrize("rotated", [False, True])
def test_the_block_jacobi_inverse_is_that_of_the_constrained_operators_node_blocks(scalar, rotated, rng):
    """Each node's 3x3 block of P (c_mass M + c_stiff C^T K_R C) P + (I - P), inverted: against the assembled
    matrix, with hanging nodes, a partly masked node and mass."""
    model = _octree_with_random_materials(rng)
    mesh = model.mesh
    n = mesh.n_nodes
    R = np.stack([random_rotation(rng) for _ in range(mesh.n_elements)]) if rotated else \
        np.tile(np.eye(3), (mesh.n_elements, 1, 1))
    mass = model.constraints.matrix(n).T @ model.lumped_mass()
    c_mass, c_stiff = 3.0, 0.5
    data = ElementData(scalar, "cpu", wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device="cpu"),
                       wp.array(mesh.material, dtype=wp.int32, device="cpu"), mesh.scale, model.reference_stiffness(),
                       mass, model.constraints, c_mass, c_stiff)
    data.R.assign(R.astype(data.np_dtype))
    mask = np.ones((n, 3))
    mask[model.constraints.node] = 0.0
    mask[np.flatnonzero(mesh.nodes[:, 0] < 1e-9)[:3], 1] = 0.0  # a roller: only y held
    out = wp.zeros(n, dtype=data.k.mat33, device="cpu")
    data.block_jacobi_inverse(data.vec3(mask), out)
    blocks = model.reference_stiffness()[mesh.material] * mesh.scale[:, None, None, None, None]
    blocks = np.einsum("exy,eabyz,ewz->eabxw", R, blocks, R)
    K = mg.assemble_elements(mesh.hexes.astype(np.int64), blocks, n)
    C3 = sparse.kron(model.constraints.matrix(n), sparse.identity(3), format="csr")
    A = (c_stiff * (C3.T @ K @ C3) + c_mass * sparse.diags(np.repeat(mass, 3))).tocsr()
    m = mask.reshape(-1)
    A = (sparse.diags(m) @ A @ sparse.diags(m) + sparse.diags(1.0 - m)).tocsr()
    idx = (3 * np.arange(n)[:, None, None] + np.arange(3)[None, :, None]).repeat(3, axis=2)
    expected = np.linalg.inv(np.asarray(A[idx.reshape(-1), np.swapaxes(idx, 1, 2).reshape(-1)]).reshape(n, 3, 3))
    rtol = 1e-10 if scalar == wp.float64 else 1e-4
    err = np.linalg.norm(out.numpy() - expected, axis=(1, 2)) / np.linalg.norm(expected, axis=(1, 2))
    assert err.max() <= rtol, err.max()
