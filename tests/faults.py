"""Test-only fault injection for the hexcut CLI, without root: an OSError with a chosen errno, or a SIGKILL,
at one write site. Production code is not changed; this module patches the calls hexcut writes through
(``open``/``io.open``, ``os.open``, ``os.write``, ``os.pwrite``, ``os.fsync``, ``os.replace``, ``os.mkdir``) in the
process that runs the CLI.

    python tests/faults.py SPEC -- ARGS...   run ``hexcut ARGS`` in this process with the fault of SPEC (JSON)
    python tests/faults.py --serve [--warm SCENE OUT]
        a fork server: imports hexcut once (and runs SCENE into OUT to load every kernel), then reads one JSON
        request a line, {"argv", "fault", "stdout", "stderr", "cwd"}, runs it in a forked child and answers
        {"rc": N} (-9 for SIGKILL). The child is a process of its own: its exit code, its stderr and the
        interpreter's teardown (where h5py objects of a failed file used to segfault) are real.

SPEC: {"op": "open" | "write" | "fsync" | "replace" | "mkdir",
       "path": a glob on the absolute path (for replace: the destination),
       "errno": "ENOSPC" | "EROFS" | "EACCES" | "EIO" | "kill" | "SIGTERM" | "SIGINT" (sent to itself, the call
                then goes on: a signal arriving just then),
       "nth": the Nth matching call faults (default 1),
       "after": [GLOB, K] or [GLOB, K, "fsync"]: armed only once K renames onto GLOB (or K fsyncs of
                a file GLOB) have completed: after K checkpoints, after the Kth journal of the partial,
       "keep": with "kill" on a write, the share of that write's bytes that reach the file first}
An "open" fault raises as the kernel reports it at open (the path named); a "write" fault raises as Python
reports a failed write (no file named: hexcut must name it); "fsync", "replace", "mkdir" as those calls do.
"""

from __future__ import annotations

import builtins
import errno as errno_module
import fnmatch
import io
import json
import os
import signal
import sys

_REAL = {
    "open": builtins.open,
    "io_open": io.open,
    "os_open": os.open,
    "write": os.write,
    "pwrite": os.pwrite,
    "fsync": os.fsync,
    "replace": os.replace,
    "mkdir": os.mkdir,
    "close": os.close,
}


class _Fault:
    def __init__(self, spec: dict):
        self.op = spec["op"]
        self.glob = spec["path"]
        self.kill = spec["errno"] == "kill"
        self.signal = getattr(signal, spec["errno"]) if spec["errno"] in ("SIGTERM", "SIGINT") else None
        self.errno = 0 if self.kill or self.signal else getattr(errno_module, spec["errno"])
        self.nth = int(spec.get("nth", 1))
        self.after = spec.get("after")
        self.keep = float(spec.get("keep", 0.0))
        self.done = 0
        self.calls = 0
        self.fds: dict[int, str] = {}

    def armed(self) -> bool:
        return self.after is None or self.done >= int(self.after[1])

    def completed(self, op: str, path: str | None) -> None:
        """Count a completed rename or fsync towards ``after``."""
        if (
            self.after is not None
            and path is not None
            and op == (self.after[2] if len(self.after) > 2 else "replace")
            and fnmatch.fnmatch(path, self.after[0])
        ):
            self.done += 1

    def hit(self, op: str, path: str | None) -> bool:
        """Whether this call (op on path) is the one that faults."""
        if op != self.op or path is None or not fnmatch.fnmatch(path, self.glob) or not self.armed():
            return False
        self.calls += 1
        return self.calls == self.nth

    def fire(self, filename: str | None = None, filename2: str | None = None):
        if self.signal is not None:
            os.kill(os.getpid(), self.signal)
            return
        if self.kill:
            sys.stdout.flush()
            sys.stderr.flush()
            os.kill(os.getpid(), signal.SIGKILL)
        if filename2 is not None:
            raise OSError(self.errno, os.strerror(self.errno), filename, None, filename2)
        if filename is not None:
            raise OSError(self.errno, os.strerror(self.errno), filename)
        raise OSError(self.errno, os.strerror(self.errno))


class _File:
    """A Python file object whose writes may fault (what a full disk does to ``f.write``)."""

    def __init__(self, f, path: str, fault: _Fault):
        self._f, self._path, self._fault = f, path, fault

    def write(self, b):
        if self._fault.hit("write", self._path):
            if self._fault.kill and self._fault.keep:
                self._f.write(b[: int(len(b) * self._fault.keep)])
                self._f.flush()
            self._fault.fire()
        return self._f.write(b)

    def __enter__(self):
        self._f.__enter__()
        return self

    def __exit__(self, *exc):
        return self._f.__exit__(*exc)

    def __iter__(self):
        return iter(self._f)

    def __getattr__(self, name):
        return getattr(self._f, name)


def _path_of(file) -> str | None:
    if isinstance(file, int):
        return _FAULT.fds.get(file) if _FAULT else None
    try:
        return os.path.abspath(os.fspath(file))
    except TypeError:
        return None


