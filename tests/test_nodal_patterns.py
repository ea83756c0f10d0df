"""Load and displacement patterns kept on the nodes they load (simulate.boundary.NodalPatterns): the same fields
as the dense (P, N, 3) arrays they replace, on the host and (the Warp twin) on the device."""

import numpy as np
import pytest
import warp as wp

from simulate.boundary import (BoundaryConditions, Constraint, Gravity, LoadCurve, NodalPatterns, PointLoad,
                               Selection, Traction, resolve)
from simulate.kernels.elastic import combine_patterns
from simulate.model import Material, Model
from simulate.voxel_mesh import voxel_hex_mesh

H = 0.01


def _model(n=6):
    labels = np.ones((n, n, n), np.int32)
    labels[:, :, : n // 2] = 2
    mesh = voxel_hex_mesh(labels, np.full(3, H), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    return Model(mesh, (Material("soft", 1, 1e5, 0.4, 1000.0), Material("stiff", 2, 1e7, 0.3, 1500.0)))


def _random_dense(rng, p=3, n=40, share=0.2):
    dense = rng.standard_normal((p, n, 3))
    dense[:, rng.random(n) > share] = 0.0
    dense[1, rng.random(n) > 0.5] = 0.0  # patterns that load different node sets
    return dense


def test_patterns_from_dense_give_the_dense_fields_back_and_their_sums():
    rng = np.random.default_rng(4)
    dense = _random_dense(rng)
    patterns = NodalPatterns.from_dense(dense)
    assert np.array_equal(patterns.dense(), dense)
    assert patterns.nodes.size == np.count_nonzero(np.any(dense != 0.0, axis=(0, 2)))
    w = rng.standard_normal(3)
    assert np.allclose(patterns.combined(w), np.einsum("p,pni->ni", w, dense), rtol=0, atol=1e-14)
    assert np.allclose(patterns.totals(), dense.sum(axis=1), rtol=0, atol=1e-13)


def test_stacked_parts_sum_a_node_listed_twice():
    patterns = NodalPatterns.stacked(10, [(np.array([7, 2, 7]), np.array([[1.0, 0, 0], [0, 2.0, 0], [0.5, 0, 0]])),
                                          (np.array([4]), np.array([[0, 0, -3.0]]))])
    dense = patterns.dense()
    assert np.array_equal(patterns.nodes, [2, 4, 7])
    assert np.array_equal(dense[0, 7], [1.5, 0, 0]) and np.array_equal(dense[0, 2], [0, 2.0, 0])
    assert np.array_equal(dense[1, 4], [0, 0, -3.0]) and not dense[1, [2, 7]].any()
    assert len(NodalPatterns.none(10)) == 0 and not NodalPatterns.none(10).combined([]).any()


@pytest.mark.parametrize("nodes, values, message", [
    (np.array([3, 1]), np.zeros((1, 2, 3)), "sorted, unique"),
    (np.array([1, 10]), np.zeros((1, 2, 3)), "below 10"),
    (np.array([1, 2]), np.zeros((1, 3, 3)), "not \\(P, K, 3\\)"),
])
def test_malformed_patterns_are_refused(nodes, values, message):
    with pytest.raises(ValueError, match=message):
        NodalPatterns(10, nodes, values)


def test_a_face_traction_is_kept_on_the_face_nodes_only_and_loads_its_area():
    """A traction on the top face (n x n squares of H^2): (n + 1)^2 nodes carry it, its resultant is value x area;
    a point load one node; gravity every node, m g in all."""
    n = 6
    model = _model(n)
    top = Selection(face="zmax")
    bc = BoundaryConditions(tractions=(Traction(top, (0.0, 0.0, -1e3)),),
                            point_loads=(PointLoad((0.0, 0.0, 0.0), (1.0, 2.0, 3.0)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    assert rb.force_patterns.nodes.size == (n + 1) ** 2 + 1
    assert rb.force_patterns.totals()[0] == pytest.approx([0.0, 0.0, -1e3 * (n * H) ** 2], rel=1e-12, abs=1e-15)
    assert np.array_equal(rb.force_patterns.totals()[1], [1.0, 2.0, 3.0])
    heavy = resolve(model.mesh, BoundaryConditions(gravity=Gravity((0.0, 0.0, -9.81))), model.lumped_mass())
    assert heavy.force_patterns.nodes.size == model.mesh.n_nodes
    assert heavy.force_patterns.totals()[0, 2] == pytest.approx(-9.81 * model.lumped_mass().sum(), rel=1e-12)


def test_a_held_face_with_a_value_prescribes_it_on_its_nodes_and_components_only():
    model = _model()
    held = Constraint(Selection(face="xmax"), components=(True, False, True), value=(1e-3, 5.0, -2e-3),
                      curve=LoadCurve())
    rb = resolve(model.mesh, BoundaryConditions(constraints=(held,)), model.lumped_mass())
    on = Selection(face="xmax").node_mask(model.mesh)
    assert np.array_equal(rb.target_patterns.nodes, np.flatnonzero(on))
    assert np.array_equal(rb.target_patterns.values[0], np.tile([1e-3, 0.0, -2e-3], (on.sum(), 1)))
    assert np.array_equal(rb.free_mask[on], np.tile([0.0, 1.0, 0.0], (on.sum(), 1)))


def test_the_device_combination_is_the_host_one_bit_for_bit():
    """The Warp twin of NodalPatterns.combined: weights summed over the patterns in order, on every node (the
    others zeroed, where they held something before)."""
    wp.config.quiet = True
    rng = np.random.default_rng(11)
    dense = _random_dense(rng, p=3, n=50)
    patterns = NodalPatterns.from_dense(dense)
    w = rng.standard_normal(3)
    nodes = wp.array(patterns.nodes.astype(np.int32), dtype=wp.int32, device="cpu")
    values = wp.array(patterns.values, dtype=wp.vec3d, device="cpu")
    out = wp.array(np.full((50, 3), 7.0), dtype=wp.vec3d, device="cpu")
    combine_patterns(nodes, values, wp.array(w, dtype=wp.float64, device="cpu"), out)
    expected = np.zeros((50, 3))
    for p in range(3):  # the kernel's order of the sum
        expected += w[p] * dense[p]
    assert np.array_equal(out.numpy(), expected)
    with pytest.raises(ValueError, match="2 weights for 3 patterns"):
        combine_patterns(nodes, values, wp.array(w[:2], dtype=wp.float64, device="cpu"), out)
