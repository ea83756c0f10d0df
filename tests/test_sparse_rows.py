"""The row splice on the device (simulate.kernels.sparse_rows.spliced_matrix): its layout is made on the device
(sources, offsets by a prefix sum), and the matrix is the host's splice of the same rows (simulate.row_patched)."""

import numpy as np
import pytest
import warp as wp
from scipy import sparse

from simulate.kernels.sparse_rows import spliced_matrix
from simulate.row_patched import spliced_rows


def _device_csr(A: sparse.csr_matrix):
    return tuple(wp.array(np.asarray(a, t), dtype=w, device="cpu") for a, t, w in (
        (A.indptr, np.int32, wp.int32), (A.indices, np.int32, wp.int32), (A.data, np.float64, wp.float64)))


@pytest.mark.parametrize("grow", [0, 7])
def test_the_device_splice_is_the_host_splice(rng, grow):
    """Random rows of a random matrix replaced by rows of other lengths (empty ones among them), the appended rows
    made anew: offsets, columns and values are the host splice's, entry for entry."""
    n, m = 60, 45
    A = sparse.random(n, m, density=0.15, random_state=1, format="csr")
    rows = np.union1d(rng.choice(n, 12, replace=False), np.arange(n, n + grow))
    B = sparse.random(rows.size, m, density=0.3, random_state=2, format="csr")
    B = sparse.csr_matrix(B.multiply(np.arange(rows.size)[:, None] % 4 != 0))  # every fourth row empty
    B.sort_indices()
    expected = spliced_rows(A, rows, B, shape=(n + grow, m))
    offsets, columns, values = spliced_matrix(_device_csr(A), n + grow, rows, (B.indptr, B.indices, B.data))
    assert np.array_equal(offsets.numpy(), expected.indptr)
    assert np.array_equal(columns.numpy(), expected.indices)
    assert np.array_equal(values.numpy(), expected.data)


def test_the_splice_refuses_rows_it_cannot_lay_out():
    """An appended row not made anew, unsorted rows, a row past the end, offsets of another row count: each a
    ValueError naming it, nothing made."""
    A = sparse.random(10, 10, density=0.3, random_state=3, format="csr")
    old = _device_csr(A)
    one = (np.array([0, 1]), np.array([2]), np.array([1.0]))
    with pytest.raises(ValueError, match="appended"):
        spliced_matrix(old, 11, np.array([3]), one)
    with pytest.raises(ValueError, match="sorted"):
        spliced_matrix(old, 10, np.array([4, 2]), (np.array([0, 1, 1]), np.array([2]), np.array([1.0])))
    with pytest.raises(ValueError, match="sorted"):
        spliced_matrix(old, 10, np.array([10]), one)
    with pytest.raises(ValueError, match="offsets"):
        spliced_matrix(old, 10, np.array([3]), (np.array([0, 1, 1]), np.array([2]), np.array([1.0])))
