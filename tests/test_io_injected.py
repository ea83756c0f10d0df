"""An I/O error at any write of any stage, injected without root (tests/faults.py): ENOSPC, EROFS, EACCES and EIO
at every place a stage writes a file give exit 1 and one line naming the path and what the system said, no
traceback, and no output that a later up-to-date check would take for complete; a simulation keeps its last
good checkpoint, and ``--resume`` once the fault is gone gives the uninterrupted run bit for bit. A kill -9 in
the middle of a checkpoint write, between its sync and its rename, and in the middle of a flush of the
partial results file loses nothing either.

Every case runs the CLI in a process of its own, forked from a server that imported hexcut once
(tests/faults.py --serve): its exit code, its stderr and the interpreter's teardown are a real process's.
"""

from __future__ import annotations

import errno as errno_codes
import json
import os
import select
import shutil
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENE = """name: io
volume: {phantom: block, size: [6, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials: {1: {name: rubber, E: 1.0e6, nu: 0.3, density: 1000.0}}
boundary: {fixed: [{face: xmin}]}
loads: {gravity: {acceleration: [0, 0, -9.81]}}
solver: {dt: 0.01, steps: 8, rayleigh: {alpha: 1.0, beta: 0.001}, device: cpu}
output: {every: 2, png: PNG}
"""
ERRNOS = ("ENOSPC", "EROFS", "EACCES", "EIO")
CHECKPOINTS = "*/results.checkpoint.h5"
ARTIFACT = {"preprocess": "volume.h5", "mesh": "model.h5", "simulate": "results.h5", "post": "report.json"}
UPSTREAM = {
    "preprocess": (),
    "mesh": ("volume.h5",),
    "simulate": ("volume.h5", "model.h5"),
    "post": ("volume.h5", "model.h5", "results.h5"),
}


@dataclass(frozen=True)
class Site:
    name: str
    stage: str  #: the command run: preprocess, mesh, simulate, post
    op: str  #: "split": EACCES/EROFS where the file is opened, ENOSPC/EIO at its first write; else the call
    path: str  #: glob on the absolute path
    shown: str  #: the path the error line must name ({run}: the run folder)
    after: list | None = None  #: armed once [GLOB, K] renames (or [GLOB, K, "fsync"] syncs) are complete
    checkpoint: int | None = None  #: simulate: the step of the checkpoint left (None: none yet)
    png: bool = False


