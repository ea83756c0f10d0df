"""Preconditioners of the PCG (simulate.kernels.pcg): objects with ``apply(r, z)``, z = M^-1 r.

- :class:`JacobiPreconditioner` (simulate.kernels.pcg): the inverse diagonal (the landed solver's,
  now one choice of several).
- :class:`MultigridPreconditioner`: one symmetric V-cycle over a simulate.multigrid.Hierarchy:
  Chebyshev smoothing with the Jacobi (fine) or 3x3 block-Jacobi (coarse) diagonal, Galerkin coarse
  operators as warp.sparse BSR matrices, a dense inverse on the coarsest level (applied in float64
  whatever the vectors' precision), co-rotation through one rotation per level-1 node. Pre- and
  post-smoothing are the same Chebyshev polynomial, so the cycle is symmetric positive definite and CG
  stays valid with it (tests/test_multigrid.py checks it on random vectors).

Every object owns its work vectors and matrices. After a cut, a cycle is made from the one before
(``MultigridPreconditioner(previous=...)``): each level's BSR operator, block-Jacobi inverse and transfer is
that one's with the rows the hierarchy patch made anew (multigrid.RowChanges) spliced in on the device
(simulate.kernels.sparse_rows), the same arrays as made anew.
"""

from __future__ import annotations

import numpy as np
import warp as wp
import warp.sparse as wps
from scipy import sparse

from simulate.captures import LOADED, captured
from simulate.index_ranges import union
from simulate.kernels import multigrid as mgk
from simulate.kernels.pcg import (
    JacobiPreconditioner, diagonal_scale, inner_product, record_products, scaled_add_logged,
)
from simulate.kernels.sparse_rows import spliced_matrix
from simulate.multigrid import Hierarchy
from simulate.operator import identity_rotations
from simulate.row_patched import take_rows, whole
from simulate.spectrum import (
    LANCZOS_STEPS, cg_products, coefficients_from_products, host_lanczos_estimate, log_size, ritz_top,
    run_steps,
)

__all__ = ["JacobiPreconditioner", "MultigridPreconditioner", "lanczos_estimate", "replayed_steps",
           "run_as_graph", "ChebyshevSmoother", "BlockDiagonalPreconditioner", "BlockJacobi", "SparseOperator"]

#: Chebyshev interval [LOWER * lmax, UPPER * lmax] on the estimated largest eigenvalue of D^-1 A
#: (PETSc's GAMG default: the smoother damps the upper 90% of the spectrum; 1.1 covers the estimate)
CHEBYSHEV_LOWER, CHEBYSHEV_UPPER = 0.1, 1.1
CHEBYSHEV_DEGREE = 2


