"""Stage artifacts on disk: written under a temporary name and renamed, and skipped when up to date.

A stage stores the digest of everything it depends on (its scene sections, the upstream artifact's
digest, the input file's hash, hexcut's version) in its artifact. It re-runs only when the digest
differs or ``--force`` is given; a half-written artifact never carries the final name.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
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
def named(path: Path) -> Iterator[None]:
    """An OSError raised inside that names no file (a failed ``write()`` or ``close()``, as Python reports
    it) is given ``path``, so the one line the CLI prints says which file the system refused."""
    try:
        yield
    except OSError as exc:
        if exc.filename is None:
            exc.filename = str(path)
        raise


@contextlib.contextmanager
def atomic_file(target: Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; rename it to ``target`` on success, delete it on failure.
    An I/O error of the body that names no file is given the temporary's name (the CLI shows the target)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    try:
        with named(tmp):
            yield tmp
        os.replace(tmp, target)
    except BaseException:
        unlink_quietly(tmp)
        raise


def unlink_quietly(path: Path) -> None:
    """Remove a temporary after a failure; a second failure (EIO, EROFS) must not hide the first."""
    try:
        Path(path).unlink(missing_ok=True)
    except OSError:
        pass


def write_synced(path: Path, data) -> None:
    """Write ``data`` (bytes-like) to ``path`` and fsync it; errors name ``path``."""
    with named(path):
        with open(path, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())


def fsync_dir(folder: Path) -> None:
    """Sync a folder, so a rename in it survives a power loss."""
    with named(folder):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def hdf5_image(fill) -> memoryview:
    """An HDF5 file built in memory: ``fill(file_like)`` writes it (h5py takes a file object wherever it
    takes a path). Artifacts are written this way, then put on disk by :func:`write_file`: HDF5 never writes
    to the disk itself, because when its own write fails (disk full) closing the file fails too and its
    objects crash the interpreter as they are freed (a segfault, exit 139, after two tracebacks; h5py issue
    914), while a failed Python write is one OSError naming the file."""
    buf = io.BytesIO()
    fill(buf)
    return buf.getbuffer()


def write_file(target: Path, data) -> None:
    """``data`` becomes ``target`` whole: a temporary beside it, synced, renamed, the folder synced."""
    with atomic_file(target) as tmp:
        write_synced(tmp, data)
    fsync_dir(Path(target).parent)


def write_hdf5(target: Path, fill) -> None:
    """An HDF5 artifact written whole and atomically (:func:`hdf5_image`, :func:`write_file`)."""
    write_file(target, hdf5_image(fill))


@contextlib.contextmanager
def atomic_dir(target: Path) -> Iterator[Path]:
    """Like atomic_file for a folder: the old folder is replaced only once the new one is complete; if the
    swap fails, the old folder is put back. Errors inside that name no file are given the folder's name."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    # the old folder's name while it is swapped out: a temporary's, so a run killed right then has it removed
    old = target.with_name(f".{target.name}.old.tmp-{os.getpid()}")
    moved = False
    try:
        with named(tmp):
            yield tmp
        if target.exists():
            os.replace(target, old)
            moved = True
        os.replace(tmp, target)
        moved = False
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        if moved:
            try:
                os.replace(old, target)
            except OSError:
                pass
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
                raise FolderInUse(
                    f"{folder} is being written by hexcut process {pid} ({lock}); wait for it, or give another --out"
                ) from None
            log(f"note: taking over {lock} left by process {pid or '?'}, which is gone")
            lock.unlink(missing_ok=True)
            continue
        try:
            with named(lock), os.fdopen(fd, "w") as f:
                f.write(f"{os.getpid()}\n")
        except BaseException:  # no lock left behind that names no owner
            unlink_quietly(lock)
            raise
        break
    try:
        yield
    finally:
        unlink_quietly(lock)  # a lock that cannot be removed names a PID that is gone: the next run takes it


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
        log(
            f"note: removed {len(removed)} temporary file(s) a stopped run left in {folder}: "
            + ", ".join(p.name for p in removed[:5])
        )
    return removed