SITES = [
    Site("run lock", "preprocess", "split", "*/.hexcut.lock", "{run}/.hexcut.lock"),
    Site("preprocess.json", "preprocess", "split", "*/.preprocess.json.tmp-*", "{run}/preprocess.json"),
    Site("volume.h5", "preprocess", "split", "*/.volume.h5.tmp-*", "{run}/volume.h5"),
    Site("volume.h5 fsync", "preprocess", "fsync", "*/.volume.h5.tmp-*", "{run}/volume.h5"),
    Site("volume.h5 rename", "preprocess", "replace", "*/volume.h5", "{run}/volume.h5"),
    Site("model.h5", "mesh", "split", "*/.model.h5.tmp-*", "{run}/model.h5"),
    Site("model.h5 rename", "mesh", "replace", "*/model.h5", "{run}/model.h5"),
    Site("partial, first flush", "simulate", "split", "*/results.h5.partial", "{run}/results.h5.partial"),
    Site(
        "partial, flush at step 4",
        "simulate",
        "write",
        "*/results.h5.partial",
        "{run}/results.h5.partial",
        after=[CHECKPOINTS, 2],
        checkpoint=2,
    ),
    Site(
        "partial's journal, step 4",
        "simulate",
        "split",
        "*/results.h5.partial.journal",
        "{run}/results.h5.partial.journal",
        after=[CHECKPOINTS, 2],
        checkpoint=2,
    ),
    Site(
        "checkpoint, step 4",
        "simulate",
        "split",
        "*/.results.checkpoint.h5.tmp-*",
        "{run}/results.checkpoint.h5",
        after=[CHECKPOINTS, 2],
        checkpoint=2,
    ),
    Site(
        "checkpoint fsync, step 4",
        "simulate",
        "fsync",
        "*/.results.checkpoint.h5.tmp-*",
        "{run}/results.checkpoint.h5",
        after=[CHECKPOINTS, 2],
        checkpoint=2,
    ),
    Site(
        "checkpoint rename, step 4",
        "simulate",
        "replace",
        CHECKPOINTS,
        "{run}/results.checkpoint.h5",
        after=[CHECKPOINTS, 2],
        checkpoint=2,
    ),
    Site(
        "run folder fsync after a checkpoint",
        "simulate",
        "fsync",
        "*/run",
        "{run}",
        after=[CHECKPOINTS, 2],
        checkpoint=2,
    ),
    # the last flushes: the finished file's attributes, then what HDF5 wrote while it closed the file (the 6th
    # commit with a journal: steps 2, 4, 6, 8, the attributes, the close)
    Site(
        "partial, flush of the finished file",
        "simulate",
        "write",
        "*/results.h5.partial",
        "{run}/results.h5.partial",
        after=[CHECKPOINTS, 5],
        checkpoint=8,
    ),
    Site(
        "partial, once HDF5 closed it",
        "simulate",
        "write",
        "*/results.h5.partial",
        "{run}/results.h5.partial",
        after=["*/results.h5.partial.journal", 6, "fsync"],
        checkpoint=8,
    ),
    Site(
        "results.h5 rename",
        "simulate",
        "replace",
        "*/results.h5",
        "{run}/results.h5.partial -> {run}/results.h5",
        checkpoint=8,
    ),
    Site("post folder", "post", "mkdir", "*/.post.tmp-*", "{run}/post"),
    Site("step VTU", "post", "split", "*/.post.tmp-*/step_00002.vtu", "{run}/post/step_00002.vtu"),
    Site("results.pvd", "post", "split", "*/.post.tmp-*/results.pvd", "{run}/post/results.pvd"),
    Site("results.xdmf", "post", "split", "*/.post.tmp-*/results.xdmf", "{run}/post/results.xdmf"),
    Site("results.xdmf2", "post", "split", "*/.post.tmp-*/results.xdmf2", "{run}/post/results.xdmf2"),
    Site("von_mises.png", "post", "split", "*/.post.tmp-*/von_mises.png", "{run}/post/von_mises.png", png=True),
    Site("energy.png", "post", "split", "*/.post.tmp-*/energy.png", "{run}/post/energy.png", png=True),
    Site("post rename", "post", "replace", "*/post", "{run}/post"),
    Site("report.json", "post", "split", "*/.report.json.tmp-*", "{run}/report.json"),
    Site("report.json rename", "post", "replace", "*/report.json", "{run}/report.json"),
]


class Hexcut:
    """The fork server of tests/faults.py: ``run(argv, fault)`` -> (exit code, stdout, stderr)."""

    def __init__(self, folder: Path, warm_scene: Path):
        self.folder = folder
        env = dict(os.environ, PYTHONPATH=str(ROOT), WARP_CACHE_PATH=str(ROOT / ".warp-cache"))
        self.server = subprocess.Popen(
            [
                sys.executable,
                str(ROOT / "tests" / "faults.py"),
                "--serve",
                "--warm",
                str(warm_scene),
                str(folder / "warm"),
            ],
            cwd=ROOT,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=open(folder / "server.err", "w"),  # the server's own output, shown if it dies
            text=True,
        )
        assert self._reply(300) == {"ready": True}
        self.count = 0

    def _reply(self, timeout: float) -> dict:
        ready, _, _ = select.select([self.server.stdout], [], [], timeout)
        if not ready:
            raise TimeoutError(f"no answer from the fork server in {timeout} s")
        line = self.server.stdout.readline()
        assert line, f"the fork server is gone: {(self.folder / 'server.err').read_text()[-3000:]}"
        return json.loads(line)

    def run(self, *argv, fault: dict | None = None, timeout: float = 120):
        self.count += 1
        out, err = self.folder / f"{self.count}.out", self.folder / f"{self.count}.err"
        argv = [str(a) for a in argv] + (["--no-progress"] if argv[0] in ("simulate", "run") else [])
        self.server.stdin.write(
            json.dumps({"argv": argv, "fault": fault, "stdout": str(out), "stderr": str(err), "cwd": str(ROOT)}) + "\n"
        )
        self.server.stdin.flush()
        pid = self._reply(10)["pid"]
        try:
            rc = self._reply(timeout)["rc"]
        except TimeoutError:
            os.kill(pid, signal.SIGKILL)
            self._reply(10)
            raise
        return rc, out.read_text(), err.read_text()

    def close(self):
        self.server.stdin.close()
        self.server.wait(timeout=30)


