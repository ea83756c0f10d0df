"""Stage artifacts on disk: written under a temporary name and renamed, and skipped when up to date.

A stage stores the digest of everything it depends on (its scene sections, the upstream artifact's
digest, the input file's hash, hexcut's version) in its artifact. It re-runs only when the digest
differs or ``--force`` is given; a half-written artifact never carries the final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import h5py

from pipeline import __version__


def digest(*parts: str) -> str:
    h = hashlib.sha256()
    h.update(__version__.encode())
    for p in parts:
        h.update(b"\0")
        h.update(str(p).encode())
    return h.hexdigest()


def stored_digest(path: Path) -> str | None:
    """The inputs_digest stored in an HDF5 or JSON artifact, or None if absent/unreadable/incomplete."""
    path = Path(path)
    if not path.exists():
        return None
    try:
        if path.suffix == ".json":
            return json.loads(path.read_text()).get("inputs_digest")
        with h5py.File(path, "r") as f:
            if "complete" in f.attrs and not bool(f.attrs["complete"]):
                return None
            d = f.attrs.get("inputs_digest")
            return d.decode() if isinstance(d, bytes) else d
    except Exception:
        return None


@contextlib.contextmanager
def atomic_file(target: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it to ``target`` on success, delete it on failure."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(target: Path) -> Iterator[Path]:
    """Like atomic_file for a folder: the old folder is replaced only once the new one is complete."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        yield tmp
        old = target.with_name(f".{target.name}.old-{os.getpid()}")
        if target.exists():
            os.replace(target, old)
        os.replace(tmp, target)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_json(target: Path, data: dict) -> None:
    with atomic_file(target) as tmp:
        tmp.write_text(json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


class FolderInUse(Exception):
    """Another live hexcut process writes this run folder."""


@contextlib.contextmanager
def run_lock(folder: Path, log=print) -> Iterator[None]:
    """Hold ``folder/.hexcut.lock`` (the owner's PID) while a stage writes the folder: a second run into
    it is refused; a lock left by a dead process is taken over, with a note."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / ".hexcut.lock"
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and _pid_alive(pid):
                raise FolderInUse(f"{folder} is being written by hexcut process {pid} ({lock}); wait for it, "
                                  "or give another --out") from None
            log(f"note: taking over {lock} left by process {pid or '?'}, which is gone")
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()}\n")
        break
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def remove_stale_temporaries(folder: Path, log=print) -> list[Path]:
    """Delete ``.NAME.tmp-PID`` files and folders that processes which are gone left behind (a kill -9
    mid-write); returns what was removed."""
    removed = []
    folder = Path(folder)
    if not folder.is_dir():
        return removed
    for p in folder.glob(".*.tmp-*"):
        pid = p.name.rsplit("-", 1)[-1]
        if not pid.isdigit() or _pid_alive(int(pid)):
            continue
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    if removed:
        log(f"note: removed {len(removed)} temporary file(s) a stopped run left in {folder}: "
            + ", ".join(p.name for p in removed[:5]))
    return removed
