"""Warp kernel that remaps a per-node or per-element array by a parent map (simulate.state's growth), and its
launch wrapper, which checks lengths, dtypes and devices.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

from typing import Any

import warp as wp

__all__ = ["gather_parents"]


@wp.kernel(enable_backward=False)
def _gather_parents(source: wp.array(dtype=Any), parent: wp.array(dtype=wp.int32), out: wp.array(dtype=Any)):
    i = wp.tid()
    out[i] = source[parent[i]]


def gather_parents(source: wp.array, parent: wp.array, out: wp.array) -> None:
    """out[i] = source[parent[i]] for every i (on the device: nothing of ``source`` goes through the host)."""
    if parent.dtype != wp.int32 or parent.ndim != 1:
        raise ValueError(f"parent: a 1-D int32 array, got {parent.ndim}-D {parent.dtype}")
    if out.shape[0] != parent.shape[0]:
        raise ValueError(f"out has {out.shape[0]} entries for a parent map of {parent.shape[0]}")
    if out.dtype != source.dtype:
        raise ValueError(f"out of {out.dtype}, source of {source.dtype}")
    if not (source.device == parent.device == out.device):
        raise ValueError(f"arrays on {source.device}, {parent.device} and {out.device}")
    if parent.shape[0]:
        wp.launch(_gather_parents, dim=parent.shape[0], device=out.device, inputs=[source, parent, out])