@pytest.fixture(scope="module")
def hexcut(tmp_path_factory):
    """The server, the scenes and run folders after each stage; ``base/post`` holds the uninterrupted run."""
    d = tmp_path_factory.mktemp("injected")
    scenes = {False: d / "io.yaml", True: d / "io_png.yaml"}
    for png, path in scenes.items():
        path.write_text(SCENE.replace("PNG", str(png).lower()))
    h = Hexcut(d, scenes[True])
    h.scenes = scenes
    h.base = {}
    previous = None
    for stage in ("preprocess", "mesh", "simulate", "post"):
        folder = d / "base" / stage
        if previous is not None:
            shutil.copytree(previous, folder)
            code, _, err = h.run(UPSTREAM_STAGE[stage], scenes[False], "--out", folder)
            assert code == 0, err
        else:
            folder.mkdir(parents=True)
        h.base[stage] = previous = folder
    shutil.copytree(previous, d / "base" / "done")
    code, _, err = h.run("post", scenes[False], "--out", d / "base" / "done")
    assert code == 0, err
    h.base["done"] = d / "base" / "done"
    h.reference = h.base["post"] / "results.h5"
    yield h
    h.close()


UPSTREAM_STAGE = {"mesh": "preprocess", "simulate": "mesh", "post": "simulate"}


def fault_of(site: Site, err: str, **more) -> dict:
    op = site.op if site.op != "split" else ("open" if err in ("EACCES", "EROFS") else "write")
    spec = {"op": op, "path": site.path, "errno": err, **more}
    if site.after is not None:
        spec["after"] = site.after
    return spec


def digests(run: Path, names) -> dict:
    from pipeline.artifacts import stored_digest

    return {n: stored_digest(run / n) for n in names}


def same_results(a: Path, b: Path) -> None:
    """Bit-identical fields and series (all but the wall time)."""
    with h5py.File(a) as f, h5py.File(b) as g:
        assert list(f["fields/step"][()]) == list(g["fields/step"][()])
        for k in ("displacement", "velocity", "stress", "von_mises"):
            assert np.array_equal(f["fields"][k][()], g["fields"][k][()]), k
        assert sorted(f["series"]) == sorted(g["series"])
        for k in f["series"]:
            if k != "wall_s":
                assert np.array_equal(f["series"][k][()], g["series"][k][()]), k


def checkpoint_step(run: Path, reference: Path) -> int | None:
    """The step of the run's checkpoint, after checking its state is the uninterrupted run's at that step."""
    path = run / "results.checkpoint.h5"
    if not path.exists():
        return None
    with h5py.File(path) as c, h5py.File(reference) as r:
        step = int(c["checkpoint"].attrs["step"])
        k = list(r["fields/step"][()]).index(step)
        field = r["fields/displacement"]
        assert np.array_equal(c["checkpoint/u"][()].astype(field.dtype), field[k])
    return step


def leftovers(run: Path) -> list[str]:
    return sorted(p.name for p in run.glob(".*") if ".tmp-" in p.name or p.name == ".hexcut.lock")


@pytest.mark.parametrize("err", ERRNOS)
@pytest.mark.parametrize("site", SITES, ids=[s.name for s in SITES])
def test_an_io_error_at_a_write_site_is_one_line_exit_1_and_leaves_nothing_that_looks_complete(
    hexcut, tmp_path, site, err
):
    run = tmp_path / "run"
    shutil.copytree(hexcut.base[site.stage], run)
    scene = hexcut.scenes[site.png]
    upstream = digests(run, UPSTREAM[site.stage])
    code, out, stderr = hexcut.run(site.stage, scene, "--out", run, fault=fault_of(site, err))

    assert code == 1, stderr
    lines = stderr.strip().splitlines()
    n = getattr(errno_codes, err)
    shown = site.shown.format(run=run)
    assert len(lines) == 1 and lines[0].startswith("hexcut: I/O error: "), stderr
    assert f"I/O error: {shown}: {os.strerror(n)} (errno {n})" in lines[0]
    for bad in ("Traceback", "Exception ignored", "Fatal Python error"):
        assert bad not in stderr + out
    # nothing a make-like check would take for this stage's finished output, nothing left half-written
    artifact = ARTIFACT[site.stage]
    assert not (run / artifact).exists(), f"{artifact} exists after a failed {site.stage}"
    if site.stage == "preprocess":
        assert not (run / "preprocess.json").exists()  # it would describe a volume.h5 that is not there
    assert leftovers(run) == []
    assert digests(run, UPSTREAM[site.stage]) == upstream  # finished stages are kept as they were
    if site.stage == "simulate":
        assert checkpoint_step(run, hexcut.reference) == site.checkpoint

    if site.png:  # rendering is slow; the other post sites show the re-run
        return
    # the fault gone, the same command finishes the stage (a simulation from its checkpoint)
    again = [site.stage, scene, "--out", run] + (["--resume"] if site.stage == "simulate" else [])
    code, out, stderr = hexcut.run(*again)
    assert code == 0, stderr
    if site.checkpoint is not None:
        assert f"resuming results.h5.partial at step {site.checkpoint}" in out
    final = digests(run, [artifact])[artifact]
    assert final is not None and final == digests(hexcut.base["done"], [artifact])[artifact]  # the uninterrupted run's
    if site.stage == "simulate":
        same_results(hexcut.reference, run / "results.h5")
        assert not any(
            (run / n).exists() for n in ("results.h5.partial", "results.checkpoint.h5", "results.h5.partial.journal")
        )
    if site.stage == "post":
        report = json.loads((run / "report.json").read_text())
        assert report["outputs"]["vtu"] == [f"step_{s:05d}.vtu" for s in (0, 2, 4, 6, 8)]
        assert sorted(p.name for p in (run / "post").iterdir()) == sorted(
            report["outputs"]["vtu"] + ["results.pvd"] + report["outputs"]["xdmf"] + report["outputs"]["png"]
        )
    assert leftovers(run) == []


