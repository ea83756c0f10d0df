"""Index arithmetic on compressed rows (CSR-style start/count arrays), shared by the sparse bookkeeping of
constraints, cuts and the meshless overlap."""

from __future__ import annotations

import numpy as np


def concatenated_ranges(starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(sum(counts),) int64 the indices starts[i], starts[i] + 1, ..., starts[i] + counts[i] - 1, for each i in
    order: the entries of the rows that ``starts``/``counts`` describe (e.g. indptr[r] and the row lengths)."""
    starts, counts = np.asarray(starts, np.int64), np.asarray(counts, np.int64)
    return np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()), dtype=np.int64)
