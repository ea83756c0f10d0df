"""The environment failing under a run (a full disk, a read-only folder) is one line and exit 1, with the
last checkpoint kept; a bug is one line and exit 3, its traceback in a log file."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _mount_tmpfs(where: Path, options: str):
    where.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()})")
    return where


@pytest.fixture
def small_disk(tmp_path):
    d = _mount_tmpfs(tmp_path / "small", "size=2m")
    yield d
    subprocess.run(["umount", "-l", str(d)], capture_output=True)


@pytest.fixture
def read_only_disk(tmp_path):
    d = _mount_tmpfs(tmp_path / "ro", "size=1m,ro")
    yield d
    subprocess.run(["umount", "-l", str(d)], capture_output=True)


def _hexcut(*args):
    env = dict(os.environ, PYTHONPATH=str(ROOT), WARP_CACHE_PATH=str(ROOT / ".warp-cache"))
    progress = ["--no-progress"] if args[0] in ("simulate", "run") else []  # the other stages have no bar
    return subprocess.run(
        [sys.executable, "-m", "pipeline", *args, *progress],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_a_full_disk_during_simulate_is_one_line_and_the_run_resumes_elsewhere(small_disk, tmp_path):
    scene = ROOT / "workflows" / "scenes" / "steak.yaml"  # 7,040 elements: results outgrow 2 MB
    out = small_disk / "run"
    r = _hexcut("run", str(scene), "--out", str(out))
    assert r.returncode == 1, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("hexcut: I/O error: ") and "No space left on device (errno 28)" in last
    assert "Traceback" not in r.stderr
    assert (out / "results.h5.partial").is_file() and not list(out.glob(".*.tmp-*"))
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)  # the user frees space (here: moves the folder) and continues
    r = _hexcut("run", str(scene), "--out", str(moved), "--resume")
    assert r.returncode == 0, r.stderr
    assert (moved / "results.h5").is_file() and (moved / "report.json").is_file()


def test_a_read_only_run_folder_is_one_line(read_only_disk):
    r = _hexcut("run", str(ROOT / "workflows" / "scenes" / "tiny.yaml"), "--out", str(read_only_disk / "run"))
    assert r.returncode == 1
    assert r.stderr.strip().splitlines()[-1].startswith("hexcut: I/O error: ")
    assert "Read-only file system (errno 30)" in r.stderr and "Traceback" not in r.stderr


def _fill(disk: Path, leave: int) -> Path:
    """Fill a tmpfs but ``leave`` bytes (real pages: tmpfs holds what is written)."""
    st = os.statvfs(disk)
    filler = disk / "filler"
    filler.write_bytes(b"\0" * max(0, st.f_bavail * st.f_frsize - leave))
    return filler


def _one_io_line(stderr: str, run: Path, names) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hexcut: I/O error: "), stderr
    assert "No space left on device (errno 28)" in lines[0] and "Traceback" not in stderr
    where = lines[0][len("hexcut: I/O error: ") :].split(": No space")[0]
    assert where in [str(run / n) for n in names], where  # the file the disk refused, by its final name
    return where


@pytest.mark.parametrize("leave", [0, 4096, 12288])
def test_a_full_disk_during_preprocess_is_one_line_and_leaves_no_half_stage(small_disk, leave):
    """Depending on the room left the lock, preprocess.json or volume.h5 is refused; either way nothing says
    the stage is done (before: 'I/O error: ?' for the first two, a segfault after volume.h5's close failed,
    with preprocess.json left describing a volume.h5 that was never written, or an empty lock left behind)."""
    run = small_disk / "run"
    run.mkdir()
    filler = _fill(small_disk, leave)
    scene = ROOT / "workflows" / "scenes" / "tiny.yaml"
    r = _hexcut("preprocess", str(scene), "--out", str(run))
    assert r.returncode == 1, r.stderr
    _one_io_line(r.stderr, run, (".hexcut.lock", "preprocess.json", "volume.h5"))
    assert sorted(p.name for p in run.iterdir()) == []  # no volume.h5, no provenance of one, no lock, no temporary
    filler.unlink()
    r = _hexcut("preprocess", str(scene), "--out", str(run))
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in run.iterdir()) == ["preprocess.json", "volume.h5"]


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A run folder of the tiny scene up to results.h5 (on the ordinary disk)."""
    run = tmp_path_factory.mktemp("simulated") / "run"
    for stage in ("preprocess", "mesh", "simulate"):
        r = _hexcut(stage, str(ROOT / "workflows" / "scenes" / "tiny.yaml"), "--out", str(run))
        assert r.returncode == 0, r.stderr
    return run


@pytest.mark.parametrize("leave", [8192, 98304])
def test_a_full_disk_during_post_is_one_line_and_leaves_no_report(small_disk, simulated, leave):
    """A VTU (little room) or a PNG (more) is refused: exit 1, the file named (before: 'I/O error: ?'), no
    report.json, no post folder half made."""
    run = small_disk / "run"
    shutil.copytree(simulated, run)
    filler = _fill(small_disk, leave)
    scene = ROOT / "workflows" / "scenes" / "tiny.yaml"
    r = _hexcut("post", str(scene), "--out", str(run))
    assert r.returncode == 1, r.stderr
    names = [f"post/step_{s:05d}.vtu" for s in (0, 2, 4)] + [
        "post/results.pvd",
        "post/von_mises.png",
        "post/energy.png",
        "report.json",
        "post",
    ]
    _one_io_line(r.stderr, run, names)
    assert sorted(p.name for p in run.iterdir()) == ["model.h5", "preprocess.json", "results.h5", "volume.h5"]
    filler.unlink()
    r = _hexcut("post", str(scene), "--out", str(run))
    assert r.returncode == 0, r.stderr
    assert (run / "report.json").is_file() and (run / "post" / "von_mises.png").is_file()


def test_a_bug_is_one_line_exit_3_with_its_traceback_in_a_log_file(tmp_path, capsys, monkeypatch):
    from pipeline import api
    from pipeline.cli import main

    def broken(*args, **kwargs):
        return 1 / 0

    monkeypatch.setattr(api, "preprocess_stage", broken)
    assert (
        main(["run", str(ROOT / "workflows" / "scenes" / "tiny.yaml"), "--out", str(tmp_path / "o"), "--no-progress"])
        == 3
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hexcut: internal error (a bug, please report it): ZeroDivisionError")
    log = Path(err[0].rsplit("traceback in ", 1)[1])
    assert "ZeroDivisionError" in log.read_text() and "Traceback" in log.read_text()
    log.unlink()
