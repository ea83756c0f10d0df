"""Bit-reproducible element sums (issue 13): the node-centric gather over the node -> (element, corner) CSR
gives what the float-atomic scatter gives, to round-off, for every product (float64, float32, mixed), the
Jacobi diagonal, the forces and the hanging-node gather C^T, on a two-material voxel mesh and an octree mesh
with hanging nodes; the CSR covers every (element, corner) once, in element order."""

import numpy as np
import pytest
import warp as wp

from simulate.kernels.elastic import NodeIncidence, element_forces, element_rotations
from simulate.kernels.precision import rotations_to_single
from simulate.model import Material, Model
from simulate.octree import octree_hex_mesh
from simulate.operator import ElementData, MixedPrecisionOperator, SinglePrecisionOperator, WarpedStiffnessOperator
from simulate.voxel_mesh import voxel_hex_mesh
from tests.conftest import random_rotation

DEV = "cpu"
SPACING = np.array([0.01, 0.012, 0.009])
C_MASS, C_STIFF = 0.7, 1.3
MATERIALS = (Material("soft", 1, 1e4, 0.3, 1000.0), Material("stiff", 2, 1e8, 0.45, 1500.0))


def _voxel_model() -> Model:
    labels = np.ones((6, 5, 4), np.int32)
    labels[2:5, 1:4, 2:] = 2  # a stiff inclusion touching the top
    mesh = voxel_hex_mesh(labels, SPACING, np.zeros(3), np.eye(3), {1: 0, 2: 1})
    return Model(mesh=mesh, materials=MATERIALS)


def _octree_model() -> Model:
    lab = np.ones((16, 16, 16), np.int32)
    lab[:, :, 10:] = 2
    om = octree_hex_mesh(lab - 1, lab, SPACING, np.zeros(3), np.eye(3), max_level=3)
    assert om.constraints.count > 0
    return Model(mesh=om.mesh, materials=MATERIALS, constraints=om.constraints)


MODELS = {"voxel": _voxel_model, "octree": _octree_model}


@pytest.fixture(params=sorted(MODELS), scope="module")
def case(request):
    """The model, two float64 ElementData over it (gathered, atomic) with the same random rotations, and a
    random mask (some DoFs prescribed; hanging nodes are never solved for)."""
    model = MODELS[request.param]()
    mesh = model.mesh
    rng = np.random.default_rng(7)
    c = model.constraints
    mass = c.matrix(mesh.n_nodes).T @ model.lumped_mass() if c.count else model.lumped_mass()
    hexes = wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device=DEV)
    material = wp.array(mesh.material.astype(np.int32), dtype=wp.int32, device=DEV)
    R = np.stack([random_rotation(rng) for _ in range(mesh.n_elements)])
    data = {}
    for det in (True, False):
        d = ElementData(wp.float64, DEV, hexes, material, mesh.scale, model.reference_stiffness(), mass, c,
                        C_MASS, C_STIFF, deterministic=det)
        d.R.assign(R)
        data[det] = d
    mask = (rng.random((mesh.n_nodes, 3)) > 0.2).astype(np.float64)
    if c.count:
        mask[c.node] = 0.0
    return model, data, mask, rng


def _close(a: np.ndarray, b: np.ndarray, rtol: float) -> None:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = np.max(np.abs(b))
    assert scale > 0
    err = np.max(np.abs(a - b)) / scale
    assert err <= rtol, err


def test_csr_covers_every_element_corner_once_in_element_order(case):
    model = case[0]
    hexes = model.mesh.hexes
    inc = NodeIncidence(hexes, model.mesh.n_nodes, DEV)
    offsets, corners = inc.offsets.numpy(), inc.corners.numpy()
    assert offsets[0] == 0 and offsets[-1] == hexes.size and np.all(np.diff(offsets) >= 0)
    assert np.array_equal(np.sort(corners), np.arange(hexes.size))  # every (element, corner) exactly once
    flat = hexes.reshape(-1)
    for i in range(model.mesh.n_nodes):
        mine = corners[offsets[i]:offsets[i + 1]]
        assert np.all(flat[mine] == i)  # each entry names a corner of node i
        assert np.all(np.diff(mine) > 0)  # ascending 8 e + a: summed in element order
    assert np.array_equal(np.diff(offsets), np.bincount(flat, minlength=model.mesh.n_nodes))


