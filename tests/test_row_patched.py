"""simulate.row_patched: a matrix kept as the one before a cut plus the rows the cut made anew answers every
question as the whole matrix does, bit for bit (rows, products), through chains of cuts and its compaction."""

import numpy as np
import pytest
from scipy import sparse

from simulate import row_patched
from simulate.row_patched import RowPatched, spliced_rows, take_rows, whole


def _random(rng, n, m, density=0.2):
    A = sparse.random(n, m, density=density, random_state=rng, format="csr")
    A.sum_duplicates()
    return A


def _dense_replaced(dense, rows, B, shape):
    out = np.zeros(shape)
    out[:dense.shape[0], :dense.shape[1]] = dense
    out[rows] = B.toarray()
    return out


def test_rows_replaced_and_grown_read_as_the_whole_matrix(rng):
    base = _random(rng, 30, 30)
    rows = np.array([0, 3, 4, 5, 17, 29, 31, 33])  # runs, the first and last rows, appended rows
    B = _random(rng, rows.size, 36)
    A = RowPatched.of(base).replaced(rows, B, shape=(35, 36))
    expected = _dense_replaced(base.toarray(), rows, B, (35, 36))
    assert A.shape == (35, 36) and A.nnz == np.count_nonzero(expected) == A.tocsr().nnz
    assert np.array_equal(A.toarray(), expected)
    assert A.tocsr().has_canonical_format
    # rows in any order, repeated, appended and empty: the whole matrix's rows, entry for entry
    pick = np.array([33, 2, 2, 0, 34, 29, 17, 30, 5])
    got, ref = A.take(pick), A.tocsr()[pick]
    assert np.array_equal(got.indptr, ref.indptr) and np.array_equal(got.indices, ref.indices)
    assert np.array_equal(got.data, ref.data) and got.has_canonical_format
    assert take_rows(base, pick[pick < 30]).shape == (pick[pick < 30].size, 30)


def test_products_with_vectors_are_the_whole_matrix_products_bit_for_bit(rng):
    base = _random(rng, 200, 200, 0.05)
    A = RowPatched.of(base).replaced(np.array([1, 50, 51, 199, 203]), _random(rng, 5, 205, 0.1), (205, 205))
    for x in (rng.standard_normal(205), rng.standard_normal((205, 3))):
        assert np.array_equal(A @ x, A.tocsr() @ x)
    with pytest.raises(TypeError):
        A @ base  # a sparse product asks for the whole matrix explicitly (tocsr)
    with pytest.raises(ValueError, match="x: 3 rows"):
        A @ np.ones(3)


def test_a_chain_of_cuts_merges_into_one_patch_over_the_same_base(rng):
    base = _random(rng, 100, 100, 0.1)
    A, dense = RowPatched.of(base), base.toarray()
    for k in range(4):
        n = 100 + 3 * (k + 1)
        rows = np.union1d(rng.choice(n, 4, replace=False), np.arange(n - 3, n))
        B = _random(rng, rows.size, n, 0.05)
        A = A.replaced(rows, B, (n, n))
        dense = _dense_replaced(dense, rows, B, (n, n))
        assert A.base is base  # nothing of the base copied
        assert np.array_equal(A.toarray(), dense), k


def test_a_patch_past_the_compact_fraction_is_made_whole_once(rng, monkeypatch):
    base = _random(rng, 50, 50, 0.1)
    monkeypatch.setattr(row_patched, "COMPACT_FRACTION", 0.05)
    small = RowPatched.of(base).replaced(np.array([7]), sparse.csr_matrix((1, 50)))
    assert small.base is base
    rows = np.arange(0, 50, 2)
    B = _random(rng, rows.size, 50, 0.1)
    big = small.replaced(rows, B)
    assert big.base is not base and big.rows.size == 0  # compacted: the base is the whole matrix now
    assert np.array_equal(big.toarray(), _dense_replaced(small.toarray(), rows, B, (50, 50)))


def test_shapes_that_do_not_fit_are_refused(rng):
    base = _random(rng, 10, 10)
    with pytest.raises(ValueError, match="B: shape"):
        RowPatched.of(base).replaced(np.array([1, 2]), _random(rng, 3, 10))
    with pytest.raises(ValueError, match="smaller than"):
        RowPatched.of(base).grown((9, 10))
    with pytest.raises(ValueError, match="B: shape"):
        spliced_rows(base, np.array([1]), _random(rng, 1, 11))


def test_whole_keeps_a_known_canonical_csr_and_sorts_one_that_is_not(rng):
    A = _random(rng, 20, 20)
    assert whole(A) is A
    unsorted = sparse.csr_matrix((np.array([1.0, 2.0]), np.array([3, 1]), np.array([0, 2])), shape=(1, 5))
    out = whole(unsorted)
    assert out.has_canonical_format and np.array_equal(out.indices, [1, 3])
    assert np.array_equal(out.toarray(), unsorted.toarray())