def test_the_fault_wrapper_gives_the_same_answer_in_a_plain_subprocess(hexcut, tmp_path):
    """The fork server hides nothing: the wrapper run as its own interpreter fails the same way."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), WARP_CACHE_PATH=str(ROOT / ".warp-cache"))
    for site in (SITES[2], SITES[8]):  # volume.h5 at its first write, the partial at step 4
        run = tmp_path / site.stage
        shutil.copytree(hexcut.base[site.stage], run)
        argv = [site.stage, str(hexcut.scenes[False]), "--out", str(run)] + (
            ["--no-progress"] if site.stage == "simulate" else []
        )
        r = subprocess.run(
            [sys.executable, str(ROOT / "tests" / "faults.py"), json.dumps(fault_of(site, "ENOSPC")), "--", *argv],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 1
        assert r.stderr.strip().splitlines() == [
            f"hexcut: I/O error: {site.shown.format(run=run)}: No space left on device (errno 28); finished stages "
            "and a simulation's last checkpoint are kept"
        ]


# ----------------------------------------------------------------------------------------------- kill -9
def _killed_then_resumed(hexcut, tmp_path, fault: dict, before: int, inspect=None):
    """Run simulate with a SIGKILL at ``fault``; check the checkpoint of step ``before`` survived; resume."""
    run = tmp_path / "run"
    shutil.copytree(hexcut.base["simulate"], run)
    code, _, err = hexcut.run("simulate", hexcut.scenes[False], "--out", run, fault=fault)
    assert code == -signal.SIGKILL, err
    assert not (run / "results.h5").exists()
    assert checkpoint_step(run, hexcut.reference) == before  # the previous checkpoint, whole
    left = {p.name: _checkpoint_in(p) for p in run.iterdir()}
    if inspect is not None:
        inspect(run)
    code, out, err = hexcut.run("simulate", hexcut.scenes[False], "--out", run, "--resume")
    assert code == 0, err
    assert "taking over" in out  # the dead run's lock
    assert f"resuming results.h5.partial at step {before}" in out
    same_results(hexcut.reference, run / "results.h5")
    assert leftovers(run) == [] and not (run / "results.h5.partial.journal").exists()
    return left, out


def _checkpoint_in(path: Path):
    """The step of the checkpoint a file holds; "torn" when it is not a whole HDF5 file; None for others."""
    if ".results.checkpoint.h5.tmp-" not in path.name:
        return None
    try:
        with h5py.File(path, "r") as f:
            return int(f["checkpoint"].attrs["step"])
    except Exception:
        return "torn"


@pytest.mark.parametrize("seed", range(3))
def test_kill_9_in_the_middle_of_a_checkpoint_write_keeps_the_one_before(hexcut, tmp_path, seed):
    rng = np.random.default_rng(seed)
    done, keep = int(rng.integers(1, 4)), float(rng.uniform(0.05, 0.95))  # after 1-3 checkpoints, at a byte
    fault = {
        "op": "write",
        "path": "*/.results.checkpoint.h5.tmp-*",
        "errno": "kill",
        "keep": keep,
        "after": [CHECKPOINTS, done],
    }
    left, out = _killed_then_resumed(hexcut, tmp_path, fault, before=2 * (done - 1))
    assert [v for v in left.values() if v is not None] == ["torn"]  # the new one, torn, never renamed
    assert "removed 1 temporary file" in out


@pytest.mark.parametrize("seed", range(2))
def test_kill_9_after_the_checkpoint_is_synced_but_before_its_rename(hexcut, tmp_path, seed):
    done = int(np.random.default_rng(10 + seed).integers(1, 4))
    fault = {"op": "replace", "path": CHECKPOINTS, "errno": "kill", "after": [CHECKPOINTS, done]}
    left, out = _killed_then_resumed(hexcut, tmp_path, fault, before=2 * (done - 1))
    assert [v for v in left.values() if v is not None] == [2 * done]  # the new one, whole, never renamed
    assert "removed 1 temporary file" in out


@pytest.mark.parametrize("where", ["appending", "journal", "in place"])
def test_kill_9_in_the_middle_of_a_flush_of_the_partial_loses_nothing(hexcut, tmp_path, where):
    """The partial's flush is all or nothing: new bytes first (torn: beyond what the file's metadata
    reaches), then the overwrites by a journal (torn: dropped, the file not yet touched; complete: replayed)."""
    rng = np.random.default_rng({"appending": 20, "journal": 21, "in place": 22}[where])
    done, keep = int(rng.integers(1, 4)), float(rng.uniform(0.05, 0.95))
    fault = {
        "appending": {"op": "write", "path": "*/results.h5.partial", "after": [CHECKPOINTS, done]},
        "journal": {"op": "write", "path": "*/results.h5.partial.journal", "after": [CHECKPOINTS, done]},
        "in place": {
            "op": "write",
            "path": "*/results.h5.partial",
            "after": ["*/results.h5.partial.journal", done, "fsync"],
        },
    }[where]
    fault.update(errno="kill", keep=keep)
    # killed in the flush of output step 2 done (the journal's first use: step 2; step 0 only appends)
    left, _ = _killed_then_resumed(
        hexcut, tmp_path, fault, before=2 * (done - 1), inspect=lambda run: _landed(run, where, done)
    )
    assert ("results.h5.partial.journal" in left) == (where != "appending")


def _landed(run: Path, where: str, done: int) -> None:
    """On a copy of the killed run: the flush landed whole (a complete journal, replayed) or not at all."""
    from simulate.results import recover_journal

    copy = run.with_name("inspected")
    shutil.copytree(run, copy)
    assert recover_journal(copy / "results.h5.partial") == (where == "in place")
    with h5py.File(copy / "results.h5.partial") as f:
        assert list(f["fields/step"][()]) == list(range(0, 2 * done + 1 if where == "in place" else 2 * done - 1, 2))


def test_a_post_rerun_that_fails_to_swap_its_folder_puts_the_old_one_back(hexcut, tmp_path):
    """--force over a finished post stage, the rename of the new post folder refused: the old folder is put
    back (before: it stayed hidden as .post.old-PID for ever, and post/ was gone while report.json said done)."""
    run = tmp_path / "run"
    shutil.copytree(hexcut.base["done"], run)
    before = sorted(p.name for p in (run / "post").iterdir())
    code, _, err = hexcut.run(
        "post", hexcut.scenes[False], "--out", run, "--force", fault={"op": "replace", "path": "*/post", "errno": "EIO"}
    )
    assert code == 1 and err.strip() == (
        f"hexcut: I/O error: {run}/post: Input/output error (errno 5); finished "
        "stages and a simulation's last checkpoint are kept"
    )
    assert sorted(p.name for p in (run / "post").iterdir()) == before
    assert not (run / "report.json").exists()  # taken away first: the folder is not this run's
    assert leftovers(run) == []


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_while_hdf5_writes_the_partial_is_the_interrupt_and_resumes(hexcut, tmp_path, sig):
    """SIGTERM or Ctrl-C arriving while HDF5 is inside the partial's file object (a flush at step 4): exit 143 or
    130 with its one line, the checkpoint of step 4 written first, --resume bit-identical (without deferring the
    signals the interrupt cut HDF5's flush short: the run kept only the checkpoint of step 2)."""
    run = tmp_path / "run"
    shutil.copytree(hexcut.base["simulate"], run)
    fault = {"op": "write", "path": "*/results.h5.partial", "errno": sig, "after": [CHECKPOINTS, 2]}
    code, _, err = hexcut.run("simulate", hexcut.scenes[False], "--out", run, fault=fault)
    assert code == {"SIGTERM": 143, "SIGINT": 130}[sig], err
    assert err.strip().splitlines() == [
        "hexcut: terminated (SIGTERM); a simulation keeps its checkpoint: continue with --resume"
        if sig == "SIGTERM"
        else "hexcut: interrupted; a simulation keeps its checkpoint: continue with --resume"
    ]
    assert checkpoint_step(run, hexcut.reference) == 4  # the interrupt waited for the checkpoint being written
    code, out, err = hexcut.run("simulate", hexcut.scenes[False], "--out", run, "--resume")
    assert code == 0 and "resuming results.h5.partial at step 4" in out, err
    same_results(hexcut.reference, run / "results.h5")


# ------------------------------------------------------------------------------ the partial's journal
def _model_of(ops, size0=0):
    """The bytes a sequence of (offset, data) writes and ("truncate", n) ops leaves."""
    buf = bytearray(size0)
    for op in ops:
        if op[0] == "truncate":
            del buf[op[1] :]
            buf.extend(bytes(max(0, op[1] - len(buf))))
        else:
            off, data = op
            buf.extend(bytes(max(0, off + len(data) - len(buf))))
            buf[off : off + len(data)] = data
    return bytes(buf)


def _random_ops(rng, size, n=40, shrink=True):
    ops = []
    for _ in range(n):
        if rng.random() < 0.1:
            size = int(rng.integers(size if not shrink else 0, size + 2000))
            ops.append(("truncate", size))
        else:
            off = int(rng.integers(0, size + 1500))
            data = rng.bytes(int(rng.integers(1, 900)))
            ops.append((off, data))
            size = max(size, off + len(data))
    return ops


def _play(f, ops):
    for op in ops:
        if op[0] == "truncate":
            f.truncate(op[1])
        else:
            f.seek(op[0])
            f.write(op[1])


@pytest.mark.parametrize("seed", range(4))
def test_the_journaled_file_commits_all_or_nothing(tmp_path, monkeypatch, seed):
    """Random writes and truncates: reads see them before the commit, the file holds them after; a commit
    that fails while growing the file (disk full) leaves it as it was; one that fails while overwriting it
    (an I/O error, a kill) is replayed from its journal by the next open."""
    from simulate.results import JournaledFile, journal_of, recover_journal

    rng = np.random.default_rng(seed)
    path = tmp_path / "f.partial"
    first, second = _random_ops(rng, 0), None
    f = JournaledFile(path, create=True)
    _play(f, first)
    want = _model_of(first)
    f.seek(0)
    assert f.read() == want and path.stat().st_size == 0  # in memory only
    f.commit()
    assert path.read_bytes() == want and not journal_of(path).exists()
    real = os.pwrite
    for phase in ("growing", "overwriting"):
        # (growing: no truncate into the file, which sends every write by the journal)
        second = _random_ops(rng, len(want), shrink=phase == "overwriting")
        after = _model_of([(0, want)] + second)
        _play(f, second)
        f.seek(0)
        assert f.read() == after

        size = len(want)

        def failing(fd, data, offset, phase=phase, size=size):
            grows = offset + len(data) > size
            if (phase == "growing") == grows:
                real(fd, bytes(data)[: len(data) // 2], offset)  # torn, then the error
                raise OSError(5, os.strerror(5))
            return real(fd, data, offset)

        monkeypatch.setattr(os, "pwrite", failing)
        with pytest.raises(OSError):
            f.commit()
        monkeypatch.setattr(os, "pwrite", real)
        if phase == "growing":  # cut back: as it was, and nothing more reaches the disk from this file
            assert path.read_bytes() == want and not journal_of(path).exists()
            f.close(commit=False)
            f = JournaledFile(path, create=False)
        else:  # overwrites torn: the journal is complete; the next open replays it
            assert journal_of(path).exists() and path.read_bytes() != after
            f.close(commit=False)
            assert recover_journal(path) and path.read_bytes() == after and not journal_of(path).exists()
            want = after
    # a torn journal is dropped: the file was not touched yet
    journal_of(path).write_bytes(b"hexcut-journal-1" + b"\0" * 40)
    assert not recover_journal(path) and path.read_bytes() == want and not journal_of(path).exists()
