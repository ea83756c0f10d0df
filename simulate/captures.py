"""CUDA graph capture with Python's cyclic garbage collector held off.

Why: at 1d291c4, steak_cut on an H200 stopped in 2 of 8 runs with CUDA error 901 ("operation failed due to a
previous error during capture") at a launch inside a capture, at no fixed step; no run of the same scene failed
in 12 with the cycles nested (c8d098b, 272ff45), which capture less. The suspected cause is the collector: a
collection while a stream is capturing can free what an earlier solver left in reference cycles (a cut replaces
the whole Simulation: its graphs, its arrays), and destroying a graph or freeing memory inside a capture
invalidates it. Frees by reference counting are deterministic and were not seen to fail; only the collector's
timing is not. Not yet confirmed on a GPU: ``python3 -m benchmarks.gc_in_capture steak_cut OUT`` forces a
collection into every capture that leaves the collector on, so a tree before this one should stop there and this
one not (benchmarks/RESULTS.md, "Graphs after a cut").
"""

from __future__ import annotations

import gc
from collections.abc import Callable

import warp as wp

__all__ = ["captured", "LOADED"]

#: what has run on a device outside a capture, as the callers name it (device, what, its types): the modules of its
#: kernels are loaded there, so a new object of the same kind (a cut's new cycle or solver) can be captured without
#: a first run to load them, which costs what a recording costs. A capture that fails all the same drops the kind
LOADED: set = set()


def captured(device, launches: Callable[[], None]) -> wp.Graph:
    """The launches of ``launches()`` on ``device`` recorded as a graph (not run), the collector off meanwhile.
    The modules they use must be loaded (a capture cannot load one)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        with wp.ScopedCapture(device=device, force_module_load=False) as capture:
            launches()
    finally:
        if enabled:
            gc.enable()
    return capture.graph
