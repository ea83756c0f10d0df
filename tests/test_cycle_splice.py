"""After a cut, the device cycle splices its levels from the cycle before (simulate.preconditioner; the rows the
hierarchy patch made anew, multigrid.RowChanges): the rows a cut left alone are copied on the device, the others
converted and sent. The result must be the cycle made anew from the patched hierarchy, array for array and bit
for bit, on every level, over cuts after cuts, trilinear and smoothed, and with several levels patched."""

import dataclasses

import numpy as np
import pytest
import warp as wp
import warp.sparse as wps
from scipy import sparse

from simulate.boundary import resolve
from simulate.hierarchy_patch import patch_hierarchy
from simulate.kernels.sparse_rows import splice_rows
from simulate.multigrid import build_hierarchy
from simulate.preconditioner import (MultigridPreconditioner, SmoothedTransfer, Transfer, bsr_from_dense,
                                     bsr_from_scipy)
from simulate.settings import SolverSettings
from simulate import simulation
from simulate.simulation import Simulation
from simulate import refinement as rf
from tests.test_hierarchy_patch import HELD, H, _arguments, _coarse_octree, _cut, _layered, _refined_patch, _square


class _Identity:
    """A fine 'operator' and Jacobi of the right size: the comparison is of the coarse levels' arrays."""

    def __init__(self, n, scalar):
        self.inv_diag = wp.full(n, wp.types.vector(3, scalar)(1.0, 1.0, 1.0), dtype=wp.types.vector(3, scalar))

    def apply(self, x, out):
        wp.copy(out, x)


def _cycle(h, scalar, previous=None):
    n = h.prolongations[0].shape[0] // 3
    ident = _Identity(n, scalar)
    return MultigridPreconditioner(h, ident, ident, scalar, "cpu", fine_lam_max=1.0, previous=previous)


def _same(a: wp.array, b: wp.array) -> bool:
    x, y = a.numpy(), b.numpy()
    return x.shape == y.shape and np.array_equal(x.view(np.uint8), y.view(np.uint8))


def _assert_same_cycle(spliced, fresh):
    assert len(spliced.levels) == len(fresh.levels)
    for a, b in zip(spliced.levels[1:], fresh.levels[1:], strict=True):
        A, B = a.operator.matrix, b.operator.matrix
        assert (A.nrow, A.ncol, A.nnz) == (B.nrow, B.ncol, B.nnz)
        assert _same(A.offsets, B.offsets) and _same(A.columns[:A.nnz], B.columns[:B.nnz])
        assert _same(A.values[:A.nnz], B.values[:B.nnz])
        assert _same(a.block_jacobi.blocks, b.block_jacobi.blocks)
        assert np.array_equal(a.block_jacobi.inverse_np, b.block_jacobi.inverse_np)
    for s, f in zip(spliced.transfers, fresh.transfers, strict=True):
        s, f = (s.base, f.base) if isinstance(s, SmoothedTransfer) else (s, f)
        if isinstance(f, Transfer):
            assert isinstance(s, Transfer)
            for x, y in zip((*s.prolong_csr, *s.restrict_csr), (*f.prolong_csr, *f.restrict_csr), strict=True):
                assert _same(x, y)
            assert (s.mask is None) == (f.mask is None) and (s.mask is None or _same(s.mask, f.mask))


