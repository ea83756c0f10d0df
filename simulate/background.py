"""Host work run on a thread beside the caller's: a cut's update has passes that need nothing of each other (the
next sweep's shared faces, the multigrid hierarchy's patch, the device's set-up), and NumPy's and SciPy's passes
over large arrays let go of the GIL, as Warp's launches do."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

__all__ = ["Beside"]


class Beside:
    """``fn(*args)`` run on a thread of its own from now; :meth:`result` waits for it and returns what it returned
    (or raises what it raised); :attr:`seconds`: how long it ran, once done."""

    def __init__(self, fn, *args):
        self.seconds = 0.0

        def timed():
            started = time.perf_counter()
            try:
                return fn(*args)
            finally:
                self.seconds = time.perf_counter() - started

        pool = ThreadPoolExecutor(1, thread_name_prefix="hexcut-beside")
        self._future = pool.submit(timed)
        pool.shutdown(wait=False)  # the thread ends with its one task

    def result(self):
        return self._future.result()
