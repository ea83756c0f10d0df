"""CUDA graph capture with Python's cyclic garbage collector held off.

A collection that runs while a stream is capturing can free what an earlier solver left in reference cycles (its
graphs, its arrays: a cut replaces the whole Simulation). Destroying a graph or freeing memory is not allowed in a
capture, the driver invalidates it, and the next launch fails with CUDA error 901 ("operation failed due to a
previous error during capture"). steak_cut on an H200 stopped so in 2 of 5 runs at 1d291c4, at whichever step the
collector happened to run (benchmarks/RESULTS.md, "Graphs after a cut"). Frees by reference counting stay
deterministic; only the collector's timing is not.
"""

from __future__ import annotations

import gc
from collections.abc import Callable

import warp as wp

__all__ = ["captured"]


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
