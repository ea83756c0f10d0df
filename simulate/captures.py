"""CUDA graph capture with Python's cyclic garbage collector held off.

Why it is held off: at 1d291c4, steak_cut on an H200 stopped in 2 of 8 runs with CUDA error 901 ("operation failed
due to a previous error during capture") at a launch inside a capture, at no fixed step. A collection inside a
capture was the suspect: it can free what an earlier solver left in reference cycles, and freeing a graph or
memory inside a capture invalidates it. The test of it did not bear that out: ``python3 -m
benchmarks.gc_in_capture steak_cut OUT`` forced a collection into every one of 104 captures of 1d291c4's
steak_cut (21,763 objects freed) on an H200, and the run finished (benchmarks/RESULTS.md, "CUDA error 901: the
collector not borne out"). The cause of 901 is open; the collector stays off here because a capture is no place for
frees whose timing nobody controls, and it costs nothing.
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