_FAULT: _Fault | None = None


def install(spec: dict | None) -> None:
    """Patch the write calls of this process for the fault ``spec`` (None: nothing)."""
    global _FAULT
    if not spec:
        return
    fault = _FAULT = _Fault(spec)

    def fault_open(file, mode="r", *args, _real=_REAL["open"], **kwargs):
        path = _path_of(file)
        writing = any(c in mode for c in "wax+")
        if writing and fault.hit("open", path):
            fault.fire(path)
        f = _real(file, mode, *args, **kwargs)
        if writing and path is not None:
            try:
                fault.fds[f.fileno()] = path
            except (OSError, ValueError, AttributeError):
                pass
            if fault.op == "write" and fnmatch.fnmatch(path, fault.glob):
                return _File(f, path, fault)
        return f

    def io_open(file, mode="r", *args, **kwargs):
        return fault_open(file, mode, *args, _real=_REAL["io_open"], **kwargs)

    def os_open(path, flags, mode=0o777, *, dir_fd=None):
        p = _path_of(path)
        if flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT) and fault.hit("open", p):
            fault.fire(p)
        fd = _REAL["os_open"](path, flags, mode, dir_fd=dir_fd)
        if p is not None:
            fault.fds[fd] = p
        return fd

    def os_write(fd, data):
        if fault.hit("write", fault.fds.get(fd)):
            if fault.kill and fault.keep:
                _REAL["write"](fd, bytes(data)[: int(len(data) * fault.keep)])
            fault.fire()
        return _REAL["write"](fd, data)

    def os_pwrite(fd, data, offset):
        if fault.hit("write", fault.fds.get(fd)):
            if fault.kill and fault.keep:
                _REAL["pwrite"](fd, bytes(data)[: int(len(data) * fault.keep)], offset)
            fault.fire()
        return _REAL["pwrite"](fd, data, offset)

    def os_fsync(fd):
        fd_number = fd if isinstance(fd, int) else fd.fileno()
        if fault.hit("fsync", fault.fds.get(fd_number)):
            fault.fire()
        _REAL["fsync"](fd)
        fault.completed("fsync", fault.fds.get(fd_number))

    def os_replace(src, dst, *, src_dir_fd=None, dst_dir_fd=None):
        s, d = _path_of(src), _path_of(dst)
        if fault.hit("replace", d):
            fault.fire(s, d)
        _REAL["replace"](src, dst, src_dir_fd=src_dir_fd, dst_dir_fd=dst_dir_fd)
        fault.completed("replace", d)

    def os_mkdir(path, mode=0o777, *, dir_fd=None):
        p = _path_of(path)
        if fault.hit("mkdir", p):
            fault.fire(p)
        return _REAL["mkdir"](path, mode, dir_fd=dir_fd)

    def os_close(fd):
        fault.fds.pop(fd, None)
        return _REAL["close"](fd)

    builtins.open = fault_open
    io.open = io_open
    os.open, os.write, os.pwrite, os.fsync = os_open, os_write, os_pwrite, os_fsync
    os.replace, os.mkdir, os.close = os_replace, os_mkdir, os_close


def _run(argv: list[str], spec: dict | None) -> int:
    install(spec)
    from pipeline.cli import main

    return main(argv)


def _serve(warm: list[str] | None) -> None:
    import contextlib

    import pipeline.api  # noqa: F401  (everything a stage imports, once, before any fork)
    import postprocess.render  # noqa: F401
    import postprocess.report  # noqa: F401
    from pipeline.cli import main

    if warm:
        with contextlib.redirect_stdout(sys.stderr):
            main(["run", warm[0], "--out", warm[1], "--no-progress", "--force"])
    import gc

    gc.freeze()  # what the server holds is never traversed by a child's collector: a child exits in 0.1 s, not 0.6
    replies = sys.stdout
    print(json.dumps({"ready": True}), file=replies, flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        pid = os.fork()
        if pid:
            print(json.dumps({"pid": pid}), file=replies, flush=True)
        else:
            for fd, name in ((1, req["stdout"]), (2, req["stderr"])):
                target = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                os.dup2(target, fd)
                os.close(target)
            os.chdir(req.get("cwd") or os.getcwd())
            code = _run(req["argv"], req.get("fault"))
            sys.stdout.flush()
            sys.stderr.flush()
            # a normal exit: atexit handlers and the freeing of every object run, as in a process of its own
            sys.exit(code)
        _, status = os.waitpid(pid, 0)
        rc = -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)
        print(json.dumps({"rc": rc}), file=replies, flush=True)


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if sys.argv[1] == "--serve":
        _serve(sys.argv[3:5] if len(sys.argv) > 2 and sys.argv[2] == "--warm" else None)
    else:
        sep = sys.argv.index("--")
        sys.exit(_run(sys.argv[sep + 1 :], json.loads(sys.argv[1]) if sys.argv[1] else None))
