"""What a thread running Python beside the caller costs the caller's calls that let go of the GIL (a diagnostic;
no record written): simulate.background.Beside at CPython's default switch interval and at its own.

    python -m benchmarks.gil_convoy [--calls 50] [--call-us 50] [--rounds 2]

The caller makes ``--calls`` ctypes calls of libc's usleep(``--call-us``), which let go of the GIL as Warp's CUDA
launches and read-backs do, first alone, then while a Beside task runs a Python loop, alternately with the switch
interval at CPython's 5 ms and at simulate.background.SWITCH_INTERVAL_S. Prints the calls' wall time per case.
"""

from __future__ import annotations

import argparse
import ctypes
import sys
import time

import simulate.background as background

DEFAULT_S = 0.005  # CPython's switch interval


def _python_loop(until: list) -> int:
    total = 0
    while not until:
        for i in range(1000):
            total += i
    return total


def _calls(libc, calls: int, call_us: int) -> float:
    started = time.perf_counter()
    for _ in range(calls):
        libc.usleep(call_us)
    return 1e3 * (time.perf_counter() - started)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--call-us", type=int, default=50)
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args(argv)
    libc = ctypes.CDLL(None)
    own = background.SWITCH_INTERVAL_S
    try:
        for _ in range(a.rounds):
            for interval in (DEFAULT_S, own):
                background.SWITCH_INTERVAL_S = interval
                alone = _calls(libc, a.calls, a.call_us)
                stop: list = []
                task = background.Beside(_python_loop, stop)
                time.sleep(0.01)  # the task is running
                beside = _calls(libc, a.calls, a.call_us)
                stop.append(True)
                task.result()
                print(f"switch interval {1e3 * interval:.1f} ms: {a.calls} calls of {a.call_us} us: alone "
                      f"{alone:.1f} ms, beside a Python-bound thread {beside:.1f} ms", flush=True)
    finally:
        background.SWITCH_INTERVAL_S = own
    return 0


if __name__ == "__main__":
    sys.exit(main())
