"""How a run is told to stop: SIGTERM (and Ctrl-C) raised where the process is, and remembered.

A signal's exception can land inside a library's callback into Python (h5py calls hexcut's journaled
file from inside HDF5), where the library prints and drops it: the run would go on and end with exit 0,
"finished", although it was asked to stop. So the handlers also note the request, and the step loop
raises it again at the next step (:func:`raise_if_requested`)."""

from __future__ import annotations

import signal
import threading


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is, so the stage closes its files as for Ctrl-C."""


_requested: type[KeyboardInterrupt] | None = None


def _on_signal(signum, frame):
    global _requested
    _requested = Terminated if signum == signal.SIGTERM else KeyboardInterrupt
    raise _requested()


def install() -> None:
    """Handle SIGTERM and SIGINT in this (main) thread; no stop requested yet."""
    global _requested
    _requested = None
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)


def raise_if_requested() -> None:
    """Raise the stop a signal asked for, in case its first raise was swallowed."""
    if _requested is not None:
        raise _requested()
