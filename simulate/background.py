"""Host work run on a thread beside the caller's: a cut's update has passes that need nothing of each other (the
next sweep's shared faces, the multigrid hierarchy's patch, the device's set-up), and NumPy's and SciPy's passes
over large arrays let go of the GIL, as Warp's launches do.

While a task runs beside, the interpreter's switch interval is lowered (:data:`SWITCH_INTERVAL_S`). A thread
that holds the GIL keeps it until the interval has passed since another asked for it. So each call of the
caller's that lets go of the GIL for longer than the task takes to grab it (a CUDA launch or read-back through
ctypes, a kernel on the CPU) waited up to CPython's default 5 ms behind the task's Python. Measured with
``python -m benchmarks.gil_convoy``: 50 ctypes calls of 50 us took 264-269 ms beside a Python-bound thread at
the default interval, 20-25 ms at 0.2 ms, against 6 ms alone."""

from __future__ import annotations

import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

__all__ = ["Beside", "SWITCH_INTERVAL_S"]

#: the interpreter's switch interval [s] while any task runs beside (module docstring); the one before is put
#: back when the last of them ends
SWITCH_INTERVAL_S = 2e-4

_lock = threading.Lock()
_running = 0
_interval_before = None


def _task_started() -> None:
    global _running, _interval_before
    with _lock:
        if _running == 0:
            _interval_before = sys.getswitchinterval()
            sys.setswitchinterval(min(SWITCH_INTERVAL_S, _interval_before))
        _running += 1


def _task_ended() -> None:
    global _running
    with _lock:
        _running -= 1
        if _running == 0:
            sys.setswitchinterval(_interval_before)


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
                _task_ended()

        _task_started()
        pool = ThreadPoolExecutor(1, thread_name_prefix="hexcut-beside")
        try:
            self._future = pool.submit(timed)
        except BaseException:
            _task_ended()  # it never ran
            raise
        pool.shutdown(wait=False)  # the thread ends with its one task

    def result(self):
        return self._future.result()