def test_float64_product_gathered_equals_atomic(case):
    model, data, mask, rng = case
    x = rng.normal(size=(model.mesh.n_nodes, 3))
    out = {}
    for det, d in data.items():
        op = WarpedStiffnessOperator(d, d.vec3(mask))
        z = d.vec3(np.zeros_like(x))
        op.apply(d.vec3(x), z)
        out[det] = z.numpy()
    _close(out[True], out[False], 1e-14)


def test_float32_and_mixed_products_gathered_equal_atomic(case):
    model, data, mask, rng = case
    x = rng.normal(size=(model.mesh.n_nodes, 3)).astype(np.float32)
    for kind in (SinglePrecisionOperator, MixedPrecisionOperator):
        out = {}
        for det, d in data.items():
            op = kind(d, mask)
            op.copy_rotations(d.R)
            z = wp.zeros(model.mesh.n_nodes, dtype=wp.vec3f, device=DEV)
            op.apply(wp.array(x, dtype=wp.vec3f, device=DEV), z)
            out[det] = z.numpy()
        # both round to float32 once (the mixed product) or sum in float32 (the single one)
        _close(out[True], out[False], 1e-6)


def test_jacobi_diagonal_gathered_equals_atomic(case):
    model, data, mask, _ = case
    inv = {}
    for det, d in data.items():
        out = d.vec3(np.zeros((model.mesh.n_nodes, 3)))
        d.jacobi_inverse(d.vec3(mask), out)
        inv[det] = out.numpy()
        diag = d.vec3(np.zeros((model.mesh.n_nodes, 3)))
        d.stiffness_diagonal(diag)
        inv[det, "diag"] = diag.numpy()
    _close(inv[True], inv[False], 1e-14)
    _close(inv[True, "diag"], inv[False, "diag"], 1e-14)


@pytest.mark.parametrize("scalar", [wp.float64, wp.float32])
def test_forces_gathered_equal_atomic(case, scalar):
    model, _, _, rng = case
    mesh = model.mesh
    npd = np.float64 if scalar == wp.float64 else np.float32
    k_vec3 = wp.types.vector(3, scalar)
    k_mat33 = wp.types.matrix((3, 3), scalar)
    X = mesh.nodes
    q = random_rotation(rng)  # a large rotation plus a stretch: non-trivial rotations and forces
    u = (X - X.mean(0)) @ (q @ (np.eye(3) + 0.05 * rng.normal(size=(3, 3)))).T + X.mean(0) - X
    v = rng.normal(size=X.shape)

    def A(a, dtype=k_vec3):
        return wp.array(np.ascontiguousarray(a, dtype=npd), dtype=dtype, device=DEV)

    hexes = wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device=DEV)
    material = wp.array(mesh.material.astype(np.int32), dtype=wp.int32, device=DEV)
    scale = wp.array(mesh.scale.astype(npd), dtype=scalar, device=DEV)
    K = A(model.reference_stiffness(), k_mat33)
    R = wp.zeros(mesh.n_elements, dtype=k_mat33, device=DEV)
    Xw, uw, vw = A(X), A(u), A(v)
    element_rotations(Xw, uw, hexes, scale, A(model.reference_center_gradients()), R,
                      tol=1e-12 if scalar == wp.float64 else 1e-6)
    results = {}
    incidence = NodeIncidence(mesh.hexes, mesh.n_nodes, DEV)
    for label, kw in (("atomic", {"deterministic": False}), ("gathered", {"incidence": incidence}),
                      ("built here", {})):
        f = wp.zeros(mesh.n_nodes, dtype=k_vec3, device=DEV)
        kv = wp.zeros(mesh.n_nodes, dtype=k_vec3, device=DEV)
        en = wp.zeros(mesh.n_elements, dtype=scalar, device=DEV)
        element_forces(Xw, uw, vw, hexes, material, scale, K, R, f, kv, en, **kw)
        results[label] = (f.numpy(), kv.numpy(), en.numpy())
    rtol = 1e-14 if scalar == wp.float64 else 1e-6
    for label in ("gathered", "built here"):
        for got, ref in zip(results[label], results["atomic"], strict=True):
            _close(got, ref, rtol)


def test_hanging_gather_equals_atomic():
    model = _octree_model()
    rng = np.random.default_rng(3)
    c = model.constraints
    hexes = wp.array(model.mesh.hexes.astype(np.int32), dtype=wp.int32, device=DEV)
    material = wp.array(model.mesh.material.astype(np.int32), dtype=wp.int32, device=DEV)
    f0 = rng.normal(size=(model.mesh.n_nodes, 3))
    out = {}
    for det in (True, False):
        d = ElementData(wp.float64, DEV, hexes, material, model.mesh.scale, model.reference_stiffness(),
                        model.lumped_mass(), c, C_MASS, C_STIFF, deterministic=det)
        f = d.vec3(f0)
        d.gather(f)
        out[det] = f.numpy()
    _close(out[True], out[False], 1e-14)
    ref = c.matrix(model.mesh.n_nodes).T @ f0  # C^T f, the hanging rows emptied
    _close(out[True], ref, 1e-14)
    assert np.all(out[True][c.node] == 0.0)


