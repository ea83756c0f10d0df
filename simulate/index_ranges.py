"""Index arithmetic on compressed rows (CSR-style start/count arrays) and on integer rows (sorting, distinct
rows), shared by the sparse bookkeeping of constraints, cuts, faces, the meshless overlap and the multigrid."""

from __future__ import annotations

import functools

import numpy as np


def distinct(values) -> np.ndarray:
    """``np.unique(values)`` (sorted, flattened) by one sort, for integer and boolean arrays; other dtypes go to
    np.unique. NumPy 2.x finds a plain unique by a hash table, which on the id arrays a cut handles is 6-100x
    slower than sorting (400k int64 ids of 3M: 252 ms against 2.5 ms; 100k: 14.5 against 0.5 ms, this CPU)."""
    a = np.asarray(values)
    if a.dtype.kind not in "iub":
        return np.unique(a)
    s = np.sort(a, axis=None)
    keep = np.empty(s.size, bool)
    keep[:1] = True
    np.not_equal(s[1:], s[:-1], out=keep[1:])
    return s[keep]


def column_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=0)`` of a non-empty 2-D array, column by column: NumPy's reduction over the rows of an (N, 3)
    array is ~10x slower (1M lattice cells: 20 ms against 2 ms, this CPU)."""
    a = np.asarray(a)
    return np.array([a[:, i].max() for i in range(a.shape[1])], dtype=a.dtype)


def union(a, b) -> np.ndarray:
    """``np.union1d(a, b)`` by :func:`distinct`."""
    return distinct(np.concatenate((np.asarray(a), np.asarray(b)), axis=None))


def in_sorted(values, table) -> np.ndarray:
    """``np.isin(values, table)`` for a sorted ``table`` of distinct values, by binary search: NumPy's isin falls
    back to sorting both and hashing them through unique where the values' range is wide (a row patch's rows)."""
    values, table = np.asarray(values), np.asarray(table)
    at = np.searchsorted(table, values)
    found = at < table.size
    found[found] = table[at[found]] == values[found]
    return found


def concatenated_ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(sum(counts),) int64 the indices starts[i], starts[i] + 1, ..., starts[i] + counts[i] - 1, for each i in
    order: the entries of the rows that ``starts``/``counts`` describe (e.g. indptr[r] and the row lengths)."""
    starts, counts = np.asarray(starts, np.int64), np.asarray(counts, np.int64)
    return np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()), dtype=np.int64)


def replaced_row_offsets(offsets: np.ndarray, n_rows: int, rows: np.ndarray,
                         fresh_offsets: np.ndarray) -> np.ndarray:
    """(n_rows + 1,) int64 the offsets of a compressed matrix whose rows ``rows`` take the lengths of the rows
    ``fresh_offsets`` describe (in order) and whose other rows keep those ``offsets`` gives (rows past its end,
    appended, empty unless among ``rows``): the layout of a row splice, on the host or the device."""
    lengths = np.zeros(n_rows, np.int64)
    n_old = min(len(offsets) - 1, n_rows)
    lengths[:n_old] = np.diff(np.asarray(offsets, np.int64)[:n_old + 1])
    lengths[np.asarray(rows, np.int64)] = np.diff(np.asarray(fresh_offsets, np.int64))
    out = np.zeros(n_rows + 1, np.int64)
    np.cumsum(lengths, out=out[1:])
    return out


def sorted_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(order, new): the rows of a 2-D integer array in lexicographic order (stable: equal rows in input order),
    and whether each sorted row differs from the one before it (True for the first). One lexsort, ~5x faster
    than ``np.unique(axis=0)`` (boundary faces of 97k elements, one after the other: 0.12-0.13 s against
    0.66-0.69 s)."""
    a = np.asarray(a)
    order = np.lexsort(a.T[::-1])
    s = a[order]
    new = np.ones(len(a), bool)
    new[1:] = np.any(s[1:] != s[:-1], axis=1)
    return order, new


def unique_rows(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first index of each distinct row, row -> distinct id) of a 2-D integer array, distinct rows in
    lexicographic order (a fast ``np.unique(axis=0, return_index=True, return_inverse=True)``)."""
    order, new = sorted_rows(a)
    inverse = np.empty(len(order), np.int64)
    inverse[order] = np.cumsum(new) - 1
    return order[new], inverse


