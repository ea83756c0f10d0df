"""The Warp kernel that splices the rows of a compressed sparse matrix on the device (after a cut: the rows a cut
left alone copied from the matrix before, the others from rows the host made anew), and its launch wrappers, which
check shapes, dtypes and devices. One thread per row of the result: no atomics, the same matrix every time.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

import functools

import numpy as np
import warp as wp

from simulate.index_ranges import replaced_row_offsets

__all__ = ["splice_indices", "splice_rows", "spliced_matrix"]


@functools.cache
def _splice_kernel(value_type):
    @wp.kernel(module="unique", enable_backward=False)
    def splice(source: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32),
               old_offsets: wp.array(dtype=wp.int32), old_values: wp.array(dtype=value_type),
               fresh_offsets: wp.array(dtype=wp.int32), fresh_values: wp.array(dtype=value_type),
               values: wp.array(dtype=value_type)):
        # row i of the result: row source[i] of the old matrix, or row -source[i] - 1 of the fresh rows (one array
        # of the rows' entries: their column indices or their values)
        i = wp.tid()
        s = source[i]
        start = offsets[i]
        if s >= 0:
            a = old_offsets[s]
            for k in range(old_offsets[s + 1] - a):
                values[start + k] = old_values[a + k]
        else:
            f = -s - 1
            a = fresh_offsets[f]
            for k in range(fresh_offsets[f + 1] - a):
                values[start + k] = fresh_values[a + k]

    return splice


def _checked(name: str, source: wp.array, offsets: wp.array, integer: tuple[wp.array, ...]) -> wp.Device:
    device = source.device
    for a in (source, offsets, *integer):
        if a.device != device:
            raise ValueError(f"{name}: arrays on different devices ({a.device} and {device})")
        if a.dtype != wp.int32:
            raise ValueError(f"{name}: offsets, columns and sources must be int32")
    if offsets.shape[0] != source.shape[0] + 1:
        raise ValueError(f"{name}: offsets needs one entry per row plus one")
    return device


def _launch(device, source, offsets, old_offsets, old, fresh_offsets, fresh, out) -> None:
    if not (wp.types.types_equal(old.dtype, out.dtype) and wp.types.types_equal(fresh.dtype, out.dtype)):
        raise ValueError(f"splice: entries of types {old.dtype}, {fresh.dtype} into {out.dtype}")
    if old.device != device or fresh.device != device or out.device != device:
        raise ValueError("splice: arrays on different devices")
    wp.launch(_splice_kernel(out.dtype), dim=source.shape[0], device=device,
              inputs=[source, offsets, old_offsets, old, fresh_offsets, fresh, out])


def splice_indices(source: wp.array, offsets: wp.array, old: tuple[wp.array, wp.array],
                   fresh: tuple[wp.array, wp.array], columns: wp.array) -> None:
    """Fill ``columns`` of a compressed pattern with row offsets ``offsets`` (n + 1): its row i is row
    ``source[i]`` of ``old`` (offsets, columns) where source[i] >= 0, else row ``-source[i] - 1`` of ``fresh``
    (offsets, columns). The offsets must give each row the length of the row it copies."""
    device = _checked("splice_indices", source, offsets, (*old, *fresh, columns))
    _launch(device, source, offsets, old[0], old[1], fresh[0], fresh[1], columns)


def splice_rows(source: wp.array, offsets: wp.array, old: tuple[wp.array, wp.array, wp.array],
                fresh: tuple[wp.array, wp.array, wp.array], columns: wp.array, values: wp.array) -> None:
    """:func:`splice_indices` for a matrix: ``columns`` and ``values`` from ``old`` and ``fresh`` (offsets,
    columns, values) alike."""
    device = _checked("splice_rows", source, offsets, (old[0], old[1], fresh[0], fresh[1], columns))
    if columns.shape[0] != values.shape[0]:
        raise ValueError("splice_rows: columns and values of different lengths")
    _launch(device, source, offsets, old[0], old[1], fresh[0], fresh[1], columns)
    _launch(device, source, offsets, old[0], old[2], fresh[0], fresh[2], values)


def spliced_matrix(old: tuple[wp.array, ...], n_rows: int, rows: np.ndarray, fresh: tuple) -> tuple[wp.array, ...]:
    """A compressed matrix of ``n_rows`` rows made on the device from ``old`` (device offsets, then its entry
    arrays: column indices, and values where it has them): its rows ``rows`` (sorted, unique; every row past the
    old end among them) are those of ``fresh`` (host offsets and entry arrays, in order), every other row i is
    row i of ``old``. Returns (offsets, *entry arrays) on the device. Host work: the new offsets (one pass over
    the row lengths) and sending ``fresh``."""
    device = old[0].device
    rows = np.asarray(rows, np.int64)
    old_offsets = old[0].numpy()
    source = np.arange(n_rows, dtype=np.int64)
    source[rows] = -1 - np.arange(rows.size)
    if np.any(source[old_offsets.size - 1:] >= 0):
        raise ValueError("spliced_matrix: rows appended to the matrix before must be made anew")
    offsets = replaced_row_offsets(old_offsets, n_rows, rows, fresh[0])
    if offsets[-1] >= np.iinfo(np.int32).max:
        raise ValueError("spliced_matrix: more entries than int32 offsets hold")
    nnz = int(offsets[-1])
    i32 = lambda a: wp.array(np.asarray(a, np.int32), dtype=wp.int32, device=device)  # noqa: E731
    offsets_d, source_d, fresh_offsets = i32(offsets), i32(source), i32(fresh[0])
    _checked("spliced_matrix", source_d, offsets_d, (old[0], fresh_offsets))
    out = [offsets_d]
    for old_entries, fresh_entries in zip(old[1:], fresh[1:], strict=True):
        entries = wp.empty(nnz, dtype=old_entries.dtype, device=device)
        sent = wp.array(fresh_entries, dtype=old_entries.dtype, device=device)
        _launch(device, source_d, offsets_d, old[0], old_entries, fresh_offsets, sent, entries)
        out.append(entries)
    return tuple(out)
