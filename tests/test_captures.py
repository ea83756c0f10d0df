"""simulate.captures.captured: a capture records the launches without running them, replays them, and holds
Python's cyclic collector off while it records (a collection inside a CUDA capture can free a graph or memory,
which invalidates the capture: CUDA error 901 at the next launch), restoring it after, an error too."""

import gc

import numpy as np
import pytest
import warp as wp

from simulate.captures import captured
from simulate.kernels.pcg import pcg_kernels


@pytest.fixture()
def axpy():
    k = pcg_kernels(wp.float64)
    x = wp.array(np.ones((5, 3)), dtype=k.vec3, device="cpu")
    y = wp.zeros(5, dtype=k.vec3, device="cpu")
    return lambda: wp.launch(k.axpy, dim=5, device="cpu", inputs=[x, y, k.scalar(2.0)]), y


def test_a_capture_records_the_launches_and_replays_them(axpy):
    launch, y = axpy
    launch()  # loads the module: a capture cannot
    graph = captured("cpu", launch)
    assert np.array_equal(y.numpy(), np.full((5, 3), 2.0))  # recorded, not run
    wp.capture_launch(graph)
    wp.capture_launch(graph)
    assert np.array_equal(y.numpy(), np.full((5, 3), 6.0))


def test_the_collector_is_off_while_recording_and_back_after(axpy):
    launch, _ = axpy
    launch()
    seen = []
    assert gc.isenabled()
    captured("cpu", lambda: (seen.append(gc.isenabled()), launch()))
    assert seen == [False] and gc.isenabled()

    def broken():
        seen.append(gc.isenabled())
        raise RuntimeError("a launch that fails")

    with pytest.raises(RuntimeError, match="a launch that fails"):
        captured("cpu", broken)
    assert seen[-1] is False and gc.isenabled()
    gc.disable()  # a caller that has it off keeps it off
    try:
        captured("cpu", launch)
        assert not gc.isenabled()
    finally:
        gc.enable()
