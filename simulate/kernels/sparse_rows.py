"""The Warp kernels that splice the rows of a compressed sparse matrix on the device (after a cut: the rows a cut
left alone copied from the matrix before, the others from rows the host made anew), the splice's row layout
(sources and offsets, a prefix sum on the device), and their launch wrappers, which check shapes, dtypes and
devices. One thread per row of the result: no atomics, the same matrix every time.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

import functools

import numpy as np
import warp as wp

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


@wp.kernel(module="unique", enable_backward=False)
def _kept_layout(old_offsets: wp.array(dtype=wp.int32), n_old: int, lengths: wp.array(dtype=wp.int64),
                 source: wp.array(dtype=wp.int32)):
    # row i keeps row i of the old matrix (its length), or is an appended row (empty until a fresh one lands)
    i = wp.tid()
    source[i] = i
    if i < n_old:
        lengths[i] = wp.int64(old_offsets[i + 1] - old_offsets[i])
    else:
        lengths[i] = wp.int64(0)


@wp.kernel(module="unique", enable_backward=False)
def _fresh_layout(rows: wp.array(dtype=wp.int32), fresh_offsets: wp.array(dtype=wp.int32),
                  lengths: wp.array(dtype=wp.int64), source: wp.array(dtype=wp.int32)):
    # the k-th replaced row takes the k-th fresh row: its length, and source -1 - k
    k = wp.tid()
    r = rows[k]
    lengths[r] = wp.int64(fresh_offsets[k + 1] - fresh_offsets[k])
    source[r] = -1 - k


@wp.kernel(module="unique", enable_backward=False)
def _to_int32(a: wp.array(dtype=wp.int64), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = wp.int32(a[i])


def _device_layout(old_offsets: wp.array, n_rows: int, rows: np.ndarray, fresh_offsets: wp.array):
    """(offsets (n_rows + 1,) int32, source (n_rows,) int32, nnz) of a row splice, made on the device: the old
    row lengths are read where they lie, only ``rows`` and the fresh offsets are sent, and the entry count is read
    back (one number). The sums are int64, so an overflow of the int32 offsets is found, not wrapped."""
    device = old_offsets.device
    n_old = old_offsets.shape[0] - 1
    lengths = wp.empty(n_rows + 1, dtype=wp.int64, device=device)
    source = wp.empty(n_rows, dtype=wp.int32, device=device)
    if n_rows:
        wp.launch(_kept_layout, dim=n_rows, device=device, inputs=[old_offsets, min(n_old, n_rows), lengths, source])
    if rows.size:
        wp.launch(_fresh_layout, dim=rows.size, device=device,
                  inputs=[wp.array(rows.astype(np.int32), dtype=wp.int32, device=device), fresh_offsets,
                          lengths, source])
    lengths[n_rows:].zero_()
    offsets64 = wp.empty(n_rows + 1, dtype=wp.int64, device=device)
    wp.utils.array_scan(lengths, offsets64, inclusive=False)
    nnz = int(offsets64[n_rows:].numpy()[0])
    if nnz >= np.iinfo(np.int32).max:
        raise ValueError("spliced_matrix: more entries than int32 offsets hold")
    offsets = wp.empty(n_rows + 1, dtype=wp.int32, device=device)
    wp.launch(_to_int32, dim=n_rows + 1, device=device, inputs=[offsets64, offsets])
    return offsets, source, nnz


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
    row i of ``old``. Returns (offsets, *entry arrays) on the device. Host work: checking ``rows`` and sending
    ``fresh``; the layout (each row's source and offset) is made on the device (at 1M nodes the host's was a
    read-back, a pass over the row lengths and two sends of the body's size per matrix)."""
    device = old[0].device
    rows = np.asarray(rows, np.int64)
    n_old = old[0].shape[0] - 1
    if rows.size and (rows[0] < 0 or rows[-1] >= n_rows or np.any(rows[1:] <= rows[:-1])):
        raise ValueError("spliced_matrix: rows must be sorted, unique and among the matrix's")
    if np.count_nonzero(rows >= n_old) != max(n_rows - n_old, 0):
        raise ValueError("spliced_matrix: rows appended to the matrix before must be made anew")
    if len(fresh[0]) != rows.size + 1:
        raise ValueError("spliced_matrix: fresh offsets need one entry per replaced row plus one")
    fresh_offsets = wp.array(np.asarray(fresh[0], np.int32), dtype=wp.int32, device=device)
    offsets_d, source_d, nnz = _device_layout(old[0], n_rows, rows, fresh_offsets)
    _checked("spliced_matrix", source_d, offsets_d, (old[0], fresh_offsets))
    out = [offsets_d]
    for old_entries, fresh_entries in zip(old[1:], fresh[1:], strict=True):
        entries = wp.empty(nnz, dtype=old_entries.dtype, device=device)
        sent = wp.array(fresh_entries, dtype=old_entries.dtype, device=device)
        _launch(device, source_d, offsets_d, old[0], old_entries, fresh_offsets, sent, entries)
        out.append(entries)
    return tuple(out)
