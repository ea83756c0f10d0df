"""Runs that stop however they stop (kill -9, SIGTERM, Ctrl-C) keep their last checkpoint, and --resume
continues them to the very result an uninterrupted run gives; a run folder has one writer at a time."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCENE = """name: crash
volume: {phantom: block, size: [6, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials: {1: {name: rubber, E: 1.0e6, nu: 0.3, density: 1000.0}}
boundary: {fixed: [{face: xmin}]}
loads: {gravity: {acceleration: [0, 0, -9.81]}}
solver: {dt: 0.005, steps: 240, rayleigh: {alpha: 1.0, beta: 0.001}, device: cpu}
output: {every: 3, png: false, vtu: false}
"""


def _cli(*args, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT), WARP_CACHE_PATH=str(ROOT / ".warp-cache"))
    return subprocess.Popen([sys.executable, "-m", "pipeline", *args, "--no-progress"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _run(*args, timeout=240):
    p = _cli(*args)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def _uninterrupted(d: Path, text: str):
    scene = d / "crash.yaml"
    scene.write_text(text)
    code, out, err = _run("run", str(scene), "--out", str(d / "ref"))
    assert code == 0, err
    return scene, d / "ref" / "results.h5"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run."""
    return _uninterrupted(tmp_path_factory.mktemp("crash"), SCENE)


def _same(a: Path, b: Path) -> None:
    with h5py.File(a) as f, h5py.File(b) as g:
        assert list(f["fields/step"][()]) == list(g["fields/step"][()])
        assert np.array_equal(f["fields/displacement"][()], g["fields/displacement"][()])
        for k in ("step", "time", "cg_iterations", "kinetic_energy", "elastic_energy", "external_work"):
            assert np.array_equal(f["series"][k][()], g["series"][k][()]), k


def _start_and_kill(scene, out: Path, sig, delay: float):
    """Start `hexcut run`, wait until it is stepping (the partial file exists), then send ``sig``."""
    p = _cli("run", str(scene), "--out", str(out))
    partial = out / "results.h5.partial"
    t0 = time.monotonic()
    while not partial.exists() and p.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.01)
    time.sleep(delay)
    if p.poll() is None:
        p.send_signal(sig)
    p.communicate(timeout=120)
    return p.returncode


@pytest.mark.parametrize("trial", range(5))
def test_kill_9_at_a_random_moment_then_resume_gives_the_uninterrupted_result(reference, tmp_path, trial):
    scene, ref = reference
    delay = np.random.default_rng(trial).uniform(0.0, 1.5)  # seeded: the same moments every run
    out = tmp_path / "run"
    code = _start_and_kill(scene, out, signal.SIGKILL, delay)
    if code == 0:  # it finished before the kill: nothing to resume
        _same(ref, out / "results.h5")
        return
    assert code == -signal.SIGKILL
    assert (out / "results.h5.partial").is_file() and not (out / "results.h5").exists()
    code, outs, err = _run("run", str(scene), "--out", str(out), "--resume")
    assert code == 0, err
    assert "taking over" in outs + err  # the dead run's lock
    _same(ref, out / "results.h5")
    assert not (out / "results.h5.partial").exists() and not (out / "results.checkpoint.h5").exists()
    assert not list(out.glob(".*.tmp-*")) and not (out / ".hexcut.lock").exists()


def test_sigterm_exits_143_and_keeps_a_resumable_partial(reference, tmp_path):
    scene, ref = reference
    out = tmp_path / "run"
    code = _start_and_kill(scene, out, signal.SIGTERM, 0.3)
    assert code == 143
    assert (out / "results.h5.partial").is_file()
    code, _, err = _run("run", str(scene), "--out", str(out), "--resume")
    assert code == 0, err
    _same(ref, out / "results.h5")


def test_a_plain_rerun_over_a_partial_asks_for_resume_or_force(reference, tmp_path):
    scene, ref = reference
    out = tmp_path / "run"
    assert _start_and_kill(scene, out, signal.SIGKILL, 0.2) == -signal.SIGKILL
    code, _, err = _run("run", str(scene), "--out", str(out))
    assert code == 2 and "an unfinished run is here: continue it with --resume, or start over with --force" in err
    assert (out / "results.h5.partial").is_file()  # not deleted
    code, outs, err = _run("run", str(scene), "--out", str(out), "--force")
    assert code == 0 and "discarding the unfinished run" in outs, err
    _same(ref, out / "results.h5")


def test_a_run_folder_has_one_writer_and_a_dead_writers_lock_is_taken_over(reference, tmp_path):
    scene, _ = reference
    out = tmp_path / "run"
    out.mkdir()
    (out / ".hexcut.lock").write_text(f"{os.getpid()}\n")  # a live process holds it
    code, _, err = _run("run", str(scene), "--out", str(out))
    assert code == 2 and f"is being written by hexcut process {os.getpid()}" in err
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (out / ".hexcut.lock").write_text(dead.stdout)
    (out / f".results.h5.tmp-{dead.stdout.strip()}").write_text("left by a killed run")
    code, outs, err = _run("run", str(scene), "--out", str(out))
    assert code == 0, err
    assert "taking over" in outs + err and "removed 1 temporary file" in outs + err
    assert not (out / ".hexcut.lock").exists()


def test_a_resumed_hybrid_run_is_the_uninterrupted_one(tmp_path, monkeypatch):
    """The coupling's interface memory travels in the checkpoint (landed: CG iterations differed from the
    resumed step on, the memory being learnt again)."""
    from pipeline.cli import main
    from conftest import interrupt_simulation_at
    from test_hybrid import _two_beams_scene

    scene = _two_beams_scene(tmp_path / "hyb.yaml", "steps: 8, coupling: hybrid, corotational: false, "
                             "precision: float64, coupling_iterations: 1",
                             loads="{traction: [{face: xmax, value: [0, 0, -1.0e3]}]}")
    scene.write_text(scene.read_text().replace("output: {every: 1", "output: {every: 2"))
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0
    restore = interrupt_simulation_at(monkeypatch, 4)  # Ctrl-C after step 4
    assert main(["run", str(scene), "--out", str(cut), "--no-progress"]) == 130
    restore()
    assert main(["run", str(scene), "--out", str(cut), "--no-progress", "--resume"]) == 0
    _same(full / "results.h5", cut / "results.h5")
    with h5py.File(full / "results.h5") as f, h5py.File(cut / "results.h5") as g:
        for k in ("coupling_iterations", "coupling_residual"):
            assert np.array_equal(f["series"][k][()], g["series"][k][()]), k
        assert np.array_equal(f["fields/efg_correction"][()], g["fields/efg_correction"][()])


def test_a_partial_of_an_earlier_version_resumes_with_its_missing_series_columns_at_their_defaults(tmp_path,
                                                                                                    monkeypatch):
    """A results.h5.partial written before a /series column existed (here two: coupling_reached, refinements) resumes:
    each column is made with StepStats' default for the steps already taken, and the resumed steps write theirs as
    the uninterrupted run does."""
    from pipeline.cli import main
    from conftest import interrupt_simulation_at
    from test_hybrid import _two_beams_scene

    scene = _two_beams_scene(tmp_path / "old.yaml", "steps: 6, corotational: false, precision: float64",
                             loads="{traction: [{face: xmax, value: [0, 0, -1.0e3]}]}")
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0
    restore = interrupt_simulation_at(monkeypatch, 3)  # Ctrl-C after step 3
    assert main(["run", str(scene), "--out", str(cut), "--no-progress"]) == 130
    restore()
    with h5py.File(cut / "results.h5.partial", "r+") as f:
        taken = f["series/step"].shape[0]
        for name in ("coupling_reached", "refinements"):
            del f["series"][name]
    assert main(["run", str(scene), "--out", str(cut), "--no-progress", "--resume"]) == 0
    with h5py.File(full / "results.h5") as f, h5py.File(cut / "results.h5") as g:
        assert g["series/coupling_reached"].dtype == bool and g["series/coupling_reached"][()].all()
        refinements = g["series/refinements"][()]
        assert refinements.dtype == np.int32 and refinements.shape == f["series/refinements"].shape
        assert taken == 3 and f["series/refinements"][()].all()  # steps 1-3 before the stop; each one solve or more
        assert not refinements[:3].any() and np.array_equal(refinements[3:], f["series/refinements"][3:])
        assert np.array_equal(f["series/step"][()], g["series/step"][()])


def test_checkpoint_every_checkpoints_between_outputs(tmp_path, monkeypatch):
    """output.every 4 with checkpoint_every 1: a run stopped at step 6 resumes from step 6, not 4."""
    from pipeline.cli import main
    from conftest import interrupt_simulation_at

    scene = tmp_path / "ck.yaml"
    scene.write_text(SCENE.replace("steps: 240", "steps: 10").replace("every: 3,", "every: 4, checkpoint_every: 1,"))
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0
    restore = interrupt_simulation_at(monkeypatch, 6)  # Ctrl-C after step 6
    assert main(["run", str(scene), "--out", str(cut), "--no-progress"]) == 130
    with h5py.File(cut / "results.checkpoint.h5") as f:
        assert int(f["checkpoint"].attrs["step"]) == 6
    restore()
    assert main(["run", str(scene), "--out", str(cut), "--no-progress", "--resume"]) == 0
    _same(full / "results.h5", cut / "results.h5")


def test_a_stop_whose_exception_a_library_swallowed_is_raised_again_at_the_next_step():
    # h5py calls hexcut's journaled file from inside HDF5 and drops what the callback raises: a SIGTERM landing
    # there used to be lost, and the run ended "finished" with exit 0 (seen once in CI: test above, exit 0)
    from pipeline import stop

    handlers = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    try:
        stop.install()
        stop.raise_if_requested()  # nothing asked yet
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)
        except stop.Terminated:
            pass  # what the library's callback wrapper does with it
        with pytest.raises(stop.Terminated):
            stop.raise_if_requested()
    finally:
        signal.signal(signal.SIGTERM, handlers[0])
        signal.signal(signal.SIGINT, handlers[1])