def test_one_corner_buffer_serves_every_precision_in_any_order(case):
    # the float32 products use the float64 buffer's memory; interleaved products still give their own answer,
    # and on the CPU the gather sums in the serial scatter's order, so every result is the atomic one to the bit
    model, data, mask, rng = case
    d, ref = data[True], data[False]
    single = SinglePrecisionOperator(d, mask)
    assert single.single.incidence is d.incidence
    assert d.incidence.parts(wp.float32).ptr == d.incidence.parts(wp.float64).ptr
    single.copy_rotations(d.R)
    op64, op64_ref = WarpedStiffnessOperator(d, d.vec3(mask)), WarpedStiffnessOperator(ref, ref.vec3(mask))
    x = rng.normal(size=(model.mesh.n_nodes, 3))
    x32 = wp.array(x.astype(np.float32), dtype=wp.vec3f, device=DEV)
    z64, z64_ref = d.vec3(np.zeros_like(x)), d.vec3(np.zeros_like(x))
    z32 = wp.zeros(model.mesh.n_nodes, dtype=wp.vec3f, device=DEV)
    op64_ref.apply(d.vec3(x), z64_ref)
    op64.apply(d.vec3(x), z64)
    first = z64.numpy().copy()
    single.apply(x32, z32)
    op64.apply(d.vec3(x), z64)
    assert np.array_equal(z64.numpy(), first)
    assert np.array_equal(first, z64_ref.numpy())
    assert d.incidence.nbytes == 4 * (model.mesh.n_nodes + 1) + 4 * 8 * model.mesh.n_elements \
        + 24 * 8 * model.mesh.n_elements


def test_the_float32_data_shares_the_hanging_layout_and_is_the_data_made_on_its_own():
    """The float32 operator's data takes the float64 data's hanging-node layout (index arrays and diagonal terms,
    made once per mesh) and rounds the weights itself: its diagonal and product are those of float32 data that
    made its own layout, to the bit."""
    model = _octree_model()
    c = model.constraints
    assert c.count > 0
    hexes = wp.array(model.mesh.hexes.astype(np.int32), dtype=wp.int32, device=DEV)
    material = wp.array(model.mesh.material.astype(np.int32), dtype=wp.int32, device=DEV)
    args = (hexes, material, model.mesh.scale, model.reference_stiffness(), model.lumped_mass(), c, C_MASS, C_STIFF)
    d = ElementData(wp.float64, DEV, *args)
    mask = np.ones((model.mesh.n_nodes, 3))
    mask[c.node] = 0.0
    single = SinglePrecisionOperator(d, mask)
    assert single.single.hanging is d.hanging and d.hanging.n_hanging == c.count
    own = ElementData(wp.float32, DEV, *args)
    assert own.hanging is not d.hanging
    rng = np.random.default_rng(5)
    R = wp.array(np.stack([random_rotation(rng) for _ in range(model.mesh.n_elements)]), dtype=wp.mat33d, device=DEV)
    single.copy_rotations(R)
    rotations_to_single(R, own.R)
    own_mask = own.vec3(mask)
    own_op = WarpedStiffnessOperator(own, own_mask)
    x = wp.array(rng.normal(size=(model.mesh.n_nodes, 3)).astype(np.float32), dtype=wp.vec3f, device=DEV)
    y, diag, y_own, diag_own = (wp.zeros_like(x) for _ in range(4))
    single.apply(x, y)
    single.jacobi_inverse(diag)
    own_op.apply(x, y_own)
    own.jacobi_inverse(own_mask, diag_own)
    assert np.array_equal(y.numpy(), y_own.numpy())
    assert np.array_equal(diag.numpy(), diag_own.numpy())
    with pytest.raises(ValueError, match="hanging layout"):
        ElementData(wp.float32, DEV, *args[:5], c.__class__(c.node[:-1], c.row_ptr[:-1], c.master[:c.row_ptr[-2]],
                                                          c.weight[:c.row_ptr[-2]]), C_MASS, C_STIFF,
                    hanging=d.hanging)
