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
    return subprocess.run([sys.executable, "-m", "pipeline", *args, "--no-progress"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)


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


def test_a_bug_is_one_line_exit_3_with_its_traceback_in_a_log_file(tmp_path, capsys, monkeypatch):
    from pipeline import api
    from pipeline.cli import main

    def broken(*args, **kwargs):
        return 1 / 0

    monkeypatch.setattr(api, "preprocess_stage", broken)
    assert main(["run", str(ROOT / "workflows" / "scenes" / "tiny.yaml"), "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hexcut: internal error (a bug, please report it): ZeroDivisionError")
    log = Path(err[0].rsplit("traceback in ", 1)[1])
    assert "ZeroDivisionError" in log.read_text() and "Traceback" in log.read_text()
    log.unlink()