@pytest.mark.parametrize("scalar", [wp.float32, wp.float64], ids=["float32", "float64"])
@pytest.mark.parametrize("smooth", [False, True], ids=["trilinear", "smoothed"])
def test_a_cycle_spliced_after_cuts_is_the_cycle_made_anew(smooth, scalar):
    """Three cuts in turn (one through, two partial), each cycle spliced from the one before: every level's BSR
    operator, block-Jacobi inverse and transfer equal a cycle made anew of the patched hierarchy, and so does the
    V-cycle's output."""
    n = 12
    model = _layered(n)
    h = build_hierarchy(*_arguments(model), smooth=smooth, coarsest_nodes=60)
    assert h.n_levels >= 4
    cycle = _cycle(h, scalar)
    cuts = [_square(0, (n // 2 + 0.5) * H),
            _square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)),
            _square(1, (n // 3 + 1.5) * H, lo=((n // 4) * H, -1.0))]
    rng = np.random.default_rng(3)
    for triangles in cuts:
        cut, cloning, _ = _cut(model, triangles)
        patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut), coarsest_nodes=60)
        assert patched.changes is not None and patched.changes.source == h.token
        spliced = _cycle(patched, scalar, previous=cycle)
        # level 1 and those below it that the patch patched (not those a grown level made it build anew)
        patched_levels = [r is not None for r in patched.changes.operator_rows]
        assert spliced.spliced_levels[0] and spliced.spliced_levels == patched_levels[:len(spliced.spliced_levels)]
        # some rows made anew, the others copied (on this 12^3 block a cut reaches most of level 1's rows, and
        # the smoothed transfers' wider rings all of them)
        rows = patched.changes.operator_rows[0]
        assert 0 < rows.size <= patched.operators[0].shape[0] // 3
        assert smooth or rows.size < patched.operators[0].shape[0] // 3
        fresh = _cycle(patched, scalar)
        assert not any(fresh.spliced_levels)
        _assert_same_cycle(spliced, fresh)
        vec3 = wp.types.vector(3, scalar)
        r = wp.array(rng.standard_normal((cut.mesh.n_nodes, 3)), dtype=vec3, device="cpu")
        z1, z2 = wp.zeros_like(r), wp.zeros_like(r)
        spliced.apply(r, z1)
        fresh.apply(r, z2)
        assert _same(z1, z2)
        model, h, cycle = cut, patched, spliced


@pytest.mark.parametrize("scalar", [wp.float32, wp.float64], ids=["float32", "float64"])
def test_a_cycle_spliced_after_a_refinement_is_the_cycle_made_anew(scalar):
    """A refinement numbers the fine mesh anew: the fine transfer is made whole, the coarse levels spliced where
    the patch regrouped them, and the result is the cycle made anew, bit for bit."""
    model = _coarse_octree()
    h = build_hierarchy(*_arguments(model), coarsest_nodes=60)
    cycle = _cycle(h, scalar)
    r = rf.refine(model, np.flatnonzero(model.mesh.level == model.mesh.level.max())[:2])
    patched = _refined_patch(model, h, r, coarsest_nodes=60)
    assert patched.changes.weight_rows[0] is None
    spliced = _cycle(patched, scalar, previous=cycle)
    assert spliced.spliced_levels[0]
    rows = patched.changes.operator_rows[0]
    assert 0 < rows.size < patched.operators[0].shape[0] // 3  # some rows made anew, most copied
    fresh = _cycle(patched, scalar)
    _assert_same_cycle(spliced, fresh)
    vec3 = wp.types.vector(3, scalar)
    x = wp.array(np.random.default_rng(5).standard_normal((r.model.mesh.n_nodes, 3)), dtype=vec3, device="cpu")
    z1, z2 = wp.zeros_like(x), wp.zeros_like(x)
    spliced.apply(x, z1)
    fresh.apply(x, z2)
    assert _same(z1, z2)


def test_a_cycle_of_another_hierarchy_is_not_spliced_from():
    """Given a cycle that is not of the hierarchy the patch came from (here: of the patched one itself), the
    cycle is made anew whole, not spliced from the wrong rows."""
    n = 12
    model = _layered(n)
    h = build_hierarchy(*_arguments(model))
    cut, cloning, _ = _cut(model, _square(0, (n // 2 + 0.5) * H))
    patched = patch_hierarchy(h, cloning.node_parent, *_arguments(cut))
    stranger = _cycle(build_hierarchy(*_arguments(model)), wp.float64)  # same model, another hierarchy object
    made = _cycle(patched, wp.float64, previous=stranger)
    assert not any(made.spliced_levels)
    _assert_same_cycle(made, _cycle(patched, wp.float64))


def test_a_run_after_a_cut_splices_its_cycle_and_steps_as_one_made_anew(monkeypatch):
    """Simulation.continued_after_cut splices the cycle of the run before (it has stepped: its cycle exists); the
    step after the cut equals, bit for bit, the step of a run whose cycle after the cut was made anew (its
    patched hierarchy stripped of the rows it changed)."""
    n = 12
    model = _layered(n)
    settings = SolverSettings(analysis="dynamic", corotational=True, dt=1e-3, steps=4, precision="float32",
                              preconditioner="multigrid")
    boundary = resolve(model.mesh, HELD, model.lumped_mass())
    runs = []
    for splice in (True, False):
        sim = Simulation(model, boundary, settings, device="cpu")
        sim.step()
        cut, cloning, _ = _cut(model, _square(0, (n // 2 + 0.5) * H, hi=(1.0, 0.07)))
        if not splice:
            monkeypatch.setattr(simulation, "patch_hierarchy", lambda *a, **k: dataclasses.replace(
                patch_hierarchy(*a, **k), changes=None))
        after = Simulation.continued_after_cut(sim, cut, resolve(cut.mesh, HELD, cut.lumped_mass()),
                                               cloning.node_parent)
        inner = after.preconditioner()
        inner = getattr(inner, "inner", inner)
        assert any(inner.spliced_levels) == splice
        stats = after.step()
        assert stats.converged
        runs.append((stats.cg_iterations, after.displacement()))
    assert runs[0][0] == runs[1][0]
    assert np.array_equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize("block", [False, True], ids=["scalar", "mat33"])
def test_splice_rows_copies_old_rows_and_fresh_ones_in_place(block):
    """The kernel against NumPy on a random compressed matrix: rows kept, rows replaced, rows appended, empty
    rows on both sides."""
    n_old, n = 30, 37
    old = sparse.random(n_old, 20, density=0.2, random_state=1, format="csr")
    old.sort_indices()
    rows = np.array([0, 3, 4, 5, 17, 29, 30, 31, 32, 33, 34, 35, 36])
    fresh = sparse.random(rows.size, 25, density=0.25, random_state=2, format="csr")
    fresh.sort_indices()
    expected = sparse.vstack([old, sparse.csr_matrix((n - n_old, 20))]).tolil()
    expected.resize(n, 25)
    expected[rows] = fresh
    expected = expected.tocsr()
    expected.sort_indices()

    def values(data, count):
        if not block:
            return wp.array(data, dtype=wp.float64, device="cpu")
        v = np.repeat(data, 9).reshape(-1, 3, 3) * (1.0 + np.arange(9).reshape(3, 3))
        return wp.array(v, dtype=wp.mat33d, device="cpu")

    lengths = np.r_[np.diff(old.indptr), np.zeros(n - n_old, int)]
    lengths[rows] = np.diff(fresh.indptr)
    offsets = np.r_[0, np.cumsum(lengths)].astype(np.int32)
    source = np.arange(n)
    source[rows] = -1 - np.arange(rows.size)
    nnz = int(offsets[-1])
    columns = wp.empty(nnz, dtype=wp.int32, device="cpu")
    out = wp.empty(nnz, dtype=wp.mat33d if block else wp.float64, device="cpu")
    i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=wp.int32, device="cpu")  # noqa: E731
    splice_rows(i32(source), i32(offsets), (i32(old.indptr), i32(old.indices), values(old.data, old.nnz)),
                (i32(fresh.indptr), i32(fresh.indices), values(fresh.data, fresh.nnz)), columns, out)
    assert np.array_equal(offsets, expected.indptr)
    assert np.array_equal(columns.numpy(), expected.indices)
    assert np.array_equal(out.numpy(), values(expected.data, expected.nnz).numpy())


def test_bsr_from_scipy_drops_the_blocks_zero_in_its_precision_as_warp_sparse_does():
    """bsr_from_scipy sets the arrays itself: the blocks it keeps are those warp.sparse's triplets keep (the
    ones zero in float32 dropped, also where the float64 value is not zero), and the products agree."""
    rng = np.random.default_rng(5)
    A = sparse.random(30, 30, density=0.2, random_state=4, format="lil")
    A[0:3, 3:6] = 1.0
    A = (A + A.T).tocsr()
    A.data[:7] = 1e-60  # zero in float32
    in_block = (A.indices >= 3) & (A.indices < 6) & (np.repeat(np.arange(30), np.diff(A.indptr)) < 3)
    A.data[in_block] = 0.0
    assert A.nnz > 0 and np.any(A.data == 0.0)  # an explicit zero block
    for dtype, scalar in ((np.float32, wp.float32), (np.float64, wp.float64)):
        M = bsr_from_scipy(A, dtype, "cpu")
        B = sparse.bsr_matrix(A, blocksize=(3, 3))
        block = wp.types.matrix((3, 3), scalar)
        rows = np.repeat(np.arange(10), np.diff(B.indptr)).astype(np.int32)
        W = wps.bsr_zeros(10, 10, block_type=block, device="cpu")
        wps.bsr_set_from_triplets(W, wp.array(rows, dtype=wp.int32, device="cpu"),
                                  wp.array(B.indices.astype(np.int32), dtype=wp.int32, device="cpu"),
                                  wp.array(B.data.astype(dtype), dtype=block, device="cpu"))
        assert M.nnz == W.nnz_sync()
        assert np.array_equal(M.offsets.numpy(), W.offsets.numpy())
        assert np.array_equal(M.columns.numpy()[:M.nnz], W.columns.numpy()[:W.nnz])
        assert np.array_equal(M.values.numpy()[:M.nnz], W.values.numpy()[:W.nnz])
        x = wp.array(rng.standard_normal((10, 3)), dtype=wp.types.vector(3, scalar), device="cpu")
        assert np.array_equal(wps.bsr_mv(M, x).numpy(), wps.bsr_mv(W, x).numpy())


def test_bsr_from_dense_keeps_the_nonzero_blocks_in_order():
    """The coarsest inverse's BSR matrix, set from its arrays: the nonzero blocks, row-major, and its product the
    dense one's."""
    rng = np.random.default_rng(6)
    M = rng.standard_normal((12, 12))
    M[0:3, 6:9] = 0.0
    M[9:12, :] = 0.0  # an empty block row
    B = bsr_from_dense(M, np.float64, "cpu")
    present = np.any(M.reshape(4, 3, 4, 3) != 0.0, axis=(1, 3))
    assert B.nnz == present.sum()
    assert np.array_equal(B.offsets.numpy(), np.r_[0, np.cumsum(present.sum(axis=1))])
    assert np.array_equal(B.columns.numpy()[:B.nnz], np.nonzero(present)[1])
    x = rng.standard_normal((4, 3))
    y = wps.bsr_mv(B, wp.array(x, dtype=wp.vec3d, device="cpu")).numpy()
    assert np.allclose(y.reshape(-1), M @ x.reshape(-1), rtol=1e-14, atol=1e-14)
