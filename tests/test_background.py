"""simulate.background.Beside: a function run on a thread beside the caller's gives back what it returned, or
raises what it raised, at ``result()``, and says how long it ran."""

import threading
import time

import pytest

from simulate.background import Beside


def test_the_result_comes_back_from_another_thread_with_its_time():
    caller = threading.get_ident()

    def work(a, b):
        time.sleep(0.05)
        return a + b, threading.get_ident()

    beside = Beside(work, 2, 3)
    total, worker = beside.result()
    assert total == 5 and worker != caller
    assert beside.seconds >= 0.05


def test_what_the_function_raised_is_raised_at_result():
    def broken():
        raise ValueError("the patch found a broken lattice")

    beside = Beside(broken)
    with pytest.raises(ValueError, match="broken lattice"):
        beside.result()
    assert beside.seconds >= 0.0


def test_the_caller_runs_on_while_it_works():
    started = threading.Event()
    release = threading.Event()

    def wait_for_release():
        started.set()
        release.wait(5.0)
        return "done"

    beside = Beside(wait_for_release)
    assert started.wait(5.0)  # it is running while this thread goes on
    release.set()
    assert beside.result() == "done"


def test_the_switch_interval_is_lowered_while_tasks_run_and_put_back_after_the_last():
    """While a task runs beside, the caller's calls that let go of the GIL must get it back within
    SWITCH_INTERVAL_S, not CPython's 5 ms (simulate.background's docstring): the interval is lowered from the
    first task's start to the last one's end, an error included, and then is what it was."""
    import sys

    from simulate.background import SWITCH_INTERVAL_S

    before = sys.getswitchinterval()
    assert before > SWITCH_INTERVAL_S  # CPython's default, 5 ms
    first_go, second_go = threading.Event(), threading.Event()
    seen = []

    def work(go):
        seen.append(sys.getswitchinterval())
        go.wait(5.0)
        return "done"

    first = Beside(work, first_go)
    second = Beside(work, second_go)
    low = pytest.approx(SWITCH_INTERVAL_S, abs=1e-6)  # CPython keeps it in microseconds
    assert sys.getswitchinterval() == low
    first_go.set()
    assert first.result() == "done"
    time.sleep(0.01)  # the first task's clean-up has run: one still runs, the interval stays low
    assert sys.getswitchinterval() == low
    second_go.set()
    assert second.result() == "done"
    deadline = time.perf_counter() + 5.0
    while sys.getswitchinterval() != before and time.perf_counter() < deadline:
        time.sleep(0.001)  # the worker's finally runs just after its result is set
    assert sys.getswitchinterval() == before and seen == [low, low]

    def broken():
        raise ValueError("the patch found a broken lattice")

    failed = Beside(broken)
    with pytest.raises(ValueError):
        failed.result()
    deadline = time.perf_counter() + 5.0
    while sys.getswitchinterval() != before and time.perf_counter() < deadline:
        time.sleep(0.001)
    assert sys.getswitchinterval() == before