CUT_SCENE = """name: crash_cut
volume: {phantom: block, size: [8, 3, 3], spacing: [0.01, 0.01, 0.01]}
materials: {1: {name: rubber, E: 1.0e6, nu: 0.3, density: 1000.0}}
boundary: {fixed: [{face: xmin}]}
loads: {gravity: {acceleration: [0, 0, -9.81]}}
blades:
  - {name: guillotine, edge: [[0, -0.01, 0], [0, 0.03, 0]],
     keyframes: [{time: 0.0, position: [0.035, 0.0, 0.03]}, {time: 0.4, position: [0.035, 0.0, -0.02]}]}
solver: {dt: 0.005, steps: 120, rayleigh: {alpha: 1.0, beta: 0.001}, device: cpu}
output: {every: 3, png: false, vtu: false}
"""


def _same_topologies(a: Path, b: Path) -> None:
    _same(a, b)
    with h5py.File(a) as f, h5py.File(b) as g:
        assert sorted(f["topologies"]) == sorted(g["topologies"]) and len(f["topologies"]) >= 2
        for k in f["topologies"]:
            for name in ("hexes", "origin", "fields/step", "fields/displacement", "fields/velocity"):
                assert np.array_equal(f["topologies"][k][name][()], g["topologies"][k][name][()]), (k, name)
        for name in ("step", "faces_cut", "nodes_cloned"):
            assert np.array_equal(f["topology_events"][name][()], g["topology_events"][name][()]), name


