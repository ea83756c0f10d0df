"""A sparse matrix kept as the matrix before a cut plus the rows the cut made anew (host, SciPy CSR).

A cut's patch of the multigrid hierarchy (simulate.hierarchy_patch) changes a few thousand rows of matrices with
tens of millions of entries (the level-1 operator, the fine prolongation and weights at 1M elements). Splicing
those rows into a new CSR copied every entry, a cut after a cut again: at 1M elements the copies were most of
the patch (11 splices, 0.5-1.1 s of 0.5-1.7 s on the CPU, benchmarks/RESULTS.md). :class:`RowPatched` keeps the
matrix before as it is and the new rows beside it, and answers what the patch and the device splice ask of a
matrix (rows by index, products with vectors) from the two; the whole CSR is made only where a consumer asks
for it (:meth:`RowPatched.tocsr`, cached), e.g. a cycle made anew. A later cut merges its rows into the patch; a
patch grown past :data:`COMPACT_FRACTION` of the base is made whole once, so the patch stays small.

Every answer equals, bit for bit, the same question put to the whole matrix: rows are the same entries in the
same order, and a product sums each row's entries in the same order (tests/test_row_patched.py).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from simulate.index_ranges import concatenated_ranges, in_sorted, replaced_row_offsets, union

#: a patch holding more entries than this fraction of its base is made whole (one copy) at the next cut
COMPACT_FRACTION = 0.25


@dataclass(frozen=True, eq=False)
class RowPatched:
    """``base`` (a CSR) grown to ``shape`` with empty rows and columns, its rows ``rows`` (sorted,
    unique; appended rows among them) replaced by the rows of ``patch`` (len(rows), shape[1]), in order."""

    base: sparse.csr_matrix
    rows: np.ndarray
    patch: sparse.csr_matrix
    shape: tuple[int, int]
    _whole: list = field(default_factory=list, repr=False, compare=False)  #: tocsr's cache

    def __post_init__(self):
        if self.patch.shape != (self.rows.size, self.shape[1]):
            raise ValueError(f"patch: shape {self.patch.shape} for {self.rows.size} rows of a {self.shape} matrix")
        if self.base.shape[0] > self.shape[0] or self.base.shape[1] > self.shape[1]:
            raise ValueError(f"base: shape {self.base.shape} larger than {self.shape}")

    @staticmethod
    def of(A: sparse.spmatrix | RowPatched, shape: tuple[int, int] | None = None,
           canonical: bool = True) -> RowPatched:
        """``A`` as a RowPatched (nothing replaced; grown to ``shape`` where given); a RowPatched grown.
        ``canonical``: a CSR's rows sorted first (a copy where they are not); else its rows are kept as they are
        (rows read from it come in its order; no pass over it)."""
        if isinstance(A, RowPatched):
            return A if shape is None or tuple(shape) == A.shape else A.grown(shape)
        A = canonical_csr(A) if canonical else (A if isinstance(A, sparse.csr_matrix) else sparse.csr_matrix(A))
        shape = tuple(shape or A.shape)
        return RowPatched(A, np.zeros(0, np.int64), sparse.csr_matrix((0, shape[1]), dtype=A.dtype), shape)

    @property
    def ndim(self) -> int:
        return 2

    @property
    def dtype(self) -> np.dtype:
        return np.result_type(self.base.dtype, self.patch.dtype)

    @property
    def nnz(self) -> int:
        kept = self.rows[self.rows < self.base.shape[0]]
        return int(self.base.nnz - _row_lengths(self.base, kept).sum() + self.patch.nnz)

    def grown(self, shape: tuple[int, int]) -> RowPatched:
        """The same matrix with empty rows and columns appended up to ``shape``."""
        shape = (int(shape[0]), int(shape[1]))
        if shape[0] < self.shape[0] or shape[1] < self.shape[1]:
            raise ValueError(f"shape {shape} smaller than {self.shape}")
        return RowPatched(self.base, self.rows, _with_columns(self.patch, shape[1]), shape)

    def replaced(self, rows: np.ndarray, B: sparse.spmatrix, shape: tuple[int, int] | None = None) -> RowPatched:
        """This matrix grown to ``shape`` with its rows ``rows`` (sorted, unique) replaced by the rows of ``B``
        (len(rows), shape[1]) in order; made whole where the patch outgrows :data:`COMPACT_FRACTION` of the base."""
        shape = tuple(shape or self.shape)
        rows = np.asarray(rows, np.int64)
        B = canonical_csr(B)
        if B.shape != (rows.size, shape[1]):
            raise ValueError(f"B: shape {B.shape} for {rows.size} rows of a {shape} matrix")
        if np.any(rows[1:] <= rows[:-1]):
            raise ValueError("rows: must be sorted and unique")
        grown = self.grown(shape)
        kept = grown.rows[~in_sorted(grown.rows, rows)]
        merged = union(kept, rows)
        # the merged patch: B's rows where replaced now, the patch's before elsewhere
        stacked = _stacked(grown.patch, np.searchsorted(grown.rows, kept), B)
        order = np.argsort(np.concatenate([kept, rows]), kind="stable")
        patch = stacked[order]  # row selection keeps each row's entries as they were
        out = RowPatched(grown.base, merged, patch, shape)
        if patch.nnz > COMPACT_FRACTION * max(self.base.nnz, 1):
            return RowPatched.of(out.tocsr())
        return out

    def take(self, rows: np.ndarray) -> sparse.csr_matrix:
        """(len(rows), shape[1]) the rows ``rows`` (any order, repeats allowed), as ``tocsr()[rows]`` gives them."""
        rows = np.asarray(rows, np.int64).reshape(-1)
        base, patch = self.base, self.patch
        pos = np.searchsorted(self.rows, rows)
        in_patch = pos < self.rows.size
        in_patch[in_patch] = self.rows[pos[in_patch]] == rows[in_patch]
        in_base = ~in_patch & (rows < base.shape[0])
        lengths = np.zeros(rows.size, np.int64)
        lengths[in_patch] = _row_lengths(patch, pos[in_patch])
        lengths[in_base] = _row_lengths(base, rows[in_base])
        indptr = np.zeros(rows.size + 1, np.int64)
        np.cumsum(lengths, out=indptr[1:])
        indices = np.empty(indptr[-1], np.int64)
        data = np.empty(indptr[-1], self.dtype)
        for chosen, source, source_rows in ((in_patch, patch, pos), (in_base, base, rows)):
            at = np.flatnonzero(chosen)
            src = concatenated_ranges(source.indptr[source_rows[at]], lengths[at])
            if at.size == rows.size:  # every row from this one (as most reads are): its entries in order
                indices, data = source.indices[src], source.data[src].astype(self.dtype, copy=False)
                break
            out = concatenated_ranges(indptr[at], lengths[at])
            indices[out] = source.indices[src]
            data[out] = source.data[src]
        return sparse.csr_matrix((data, indices, indptr), shape=(rows.size, self.shape[1]))

    def tocsr(self) -> sparse.csr_matrix:
        """The whole matrix as a canonical CSR (made once: base and patch copied run by run, nothing summed)."""
        if not self._whole:
            self._whole.append(spliced_rows(self.base, self.rows, self.patch, self.shape))
        return self._whole[0]

    def toarray(self) -> np.ndarray:
        return self.tocsr().toarray()

    def __matmul__(self, x):
        """The product with a dense vector or matrix: the base's product, the patched rows' own over it."""
        if not isinstance(x, np.ndarray):
            return NotImplemented  # sparse products: tocsr() first, where the whole matrix is meant
        if x.shape[0] != self.shape[1]:
            raise ValueError(f"x: {x.shape[0]} rows for a {self.shape} matrix")
        y = np.zeros((self.shape[0],) + x.shape[1:], np.result_type(self.dtype, x.dtype))
        y[:self.base.shape[0]] = self.base @ x[:self.base.shape[1]]
        y[self.rows] = self.patch @ x
        return y

    def dot(self, x):
        return self @ x


def canonical_csr(A: sparse.spmatrix) -> sparse.csr_matrix:
    """``A`` as a canonical CSR: itself where it is one (SciPy's known canonical flag kept: a CSR copy forgets it,
    and SciPy then checks every row again: 82 checks, 0.17 s of a 1M-element cut's update on the H100 machine)."""
    A = A if isinstance(A, sparse.csr_matrix) else sparse.csr_matrix(A)
    if not A.has_canonical_format:
        A = A.copy()
        A.sum_duplicates()
    return A


def take_rows(A: sparse.spmatrix | RowPatched, rows: np.ndarray) -> sparse.csr_matrix:
    """The rows ``rows`` of ``A`` (a RowPatched or a SciPy matrix) as a CSR."""
    if isinstance(A, RowPatched):
        return A.take(rows)
    return canonical_csr(A)[np.asarray(rows, np.int64)]


def whole(A: sparse.spmatrix | RowPatched) -> sparse.csr_matrix:
    """``A`` as one CSR (a RowPatched made whole, cached; a CSR as it is)."""
    return A.tocsr() if isinstance(A, RowPatched) else canonical_csr(A)


def spliced_rows(A: sparse.csr_matrix, rows: np.ndarray, B: sparse.csr_matrix,
                 shape: tuple[int, int] | None = None) -> sparse.csr_matrix:
    """``A`` (grown to ``shape`` with empty rows and columns appended) with its rows ``rows`` (sorted, unique)
    replaced by the rows of ``B`` (len(rows), shape[1]) in order: A's index and value arrays copied run by run
    around them, nothing summed (canonical where A and B are: SciPy finds that out when asked)."""
    shape = tuple(shape or A.shape)
    n = shape[0]
    rows = np.asarray(rows, np.int64)
    if B.shape != (rows.size, shape[1]):
        raise ValueError(f"B: shape {B.shape} for {rows.size} rows of a {shape} matrix")
    a_indptr = np.concatenate([A.indptr, np.full(n - A.shape[0], A.indptr[-1], A.indptr.dtype)])
    indptr = replaced_row_offsets(a_indptr, n, rows, B.indptr)
    index_type = np.int32 if max(indptr[-1], shape[1]) < np.iinfo(np.int32).max else np.int64
    indices = np.empty(indptr[-1], index_type)
    data = np.empty(indptr[-1], np.result_type(A.data, B.data))
    marked = np.zeros(n + 2, np.int8)
    marked[rows + 1] = 1
    bounds = np.flatnonzero(np.diff(marked))
    run_starts, run_ends = bounds[0::2], bounds[1::2]  # the runs of replaced rows [start, end)
    for a, b in zip(np.concatenate([[0], run_ends]), np.concatenate([run_starts, [n]]), strict=True):
        if b > a:  # a run of kept rows
            indices[indptr[a]:indptr[b]] = A.indices[a_indptr[a]:a_indptr[b]]
            data[indptr[a]:indptr[b]] = A.data[a_indptr[a]:a_indptr[b]]
    first = np.searchsorted(rows, run_starts)
    for a, b, i, j in zip(run_starts, run_ends, first, first + (run_ends - run_starts), strict=True):
        indices[indptr[a]:indptr[b]] = B.indices[B.indptr[i]:B.indptr[j]]
        data[indptr[a]:indptr[b]] = B.data[B.indptr[i]:B.indptr[j]]
    return sparse.csr_matrix((data, indices, indptr.astype(index_type)), shape=shape)


def _row_lengths(A: sparse.csr_matrix, rows: np.ndarray) -> np.ndarray:
    """The entry counts of ``A``'s rows ``rows``, read at those rows alone (np.diff of the whole indptr was a pass
    over every row of a 1M-element level at each of a cut's ~60 row reads)."""
    return A.indptr[rows + 1].astype(np.int64) - A.indptr[rows]


def _with_columns(A: sparse.csr_matrix, n_cols: int) -> sparse.csr_matrix:
    if A.shape[1] == n_cols:
        return A
    out = sparse.csr_matrix((A.data, A.indices, A.indptr), shape=(A.shape[0], n_cols))
    out.has_canonical_format = A.has_canonical_format
    return out


def _stacked(P: sparse.csr_matrix, keep: np.ndarray, B: sparse.csr_matrix) -> sparse.csr_matrix:
    """The rows ``keep`` of ``P``, then the rows of ``B`` (same columns), as one CSR."""
    top = P[keep] if keep.size else sparse.csr_matrix((0, B.shape[1]), dtype=P.dtype)
    if not top.nnz and not top.shape[0]:
        return B
    return sparse.vstack([top, B], format="csr")
