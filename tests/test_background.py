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