@pytest.fixture(scope="module")
def cut_reference(tmp_path_factory):
    """The uninterrupted cutting run: the blade passes the bar over 80 steps, a cut every few."""
    return _uninterrupted(tmp_path_factory.mktemp("crash_cut"), CUT_SCENE)


@pytest.mark.parametrize("trial", range(3))
def test_a_cutting_run_killed_at_a_random_moment_resumes_to_the_uninterrupted_result(cut_reference, tmp_path,
                                                                                       trial):
    scene, ref = cut_reference
    delay = np.random.default_rng(100 + trial).uniform(0.0, 2.0)
    out = tmp_path / "run"
    code = _start_and_kill(scene, out, signal.SIGKILL, delay)
    if code == 0:
        _same_topologies(ref, out / "results.h5")
        return
    assert code == -signal.SIGKILL
    code, outs, err = _run("run", str(scene), "--out", str(out), "--resume")
    assert code == 0, err
    _same_topologies(ref, out / "results.h5")


def test_a_signal_whose_handler_runs_inside_an_hdf5_write_waits_until_the_write_is_done():
    # CI once sent SIGTERM just before a checkpoint's write: the signal reached the process before the mask, its
    # Python handler ran inside HDF5's flush callback, HDF5 made it "driver write request failed", exit 3
    from simulate.results import signals_deferred

    class Stop(Exception):
        pass

    seen = []

    def handler(signum, frame):
        seen.append("handler")
        raise Stop

    old = signal.signal(signal.SIGTERM, handler)
    try:
        with pytest.raises(Stop):
            with signals_deferred():
                # what Python does with a signal that tripped just before the mask: the current handler, here
                signal.getsignal(signal.SIGTERM)(signal.SIGTERM, None)
                seen.append("block done")
        assert seen == ["block done", "handler"]
        seen.clear()
        with pytest.raises(Stop):
            with signals_deferred():
                # sent inside, to this thread: it waits behind the mask (a signal sent to the process could be
                # taken by another thread of the test process, whose handler would note it a moment later)
                signal.pthread_kill(threading.main_thread().ident, signal.SIGTERM)
                seen.append("block done")
        assert seen == ["block done", "handler"]
    finally:
        signal.signal(signal.SIGTERM, old)
