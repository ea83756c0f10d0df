"""simulate.index_ranges: the row helpers against the NumPy expressions they stand for."""

import numpy as np
import pytest

from simulate import index_ranges
from simulate.index_ranges import (
    all_flagged, any_flagged, concatenated_ranges, distinct, distinct_rows, replaced_row_offsets, union, unique_rows,
)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("m", [1, 2, 3, 4, 8])
def test_flags_read_per_row_are_numpys_any_and_all(m, compiled, rng, monkeypatch):
    # both ways: NumPy's word view (small) and the compiled pass (from COMPILED_FROM ids on, here from 0)
    monkeypatch.setattr(index_ranges, "COMPILED_FROM", 0 if compiled else 1 << 62)
    flags = rng.random(50) < 0.3
    rows = rng.integers(0, 50, (200, m)).astype(np.int32)
    rows[:5] = np.flatnonzero(flags)[0]  # rows all set
    rows[5:10] = np.flatnonzero(~flags)[0]  # rows all clear
    assert np.array_equal(any_flagged(flags, rows), flags[rows].any(axis=1))
    assert np.array_equal(all_flagged(flags, rows), flags[rows].all(axis=1))
    assert any_flagged(flags, rows[:0]).shape == (0,)
    # flags given as numbers count where nonzero, as NumPy's truth does
    assert np.array_equal(any_flagged(flags.astype(float), rows), flags[rows].any(axis=1))
    # ids as a mesh stores them (int32), and an id outside the flags refused as NumPy's gather refuses it
    assert np.array_equal(any_flagged(flags, rows.astype(np.int64)), flags[rows].any(axis=1))
    with pytest.raises(IndexError):
        any_flagged(flags, np.full((1, m), 50))
    if compiled:  # (NumPy's take wraps a negative id; the compiled pass refuses it)
        with pytest.raises(IndexError):
            all_flagged(flags, np.full((1, m), -1))


def test_ranges_and_offsets(rng):
    assert np.array_equal(concatenated_ranges([3, 10, 0], [2, 0, 3]), [3, 4, 0, 1, 2])
    offsets = np.array([0, 2, 5, 5, 9])
    out = replaced_row_offsets(offsets, 6, np.array([1, 5]), np.array([0, 1, 4]))
    assert np.array_equal(np.diff(out), [2, 1, 0, 4, 0, 3])
    a = rng.integers(0, 3, (40, 2))
    first, inverse = unique_rows(a)
    u, f, i = np.unique(a, axis=0, return_index=True, return_inverse=True)
    assert np.array_equal(a[first], u) and np.array_equal(inverse, i.reshape(-1))


@pytest.mark.parametrize("dtype", [np.int64, np.int32, np.uint8, bool, np.float64])
def test_distinct_and_union_are_numpys_unique_and_union1d(rng, dtype):
    """The sort-based unique (simulate.index_ranges.distinct, faster than NumPy 2's hashed unique on id arrays) is
    np.unique bit for bit and dtype for dtype: flattened, sorted, empty inputs too; union is np.union1d."""
    for shape in [(0,), (1,), (500,), (40, 8)]:
        a = rng.integers(0, 60, shape).astype(dtype)
        b = rng.integers(30, 90, shape[0]).astype(dtype)
        got, want = distinct(a), np.unique(a)
        assert got.dtype == want.dtype and np.array_equal(got, want)
        got, want = union(a, b), np.union1d(a, b)
        assert got.dtype == want.dtype and np.array_equal(got, want)
    assert np.array_equal(distinct([3, 1, 3, 2]), [1, 2, 3]) and np.array_equal(union([2], [1, 2]), [1, 2])


@pytest.mark.parametrize("dtype", [np.int32, np.int64])
def test_in_sorted_is_numpys_isin(rng, dtype):
    for size, width in ((0, 10), (50, 10), (5000, 1 << 40), (3000, 200)):
        table = index_ranges.distinct(rng.integers(0, width, size).astype(dtype))
        values = rng.integers(-2, width + 2, 4000).astype(dtype)
        values[:table.size // 2] = table[:table.size // 2]  # some present for sure
        assert np.array_equal(index_ranges.in_sorted(values, table), np.isin(values, table))


def test_distinct_rows_is_numpys_unique_of_rows(rng):
    """distinct_rows (one lexsort) is np.unique(axis=0): the distinct rows in lexicographic order, negative
    entries and no rows too."""
    for a in (np.zeros((0, 2), np.int64), rng.integers(-5, 5, (400, 3)), rng.integers(0, 3, (50, 2))):
        got, want = distinct_rows(a), np.unique(a, axis=0)
        assert got.shape == want.shape and np.array_equal(got, want)


def test_the_row_tests_are_prepared_only_for_rows_that_take_the_compiled_pass():
    """prepare_row_tests compiles (or loads) the compiled row test only where rows of that many ids will use it:
    a small run never imports numba for it; a large one pays at set-up, and the test then answers as NumPy."""
    index_ranges._compiled.cache_clear()
    index_ranges.prepare_row_tests(index_ranges.COMPILED_FROM - 1)
    assert index_ranges._compiled.cache_info().currsize == 0
    index_ranges.prepare_row_tests(index_ranges.COMPILED_FROM)
    assert index_ranges._compiled.cache_info().currsize == 1
    flags = np.array([False, True, False])
    rows = np.array([[0, 2], [1, 0]], np.int32)
    assert np.array_equal(index_ranges._compiled().any_in_rows(flags, rows), [False, True])