def distinct_rows(a: np.ndarray) -> np.ndarray:
    """``np.unique(a, axis=0)`` of a 2-D integer array, by one lexsort (:func:`unique_rows`): the cut's clone
    triples at 1M elements, 10 ms by np.unique's sort of row records."""
    a = np.asarray(a)
    first, _ = unique_rows(a)
    return a[first]


#: ids in a row test from which it is compiled (numba: the first call in a process loads the cached code, 0.45 s,
#: after numba's import, 0.26 s): below it NumPy reads each row's flags as one word, which widens int32 ids into
#: a copy first
COMPILED_FROM = 1 << 22

_ROW_WORDS = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def any_flagged(flags: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(K,) bool: whether any of ``flags`` (bool) at the indices of each row of ``rows`` (K, m) is set, e.g. the
    elements with a node among some nodes. NumPy's ``flags[rows].any(axis=1)`` reduces over the short axis several
    times slower. From :data:`COMPILED_FROM` ids on, one compiled pass reads the ids as stored; below it, a row's m
    flags (bytes 0 and 1) are read as one word. For 1M elements x 8 int32 node ids: 3.2-3.3 ms compiled, 7.2-7.6 ms
    as words (3.4 ms on int64 ids), 19-20 ms NumPy's way (benchmarks/RESULTS.md, "Rows read as words"). An id
    outside the flags raises IndexError."""
    flags, rows = np.asarray(flags, np.bool_), np.asarray(rows)
    if rows.ndim == 2 and rows.size >= COMPILED_FROM:
        return _compiled().any_in_rows(flags, rows)
    picked = np.take(flags, rows)
    word = _ROW_WORDS.get(picked.shape[-1]) if picked.ndim == 2 else None
    if word is None:
        return picked.any(axis=-1)
    return np.ascontiguousarray(picked).view(word).reshape(-1) != 0


def all_flagged(flags: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(K,) bool: whether every one of ``flags`` (bool) at the indices of each row of ``rows`` (K, m) is set: no
    row holds a clear flag (:func:`any_flagged` of the complement)."""
    return ~any_flagged(~np.asarray(flags, np.bool_), rows)


def prepare_row_tests(n_ids: int) -> None:
    """Compile the row tests now (or load them from numba's cache) where rows of ``n_ids`` ids will take them, so
    that a run's first use does not pay for it: a cutting run's first cut at 1M elements spent ~0.4 s of its find
    and clone on it (the H100 measure in benchmarks/RESULTS.md). Both id widths a cut's rows come in."""
    if n_ids >= COMPILED_FROM:
        test, flags = _compiled().any_in_rows, np.zeros(1, np.bool_)
        for dtype in (np.int32, np.int64):
            test(flags, np.zeros((1, 8), dtype))


@functools.cache
def _compiled():
    """The compiled row tests, made on first use: numba is imported only by the stages that test rows (the
    preprocess stage never does, and its memory ceiling is measured, tests/test_allocation_guards.py)."""
    from types import SimpleNamespace

    from numba import njit

    @njit(cache=True, nogil=True)  # nogil: a cut's faces are made on a thread beside the simulation's update
    def any_in_rows(flags, rows):  # pragma: no cover - compiled
        out = np.zeros(rows.shape[0], np.bool_)
        n = flags.shape[0]
        for i in range(rows.shape[0]):
            for j in range(rows.shape[1]):
                k = rows[i, j]
                if k < 0 or k >= n:
                    raise IndexError("any_flagged / all_flagged: an id outside the flags")
                if flags[k]:
                    out[i] = True
                    break
        return out

    return SimpleNamespace(any_in_rows=any_in_rows)