class BlockRows:
    """Node rows of a sparse matrix of 3x3 blocks (all of them where ``rows`` is None), as a sorted SciPy BSR
    matrix (float64): what a level's operator and block-Jacobi inverse are both made from, converted once; after a
    cut only the rows it changed, the rest copied on the device (:meth:`SparseOperator.spliced`,
    :meth:`BlockJacobi.spliced`)."""

    def __init__(self, A: sparse.spmatrix, rows: np.ndarray | None = None):
        self.shape = A.shape
        self.rows = np.arange(A.shape[0] // 3) if rows is None else np.asarray(rows, np.int64)
        A = whole(A) if rows is None else take_rows(A, (3 * self.rows[:, None] + np.arange(3)).reshape(-1))
        self.matrix = sparse.bsr_matrix(A, blocksize=(3, 3))
        self.matrix.sort_indices()

    def diagonal_blocks(self) -> np.ndarray:
        """(len(rows), 3, 3): each row's diagonal block (zero where it has none)."""
        B = self.matrix
        row = np.repeat(np.arange(self.rows.size), np.diff(B.indptr))
        on = B.indices == self.rows[row]
        blocks = np.zeros((self.rows.size, 3, 3))
        blocks[row[on]] = B.data[on]
        return blocks


class BlockJacobi:
    """``apply(r, z)``: z_i = B_i^-1 r_i with B_i the 3x3 diagonal blocks of a sparse matrix (``A``: the matrix or
    its BlockRows; or ``inverse``, the blocks' inverses already made)."""

    def __init__(self, A: sparse.spmatrix | BlockRows | None, dtype, device, inverse: np.ndarray | None = None):
        if inverse is None:
            inverse = np.linalg.inv((A if isinstance(A, BlockRows) else BlockRows(A)).diagonal_blocks())
        self.inverse_np = inverse
        self.dtype = dtype
        self.blocks = wp.array(self.inverse_np.astype(dtype), dtype=wp.types.matrix((3, 3), wp.dtype_from_numpy(dtype)),
                               device=device)

    def spliced(self, fresh: BlockRows) -> BlockJacobi:
        """The block-Jacobi of a matrix equal to this one's but in the rows of ``fresh`` (appended ones among
        them): the other rows' inverse blocks kept, ``fresh``'s inverted (each block alone, as here)."""
        n = fresh.shape[0] // 3
        inverse = np.empty((n, 3, 3))
        n_old = min(self.inverse_np.shape[0], n)
        inverse[:n_old] = self.inverse_np[:n_old]
        inverse[fresh.rows] = np.linalg.inv(fresh.diagonal_blocks())
        return BlockJacobi(None, self.dtype, self.blocks.device, inverse=inverse)

    def apply(self, r: wp.array, z: wp.array) -> None:
        mgk.block_apply(self.blocks, r, z)


class BlockDiagonalPreconditioner:
    """``apply(r, z)``: z_i = B_i r_i with ``blocks`` (N,) mat33 the caller's array (it refreshes it): the
    fine level's 3x3 block-Jacobi inverse (simulate.operator.ElementData.block_jacobi_inverse)."""

    def __init__(self, blocks: wp.array):
        self.blocks = blocks

    def apply(self, r: wp.array, z: wp.array) -> None:
        mgk.block_apply(self.blocks, r, z)


class SparseOperator:
    """``apply(x, out)``: out = A x with A a warp.sparse BSR matrix of 3x3 blocks (``A``: a SciPy matrix or its
    BlockRows; or ``matrix``, the BSR matrix made already)."""

    def __init__(self, A: sparse.spmatrix | BlockRows | None, dtype, device, matrix: wps.BsrMatrix | None = None):
        self.matrix = bsr_from_scipy(A, dtype, device) if matrix is None else matrix
        self.dtype = dtype
        self.n = self.matrix.nrow

    def spliced(self, fresh: BlockRows) -> SparseOperator:
        """The operator of a matrix equal to this one's but in the rows of ``fresh`` (appended ones among them):
        the other rows copied on the device, only ``fresh`` converted and sent; the same BSR matrix, block for
        block, as :func:`bsr_from_scipy` makes of the whole."""
        old = self.matrix
        n, ncol = fresh.shape[0] // 3, fresh.shape[1] // 3
        offsets, columns, values = spliced_matrix((old.offsets, old.columns, old.values), n, fresh.rows,
                                                  _without_zero_blocks(fresh.matrix, self.dtype))
        return SparseOperator(None, self.dtype, old.device, matrix=_bsr_of_arrays(n, ncol, offsets, columns, values))

    def apply(self, x: wp.array, out: wp.array) -> None:
        wps.bsr_mv(self.matrix, x, out, alpha=1.0, beta=0.0)


def _without_zero_blocks(B: sparse.bsr_matrix, dtype) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices, values in ``dtype``) of the sorted BSR matrix ``B`` without the blocks that are zero in
    ``dtype``: the blocks warp.sparse's triplets keep (they drop the zero ones), so that a matrix made either way
    is the same."""
    data = B.data.astype(dtype)
    zero = ~np.any(data != 0.0, axis=(1, 2))
    if not zero.any():
        return B.indptr, B.indices, data
    row = np.repeat(np.arange(B.shape[0] // 3), np.diff(B.indptr))[~zero]
    return np.searchsorted(row, np.arange(B.shape[0] // 3 + 1)), B.indices[~zero], data[~zero]


def _bsr_of_arrays(nrow: int, ncol: int, offsets: wp.array, columns: wp.array, values: wp.array) -> wps.BsrMatrix:
    """A compact warp.sparse BSR matrix of the given (sorted, duplicate-free) device arrays, taken as they are."""
    M = wps.bsr_zeros(nrow, ncol, block_type=values.dtype, device=offsets.device)
    M.offsets = offsets
    M.columns, M.values = columns, values
    M.notify_nnz_changed(nnz=columns.shape[0])  # warp.sparse's way for storage set from outside
    return M


def bsr_from_scipy(A: sparse.spmatrix, dtype, device) -> wps.BsrMatrix:
    """A scipy matrix with 3x3 blocks (rows and columns multiples of 3) as a warp.sparse BSR matrix (its all-zero
    blocks dropped, as warp.sparse's triplets drop them). ``A`` may be its BlockRows, converted already."""
    B = (A if isinstance(A, BlockRows) else BlockRows(A)).matrix
    indptr, indices, data = _without_zero_blocks(B, dtype)
    block = wp.types.matrix((3, 3), wp.dtype_from_numpy(np.dtype(dtype)))
    return _bsr_of_arrays(B.shape[0] // 3, B.shape[1] // 3,
                          wp.array(np.asarray(indptr, np.int32), dtype=wp.int32, device=device),
                          wp.array(indices.astype(np.int32), dtype=wp.int32, device=device),
                          wp.array(data, dtype=block, device=device))


def bsr_from_dense(M: np.ndarray, dtype, device) -> wps.BsrMatrix:
    """A dense (3n, 3m) array as a warp.sparse BSR matrix of its nonzero 3x3 blocks: what :func:`bsr_from_scipy`
    makes of ``sparse.csr_matrix(M)``, without the scalar sparse matrix in between."""
    nrow, ncol = M.shape[0] // 3, M.shape[1] // 3
    blocks = np.ascontiguousarray(np.asarray(M).reshape(nrow, 3, ncol, 3).transpose(0, 2, 1, 3))
    present = np.any(blocks != 0.0, axis=(2, 3))
    rows, cols = np.nonzero(present)  # row-major: sorted as bsr_from_scipy's
    block = wp.types.matrix((3, 3), wp.dtype_from_numpy(np.dtype(dtype)))
    offsets = np.searchsorted(rows, np.arange(nrow + 1)).astype(np.int32)
    return _bsr_of_arrays(nrow, ncol, wp.array(offsets, dtype=wp.int32, device=device),
                          wp.array(cols.astype(np.int32), dtype=wp.int32, device=device),
                          wp.array(blocks[rows, cols].astype(dtype), dtype=block, device=device))


def lanczos_estimate(operator, diagonal, n: int, vec3, device, seed: int = 0, support: np.ndarray | None = None,
                     steps: int = LANCZOS_STEPS, start: np.ndarray | None = None, replay: bool = True) -> float:
    """Largest eigenvalue of D^-1 A (``diagonal.apply``: D^-1, ``operator.apply``: A) from below, as the top Ritz
    value of ``steps`` CG steps from a seeded random vector on the device (drawn on ``support`` alone, an (N,)
    node mask, where given, zero elsewhere; ``start``: that vector, where the caller draws it). A cut changes the
    operator near the crack only: started there, the steps find the modes it adds (a lamella's) before anything
    else. ``replay``: on CUDA, one step captured and replayed for the others (:func:`replayed_steps`; the same
    launches, so the same bits)."""
    device = wp.get_device(device)
    np_dtype = np.float32 if vec3._wp_scalar_type_ == wp.float32 else np.float64
    if start is not None:
        x0 = np.array(start, np.float64).reshape(n, 3)
        if support is not None:
            x0[~np.asarray(support, bool)] = 0.0
    elif support is not None:  # drawn on the support alone: after a cut a few thousand nodes of a million
        support = np.asarray(support, bool)
        x0 = np.zeros((n, 3))
        x0[support] = np.random.default_rng(seed).standard_normal((int(support.sum()), 3))
    else:
        x0 = np.random.default_rng(seed).standard_normal((n, 3))
    r = wp.array(x0.astype(np_dtype), dtype=vec3, device=device)
    log = wp.full(log_size(steps), 1.0, dtype=wp.float64, device=device)
    recorded = wp.zeros(1, dtype=wp.int32, device=device)
    cg_products(r, operator.apply, diagonal.apply, inner_product, scaled_add_logged,
                lambda log: record_products(log, recorded), wp.zeros_like, log, steps,
                repeat=replayed_steps(device) if replay else run_steps)
    return ritz_top(*coefficients_from_products(log.numpy(), steps))  # the one read-back


def replayed_steps(device):
    """A ``repeat`` for simulate.spectrum.cg_products on ``device``: on CUDA (outside a capture) the first step
    launched (it loads the modules, which a capture cannot), the second captured and its graph launched for it
    and the rest; elsewhere step after step. A step's launches take the same arguments every step, and their
    Python cost, not the GPU, set a Lanczos bound's time: ~1.4 ms a step, 145 ms for a 1M-element cut's five
    bounds (profile_cut on an H200 host)."""
    device = wp.get_device(device)

    def repeat(step, steps: int) -> None:
        if not device.is_cuda or device.is_capturing or steps < 3:
            run_steps(step, steps)
            return
        step()
        graph = captured(device, step)  # recorded, not run
        for _ in range(steps - 1):
            wp.capture_launch(graph)

    return repeat


class ChebyshevSmoother:
    """``smooth(b, x, x_is_zero)``: x <- x + q(D^-1 A) D^-1 (b - A x), q the degree-``degree`` Chebyshev
    polynomial of the interval [lower, upper] * lmax (a fixed polynomial: symmetric in A).

    ``inverse_diagonal``: D^-1 as an (N,) vec3 (Jacobi) or (N,) mat33 (block-Jacobi) array; each step is
    one fused pass besides the product."""

    def __init__(self, operator, inverse_diagonal: wp.array, n: int, vec3, device, lam_max: float,
                 degree: int = CHEBYSHEV_DEGREE):
        self.operator, self.dinv, self.degree = operator, inverse_diagonal, int(degree)
        hi, lo = CHEBYSHEV_UPPER * lam_max, CHEBYSHEV_LOWER * lam_max
        self.theta, self.delta = 0.5 * (hi + lo), 0.5 * (hi - lo)
        sigma = self.theta / self.delta
        self._coefficients = []  # (c_d, c_z) of steps 2..degree
        rho = 1.0 / sigma
        for _ in range(1, self.degree):
            rho_new = 1.0 / (2.0 * sigma - rho)
            self._coefficients.append((rho_new * rho, 2.0 * rho_new / self.delta))
            rho = rho_new
        self.r, self.d, self.t = (wp.zeros(n, dtype=vec3, device=device) for _ in range(3))

    def smooth(self, b: wp.array, x: wp.array, x_is_zero: bool) -> None:
        op = self.operator
        if not x_is_zero:
            op.apply(x, self.t)
        mgk.chebyshev_first(b, self.t, x_is_zero, self.dinv, 1.0 / self.theta, self.r, self.d, x)
        for c_d, c_z in self._coefficients:
            op.apply(self.d, self.t)
            mgk.chebyshev_next(self.t, self.dinv, c_d, c_z, self.r, self.d, x)


#: nest recorded cycles in captures as child graphs (False: record their launches again there; gpu_check compares)
NESTED_CYCLES = True
#: per device, an int32 [1] holding 1: the condition under which a capture takes a recorded cycle as a child graph
_ALWAYS: dict = {}


def _cycle_kind(device, cycle, r: wp.array, z: wp.array) -> tuple:
    """A cycle's kind for captures.LOADED: its function, its owner's class and dtype, the vectors' dtypes."""
    owner = getattr(cycle, "__self__", None)
    return (device.alias, "cycle", getattr(cycle, "__qualname__", repr(cycle)), type(owner).__qualname__,
            str(getattr(owner, "dtype", None)), r.dtype, z.dtype)


def _recorded(device, cycle, r: wp.array, z: wp.array):
    """``cycle(r, z)`` captured as a graph (not run), run first where no cycle of its kind ran on the device yet."""
    if device.alias not in _ALWAYS:
        _ALWAYS[device.alias] = wp.ones(1, dtype=wp.int32, device=device)
    kind = _cycle_kind(device, cycle, r, z)
    if kind in LOADED:
        try:
            return captured(device, lambda: cycle(r, z))
        except RuntimeError:  # a module it needs was not loaded after all: load it as below
            LOADED.discard(kind)
    cycle(r, z)  # loads the modules
    LOADED.add(kind)
    return captured(device, lambda: cycle(r, z))


def run_as_graph(device, graphs: dict, cycle, r: wp.array, z: wp.array) -> None:
    """``cycle(r, z)``; on CUDA outside a capture replayed as a graph, one per (r, z) pair. A cycle is
    some 80 small launches, whose Python cost alone is 3x its GPU time at 1M elements. Inside a capture (the
    PCG's iteration blocks) the graph already recorded for the pair goes in as a child graph (a conditional
    node on a constant 1: Warp's public way to nest a graph), so a new cycle after a cut is recorded once, not
    again in every block that applies it; without conditional nodes (CUDA < 12.4) its launches are recorded."""
    if not device.is_cuda:
        cycle(r, z)
        return
    key = (r.ptr, z.ptr)
    graph = graphs.get(key)
    if device.is_capturing:
        if graph is not None and NESTED_CYCLES and wp.is_conditional_graph_supported():
            wp.capture_if(_ALWAYS[device.alias], on_true=graph)
        else:
            cycle(r, z)
        return
    if graph is None:
        graph = graphs[key] = _recorded(device, cycle, r, z)
    wp.capture_launch(graph)


class Transfer:
    """Prolongation and restriction between two levels from their node weights W (scalar CSR, fine x
    coarse), with the fine level's DoF mask where there is one: P = mask (W (x) I3), R = P^T. Both are
    row gathers (one thread per output node), so they are deterministic; 8 bytes per weight instead of a
    3x3 block."""

    def __init__(self, W: sparse.csr_matrix | None, mask: np.ndarray | None, dtype, device,
                 arrays: tuple[tuple, tuple] | None = None):
        scalar = wp.dtype_from_numpy(np.dtype(dtype))
        vec3 = wp.types.vector(3, scalar)
        self.dtype, self.device = dtype, device

        def csr(M):
            M = sparse.csr_matrix(M)  # a copy: sorted here, the hierarchy's left as it is
            M.sort_indices()
            return (wp.array(M.indptr.astype(np.int32), dtype=wp.int32, device=device),
                    wp.array(M.indices.astype(np.int32), dtype=wp.int32, device=device),
                    wp.array(M.data.astype(dtype), dtype=scalar, device=device))

        if arrays is None:
            W = whole(W)
        self.prolong_csr, self.restrict_csr = (csr(W), csr(W.T)) if arrays is None else arrays
        self.mask = None if mask is None else wp.array(np.ascontiguousarray(mask, dtype=dtype), dtype=vec3,
                                                       device=device)

    def spliced(self, W, W_before, rows: np.ndarray, mask: np.ndarray | None, onto=None) -> Transfer:
        """The transfer of weights ``W`` that equal ``W_before`` (this one's) but in the fine rows ``rows`` (sorted;
        appended ones among them), with ``mask``: the rows of W and of W^T that a changed row reaches (before or
        after) are sent anew, the others copied on the device; the same arrays as made from W whole. W and
        W_before are read by rows (simulate.row_patched); ``onto(coarse_nodes)``: fine nodes (sorted) holding every
        weight on those coarse nodes (Hierarchy.fine_nodes_onto), the rows of W read for its columns there (None:
        the columns cut from W whole)."""
        rows = np.asarray(rows, np.int64)
        fresh = take_rows(W, rows)
        prolong = spliced_matrix(self.prolong_csr, W.shape[0], rows,
                                 (fresh.indptr, fresh.indices, fresh.data.astype(self.dtype)))
        nc_before = W_before.shape[1]
        before = take_rows(W_before, rows[rows < W_before.shape[0]])
        coarse = union(union(before.indices, fresh.indices), np.arange(nc_before, W.shape[1]))
        fine = None if onto is None else onto(coarse)
        if fine is None:
            columns = sparse.csr_matrix(whole(W)[:, coarse].T)
        else:  # W^T's rows ``coarse`` from W's rows ``fine``: their entries, in fine-node order as W^T's
            local = sparse.csr_matrix(take_rows(W, fine)[:, coarse].T)
            columns = sparse.csr_matrix((local.data, fine[local.indices], local.indptr),
                                        shape=(coarse.size, W.shape[0]))
        columns.sort_indices()
        restrict = spliced_matrix(self.restrict_csr, W.shape[1], coarse,
                                  (columns.indptr, columns.indices, columns.data.astype(self.dtype)))
        return Transfer(None, mask, self.dtype, self.device, arrays=(prolong, restrict))

    def prolong_add(self, coarse: wp.array, fine: wp.array, accumulate: bool = True) -> None:
        """fine += P coarse (fine = P coarse without ``accumulate``)."""
        mgk.transfer(*self.prolong_csr, coarse, fine, self.mask,
                     mgk.MASK_OUTPUT if self.mask is not None else mgk.MASK_NONE, accumulate=accumulate)

    def restrict(self, fine: wp.array, coarse: wp.array) -> None:
        """coarse = P^T fine."""
        mgk.transfer(*self.restrict_csr, fine, coarse, self.mask,
                     mgk.MASK_INPUT if self.mask is not None else mgk.MASK_NONE)


class SmoothedTransfer:
    """A transfer whose prolongation is smoothed on the fly: P_s = (I - omega D^-1 A) P, R = P_s^T =
    P^T (I - omega A D^-1), with the level's own operator A and Jacobi inverse D^-1 (one product more
    each way; the host built the coarse operator as P_s^T A P_s of the rest state)."""

    def __init__(self, base: Transfer, operator, inverse_diagonal: wp.array, omega: float, n: int, vec3, device):
        self.base, self.operator, self.dinv, self.omega = base, operator, inverse_diagonal, float(omega)
        self._w, self._t = wp.zeros(n, dtype=vec3, device=device), wp.zeros(n, dtype=vec3, device=device)
        self._ones = wp.full(n, vec3(1.0, 1.0, 1.0), dtype=vec3, device=device)

    def prolong_add(self, coarse: wp.array, fine: wp.array) -> None:
        self.base.prolong_add(coarse, self._w, accumulate=False)
        self.operator.apply(self._w, self._t)
        mgk.smoothed_update(self._w, self._t, self.dinv, self.omega, fine, accumulate=True)

    def restrict(self, fine: wp.array, coarse: wp.array) -> None:
        diagonal_scale(self.dinv, fine, self._w)
        self.operator.apply(self._w, self._t)
        # (I - omega A D^-1) r = r - omega t: the same update with D^-1 = 1
        mgk.smoothed_update(fine, self._t, self._ones, self.omega, self._w, accumulate=False)
        self.base.restrict(self._w, coarse)


class CrackSmoothedTransfer:
    """A transfer smoothed in a crack's rows: P_s = (I - omega B) P, R = P_s^T = P^T (I - omega B^T), with
    B = S D^-1 A the rest-state fine operator's Jacobi-scaled rows at the crack's nodes (S their indicator;
    Hierarchy.fine_smoothing_matrix, made on the host at each cut): the two products more are sparse and as small
    as the crack, where SmoothedTransfer's are the whole fine operator's."""

    def __init__(self, base: Transfer, B: sparse.csr_matrix, omega: float, dtype, n: int, vec3, device):
        self.base, self.omega = base, float(omega)
        self.B, self.Bt = bsr_from_scipy(B, dtype, device), bsr_from_scipy(B.T.tocsr(), dtype, device)
        self._w, self._t = wp.zeros(n, dtype=vec3, device=device), wp.zeros(n, dtype=vec3, device=device)
        self._ones = wp.full(n, vec3(1.0, 1.0, 1.0), dtype=vec3, device=device)

    def prolong_add(self, coarse: wp.array, fine: wp.array) -> None:
        self.base.prolong_add(coarse, self._w, accumulate=False)
        wps.bsr_mv(self.B, self._w, self._t, alpha=1.0, beta=0.0)
        mgk.smoothed_update(self._w, self._t, self._ones, self.omega, fine, accumulate=True)

    def restrict(self, fine: wp.array, coarse: wp.array) -> None:
        wps.bsr_mv(self.Bt, fine, self._t, alpha=1.0, beta=0.0)
        mgk.smoothed_update(fine, self._t, self._ones, self.omega, self._w, accumulate=False)
        self.base.restrict(self._w, coarse)


class MatrixTransfer:
    """A transfer given as a DoF-wise prolongation matrix (3x3 blocks): P and R = P^T as warp.sparse BSR."""

    def __init__(self, P: sparse.csr_matrix, dtype, device):
        P = whole(P)
        self.P = bsr_from_scipy(P, dtype, device)
        self.R = bsr_from_scipy(P.T.tocsr(), dtype, device)

    def prolong_add(self, coarse: wp.array, fine: wp.array) -> None:
        wps.bsr_mv(self.P, coarse, fine, alpha=1.0, beta=1.0)

    def restrict(self, fine: wp.array, coarse: wp.array) -> None:
        wps.bsr_mv(self.R, fine, coarse, alpha=1.0, beta=0.0)


class _Level:
    """One level of the cycle: its operator, smoother and vectors (b, x, residual)."""

    def __init__(self, operator, smoother, n: int, vec3, device):
        self.operator, self.smoother, self.n = operator, smoother, n
        self.b, self.x, self.r = (wp.zeros(n, dtype=vec3, device=device) for _ in range(3))
        self.block_jacobi: BlockJacobi | None = None  #: a coarse level's smoother inverse (made by the cycle)


class MultigridPreconditioner:
    """``apply(r, z)``: one V-cycle for A z = r, A the fine operator (matrix-free, with ``apply``).

    ``fine_diagonal``: a preconditioner object giving the fine level's Jacobi inverse (its array is
    refreshed by the owner of the rotations); call :meth:`update_rotations` with the element
    rotations whenever they change.

    ``previous``: the cycle, of the same precision and device, over the hierarchy that ``hierarchy`` was patched
    from at a cut (Hierarchy.changes names it): each level's operator, block-Jacobi inverse and transfer is then
    that one's with the rows the cut changed spliced in on the device (the same arrays as made anew, bit for bit),
    where a level was patched; the rest is made anew."""

    def __init__(self, hierarchy: Hierarchy, fine_operator, fine_diagonal, scalar, device,
                 degree: int = CHEBYSHEV_DEGREE, seed: int = 0, fine_lam_max: float | None = None,
                 fine_blocks: wp.array | None = None, previous: MultigridPreconditioner | None = None):
        self.device = device = wp.get_device(device)
        self.scalar = scalar
        self.np_dtype = np.float32 if scalar == wp.float32 else np.float64
        vec3 = wp.types.vector(3, scalar)
        mat33 = wp.types.matrix((3, 3), scalar)
        self.hierarchy = hierarchy
        n_fine = hierarchy.prolongations[0].shape[0] // 3
        rng = np.random.default_rng(seed)
        # the fine level: the caller's operator and Jacobi diagonal (fine_lam_max: the caller's estimate, so
        # that cycles made at different moments of a run are the same cycle)
        # fine_blocks: the 3x3 block-Jacobi inverse (rotation invariant) instead of the point one for the fine
        # smoother; fine_lam_max must then be the estimate with the blocks
        smoother_diagonal = fine_diagonal if fine_blocks is None else BlockDiagonalPreconditioner(fine_blocks)
        lam = fine_lam_max if fine_lam_max is not None else lanczos_estimate(
            fine_operator, smoother_diagonal, n_fine, vec3, device, seed)
        dinv = fine_diagonal.inv_diag if fine_blocks is None else fine_blocks
        fine = _Level(fine_operator, ChebyshevSmoother(fine_operator, dinv, n_fine, vec3, device, lam, degree),
                      n_fine, vec3, device)
        self.levels = [fine]
        self.transfers = []
        smoothing = hierarchy.smoothing or (0.0,) * len(hierarchy.operators)
        changes = hierarchy.changes
        if previous is not None and (changes is None or changes.source != previous.hierarchy.token
                                     or previous.np_dtype != self.np_dtype or previous.device != device):
            previous = None  # not the cycle this hierarchy was patched from: everything made anew
        #: per level below the fine one, whether its operator and smoother's inverse were spliced from ``previous``
        self.spliced_levels: list[bool] = []
        for i, A in enumerate(hierarchy.operators):
            W_rows = changes.weight_rows[i] if previous is not None and i < len(changes.weight_rows) else None
            before = previous.transfers[i] if previous is not None and i < len(previous.transfers) else None
            base_before = before.base if isinstance(before, (SmoothedTransfer, CrackSmoothedTransfer)) else before
            if hierarchy.masked_transfers:
                t = MatrixTransfer(hierarchy.prolongations[i], self.np_dtype, device)
            elif i == 0:
                if W_rows is not None and isinstance(base_before, Transfer):
                    t = base_before.spliced(hierarchy.weights[0], previous.hierarchy.weights[0], W_rows,
                                            hierarchy.fine_mask, lambda c: hierarchy.fine_nodes_onto(0, c))
                else:
                    t = Transfer(hierarchy.weights[0], hierarchy.fine_mask, self.np_dtype, device)
                if hierarchy.fine_smoothing_matrix is not None:
                    t = CrackSmoothedTransfer(t, hierarchy.fine_smoothing_matrix, smoothing[0], self.np_dtype, n_fine,
                                              vec3, device)
                elif smoothing[0]:
                    t = SmoothedTransfer(t, fine_operator, fine_diagonal.inv_diag, smoothing[0], n_fine, vec3, device)
            elif smoothing[i]:
                t = MatrixTransfer(hierarchy.prolongations[i], self.np_dtype, device)
            elif W_rows is not None and isinstance(before, Transfer):
                t = before.spliced(hierarchy.weights[i], previous.hierarchy.weights[i], W_rows, None,
                                   lambda c, i=i: hierarchy.fine_nodes_onto(i, c))
            else:
                t = Transfer(hierarchy.weights[i], None, self.np_dtype, device)
            self.transfers.append(t)
            n = A.shape[0] // 3
            rows = changes.operator_rows[i] if previous is not None and i < len(changes.operator_rows) else None
            spliced = rows is not None and i + 1 < len(previous.levels)
            if spliced:
                fresh = BlockRows(A, rows)
                op = previous.levels[i + 1].operator.spliced(fresh)
                bj = previous.levels[i + 1].block_jacobi.spliced(fresh)
            else:  # converted once for both
                whole = BlockRows(A)
                op = SparseOperator(whole, self.np_dtype, device)
                bj = BlockJacobi(whole, self.np_dtype, device)
            self.spliced_levels.append(spliced)
            self.levels.append(_Level(op, None, n, vec3, device))
            self.levels[-1].matrix_np = A
            self.levels[-1].block_jacobi = bj
        # smoothers of the coarse levels but the coarsest, which is factorised
        for level in self.levels[1:-1]:
            blocks = level.block_jacobi.inverse_np
            start = rng.standard_normal(3 * level.n)
            if device.is_cuda:  # the same steps from the same start with the device's products (the host's sparse
                # products took 1.6 s of a cut's update at 1M elements on the H100 machine, profile_cut)
                lam = lanczos_estimate(level.operator, level.block_jacobi, level.n, vec3, device, start=start)
            else:
                lam = host_lanczos_estimate(
                    level.matrix_np, lambda r, B=blocks: np.einsum("nij,nj->ni", B, r.reshape(-1, 3)).reshape(-1),
                    start)
            level.smoother = ChebyshevSmoother(level.operator, level.block_jacobi.blocks, level.n, vec3, device, lam,
                                               degree)
        coarsest = self.levels[-1]
        # Cholesky, or the pseudo-inverse where the coarsest operator is only semi-definite: a cut can leave a
        # fine node that two coarse nodes alone interpolate to (dependent columns of P); the cycle stays SPD
        # (the hierarchy's: made once for it, and after a cut updated from the one before where rows changed)
        inverse = hierarchy.coarsest_inverse
        nc = coarsest.n
        # applied as a dense BSR matrix: warp.sparse's tiled product spreads each row over a thread block
        self._coarse_inverse = bsr_from_dense(inverse, np.float64, device)
        self._coarse64 = (wp.zeros(nc, dtype=wp.vec3d, device=device), wp.zeros(nc, dtype=wp.vec3d, device=device))
        # co-rotation: one rotation per level-1 node, from the fine elements around it
        n1 = self.levels[1].n
        self._rot_rows = wp.array(hierarchy.rotation_rows, dtype=wp.int32, device=device)
        self._rot_elems = wp.array(hierarchy.rotation_elements, dtype=wp.int32, device=device)
        self.node_rotation = identity_rotations(n1, mat33, device)
        self._rotated = False
        self._graphs: dict = {}

    @property
    def n_levels(self) -> int:
        return len(self.levels)

    def update_rotations(self, R_elem: wp.array) -> None:
        """The level-1 node rotations from the fine element rotations (float64, (E,) mat33)."""
        mgk.node_rotations(R_elem, self._rot_rows, self._rot_elems, self.node_rotation)
        self._rotated = True

    def apply(self, r: wp.array, z: wp.array) -> None:
        """z = V-cycle(r) (replayed as a CUDA graph where it can be: see :func:`run_as_graph`)."""
        run_as_graph(self.device, self._graphs, self._cycle_fine, r, z)

    def _cycle_fine(self, r: wp.array, z: wp.array) -> None:
        fine = self.levels[0]
        fine.smoother.smooth(r, z, x_is_zero=True)
        fine.operator.apply(z, fine.r)
        mgk.subtract(r, fine.r, fine.r)
        lv1 = self.levels[1]
        self.transfers[0].restrict(fine.r, lv1.b)
        if self._rotated:
            mgk.rotate(self.node_rotation, lv1.b, lv1.b, transpose=True)
        self._cycle(1)
        if self._rotated:
            mgk.rotate(self.node_rotation, lv1.x, lv1.x, transpose=False)
        self.transfers[0].prolong_add(lv1.x, z)
        fine.smoother.smooth(r, z, x_is_zero=False)

    def _cycle(self, i: int) -> None:
        """levels[i].x <- V-cycle approximation of A_i^-1 levels[i].b (rest frame)."""
        level = self.levels[i]
        if i == len(self.levels) - 1:
            self._coarsest(level)
            return
        level.smoother.smooth(level.b, level.x, x_is_zero=True)
        level.operator.apply(level.x, level.r)
        mgk.subtract(level.b, level.r, level.r)
        nxt = self.levels[i + 1]
        self.transfers[i].restrict(level.r, nxt.b)
        self._cycle(i + 1)
        self.transfers[i].prolong_add(nxt.x, level.x)
        level.smoother.smooth(level.b, level.x, x_is_zero=False)

    def _coarsest(self, level: _Level) -> None:
        b64, x64 = self._coarse64
        if self.scalar == wp.float64:
            wps.bsr_mv(self._coarse_inverse, level.b, level.x, alpha=1.0, beta=0.0)
            return
        mgk.to_float64(level.b, b64)
        wps.bsr_mv(self._coarse_inverse, b64, x64, alpha=1.0, beta=0.0)
        mgk.from_float64(x64, level.x)
