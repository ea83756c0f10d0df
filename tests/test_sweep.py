"""Parameter sweeps (issue 15): sweep files load or fail with one line naming the file and the key; expansion is the
full product with stable, readable case ids; `make -j2 sweep` and Snakemake's local executor run the same cases to
the same results; re-running does nothing, a deleted case alone runs again; a sweep killed mid-way loses no finished
case and leaves none that looks finished but is not; a failing case is recorded while the others finish.

The runs use a 4-step tiny cantilever (workflows/scenes/tiny.yaml without PNGs), two cases at a time."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from pipeline import sweep as sweeps
from pipeline.cli import EXIT_INPUT, main
from pipeline.scene import load_scene

ROOT = Path(__file__).resolve().parents[1]
STEAK_STUDY = ROOT / "workflows" / "sweeps" / "steak_study.yaml"
SAFE_ID = re.compile(r"^[A-Za-z0-9_+][A-Za-z0-9._+-]*$")

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp-cache"))
    return env


def _tiny_base(folder: Path, **solver) -> Path:
    """workflows/scenes/tiny.yaml without PNGs (the slowest part of its post stage), as ``folder/base.yaml``."""
    raw = yaml.safe_load((ROOT / "workflows" / "scenes" / "tiny.yaml").read_text())
    raw["output"]["png"] = False
    raw.setdefault("mesh", {"coarsen": 1})  # a key path's sections must be in the base scene
    raw["solver"].update(solver)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "base.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    return folder / "base.yaml"


def _sweep_file(folder: Path, text: str, name: str = "sweep.yaml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)
    return folder / name


STUDY = """\
name: tiny_study
base: base.yaml
parameters:
  materials.1.E: [1e5, 1e6]
  mesh.coarsen: [1, 2]
reference: {materials.1.E: 1e6, mesh.coarsen: 1}
report: {result: max_displacement_m, against: materials.1.E}
"""


def _make(*args, timeout=600) -> subprocess.CompletedProcess:
    # -o: the venv stamp is never remade from a test; PY: this interpreter
    return subprocess.run(["make", "--no-print-directory", "-o", ".venv/.installed", f"PY={sys.executable}", *args],
                          cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout)


def _snakemake(sweep_file: Path, out: Path, *args, timeout=600) -> subprocess.CompletedProcess:
    # run from the sweep's parent folder: Snakemake writes its log folder (.snakemake/log) where it starts
    return subprocess.run([sys.executable, "-m", "snakemake", "--cores", "2", "-s", str(ROOT / "workflows" /
                           "Snakefile"), "--config", f"sweep={sweep_file}", f"out={out}", *args],
                          cwd=out.parent, env=_env(), capture_output=True, text=True, timeout=timeout)


def _displacement(case_dir: Path) -> np.ndarray:
    """The stored displacements (float32) in float64, as the sweep report takes their norms."""
    with h5py.File(case_dir / "results.h5", "r") as f:
        return f["fields/displacement"][()].astype(np.float64)


def _mtimes(folder: Path) -> dict:
    return {p.relative_to(folder): p.stat().st_mtime_ns for p in folder.rglob("*")
            if p.is_file() and ".snakemake" not in p.parts}


def _case_ids(out: Path) -> list[str]:
    return list(json.loads((out / "manifest.json").read_text())["cases"])


# ---------------------------------------------------------------------------------------------- loading
def test_expansion_is_the_full_product_with_stable_readable_ids(tmp_path):
    _tiny_base(tmp_path)
    path = _sweep_file(tmp_path, """\
base: base.yaml
parameters:
  materials.1.E: [1e5, 1e6, 1.0e7]
  solver.tolerance: {range: [1e-6, 1e-4], num: 3, scale: log}
  solver.steps: {start: 2, stop: 6, step: 2}
  solver.dt: {start: 0.01, stop: 0.02, num: 2}
""")
    s = sweeps.load_sweep(path)
    assert s.name == "sweep" and len(s.cases) == 3 * 3 * 3 * 2
    assert [p.values for p in s.parameters] == [(1e5, 1e6, 1e7), (1e-6, 1e-5, 1e-4), (2, 4, 6), (0.01, 0.02)]
    assert all(isinstance(v, int) for v in s.parameters[2].values)  # an integer key gets integers
    combos = [tuple(v for _, v in c.values) for c in s.cases]
    assert len(set(combos)) == len(combos)  # every combination once
    assert combos[0] == (1e5, 1e-6, 2, 0.01) and combos[1] == (1e5, 1e-6, 2, 0.02)  # the last varies fastest
    assert combos[-1] == (1e7, 1e-4, 6, 0.02)
    ids = [c.id for c in s.cases]
    assert len(set(ids)) == len(ids) and all(SAFE_ID.match(i) and len(i) <= sweeps.MAX_ID_CHARS for i in ids)
    assert ids[0] == "E1e5-tolerance1e-6-steps2-dt0.01"
    assert [c.index for c in s.cases] == list(range(len(ids)))
    assert [c.id for c in sweeps.load_sweep(path).cases] == ids  # re-planned: the same ids
    # a value added to a parameter leaves the ids of the cases there were
    path.write_text(path.read_text().replace("[1e5, 1e6, 1.0e7]", "[1e5, 3e5, 1e6, 1.0e7]"))
    grown = [c.id for c in sweeps.load_sweep(path).cases]
    assert set(ids) < set(grown) and len(grown) == 4 * 3 * 3 * 2


def test_steak_study_plans_twelve_valid_cases_and_replanning_writes_nothing(tmp_path):
    s = sweeps.load_sweep(STEAK_STUDY)
    assert s.name == "steak_study" and len(s.cases) == 12
    out = tmp_path / "steak_study"
    assert main(["sweep", "plan", str(STEAK_STUDY), "--out", str(out)]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert list(manifest["cases"]) == [c.id for c in s.cases]
    assert manifest["reference"] == "E3e7-max_level0-tolerance1e-6"
    seen = set()
    for entry in manifest["cases"].values():
        scene = load_scene(out / entry["scene"])
        p = entry["parameters"]
        assert scene.materials[1].name == "muscle" and scene.materials[1].E == p["materials.2.E"]
        assert scene.mesh.max_level == p["mesh.max_level"] and scene.solver.tolerance == p["solver.tolerance"]
        assert scene.materials[0].E == 9.0e8 and scene.solver.steps == 40  # the rest is the base scene's
        seen.add((p["materials.2.E"], p["mesh.max_level"], p["solver.tolerance"]))
    assert seen == {(e, lv, t) for e in (1e7, 3e7, 1e8) for lv in (0, 2) for t in (1e-6, 1e-4)}
    before = _mtimes(out)
    time.sleep(0.02)
    again = sweeps.plan(sweeps.load_sweep(STEAK_STUDY), out)
    assert again.written == () and _mtimes(out) == before


def test_relative_paths_and_globs_resolve_from_the_case_folder(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    for name in ("a", "b"):
        np.save(data / f"{name}.npy", np.ones((4, 2, 2), np.int32))
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "base.yaml").write_text("""\
volume: {path: ../data/a.npy, spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: m, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed: [{face: xmin}]
solver: {dt: 0.01, steps: 2, device: cpu}
""")
    path = _sweep_file(tmp_path / "sweeps", "base: ../scenes/base.yaml\nparameters:\n"
                       "  volume.path: {glob: '../data/*.npy'}\n  materials.1.E: [1e6]\n")
    out = tmp_path / "elsewhere" / "deep"
    plan = sweeps.plan(sweeps.load_sweep(path), out)
    assert _case_ids(out) == ["patha-E1e6", "pathb-E1e6"] and len(plan.written) == 4  # 2 scenes, manifest, cases.mk
    for case_id, name in zip(_case_ids(out), ("a", "b"), strict=True):
        scene_file = out / case_id / "scene.yaml"
        assert not Path(yaml.safe_load(scene_file.read_text())["volume"]["path"]).is_absolute()
        assert load_scene(scene_file).volume.path.resolve() == (data / f"{name}.npy").resolve()


def _bad(tmp: Path, text: str) -> Path:
    _tiny_base(tmp)
    return _sweep_file(tmp, text)


GOOD = "base: base.yaml\nparameters:\n  materials.1.E: [1e5, 1e6]\n"
BAD = {
    # id: (sweep file text, the key the error names, a piece of its message)
    "unknown key": (GOOD + "paramters: {}\n", "paramters", "unknown key"),
    "no base": ("parameters:\n  materials.1.E: [1e5]\n", "base", "base scene"),
    "missing base": (GOOD.replace("base.yaml", "nothere.yaml"), "base", "not found"),
    "no parameters": ("base: base.yaml\nparameters: {}\n", "parameters", "at least one"),
    "empty list": ("base: base.yaml\nparameters:\n  materials.1.E: []\n", "parameters.materials.1.E", "empty"),
    "not in the base": ("base: base.yaml\nparameters:\n  materials.9.E: [1e5]\n", "parameters.materials.9.E",
                        "materials.9 is not in the base scene"),
    "through a value": ("base: base.yaml\nparameters:\n  solver.dt.x: [1]\n", "parameters.solver.dt.x",
                        "not a section"),
    "a scalar": ("base: base.yaml\nparameters:\n  materials.1.E: 1e5\n", "parameters.materials.1.E",
                 "must be a list"),
    "twice": ("base: base.yaml\nparameters:\n  materials.1.E: [1e5, 1.0e5]\n", "parameters.materials.1.E",
              "given twice"),
    "log range at 0": ("base: base.yaml\nparameters:\n  solver.tolerance: {range: [0, 1e-4], num: 3, scale: log}\n",
                       "parameters.solver.tolerance.range", "positive"),
    "range without num": ("base: base.yaml\nparameters:\n  solver.tolerance: {range: [1e-6, 1e-4]}\n",
                          "parameters.solver.tolerance.num", "missing"),
    "step the wrong way": ("base: base.yaml\nparameters:\n  solver.steps: {start: 6, stop: 2, step: 2}\n",
                           "parameters.solver.steps.step", "never gets"),
    "step and num": ("base: base.yaml\nparameters:\n  solver.steps: {start: 2, stop: 6, step: 2, num: 3}\n",
                     "parameters.solver.steps", "not both"),
    "scale": ("base: base.yaml\nparameters:\n  solver.dt: {range: [0.01, 0.02], num: 2, scale: cubic}\n",
              "parameters.solver.dt.scale", "linear or log"),
    "glob of nothing": ("base: base.yaml\nparameters:\n  volume.path: {glob: 'data/*.nii.gz'}\n",
                        "parameters.volume.path", "matches no file"),
    "a value the scene refuses": ("base: base.yaml\nparameters:\n  solver.max_iterations: [10, 0]\n",
                                  "case max_iterations0: solver.max_iterations", ">= 1"),
    "a misspelt key": ("base: base.yaml\nparameters:\n  solver.tolerence: [1e-6]\n",
                       "case tolerence1e-6: solver.tolerence", "did you mean 'tolerance'"),
    "overlap": ("base: base.yaml\nparameters:\n  solver: [{dt: 0.01}]\n  solver.dt: [0.01]\n", "parameters.solver.dt",
                "overlaps"),
    "reference of no case": (GOOD + "reference: {materials.1.E: 3e5}\n", "reference", "matches 0 cases"),
    "reference id": (GOOD + "reference: E7\n", "reference", "no case 'E7'"),
    "plot of no parameter": (GOOD + "report: {against: solver.dt}\n", "report.against", "not a parameter"),
    "plot of no result": (GOOD + "report: {result: colour}\n", "report.result", "must be one of"),
    "bad name": ("name: a b\n" + GOOD, "name", "plain name"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_sweep_file_is_one_line_naming_file_and_key(tmp_path, capsys, case):
    text, key, piece = BAD[case]
    path = _bad(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", "plan", str(path), "--out", str(out)]) == EXIT_INPUT
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert err.startswith(f"hexcut: error: {path}: {key}: "), err
    assert piece in err, err
    assert not out.exists()  # nothing planned


# ------------------------------------------------------------------------------------------------ runs
@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("study")
    _tiny_base(folder)
    return _sweep_file(folder, STUDY)


@pytest.fixture(scope="module")
def make_run(study):
    out = study.parent / "make"
    run = _make("-j2", "sweep", f"SWEEP={study}", f"SWEEP_OUT={out}")
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return out


@pytest.fixture(scope="module")
def snakemake_run(study):
    out = study.parent / "snakemake"
    run = _snakemake(study, out)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "gpu=1" in run.stdout + run.stderr  # each job holds one GPU of the resources
    return out


def test_make_and_snakemake_give_the_same_results_per_case(make_run, snakemake_run):
    ids = _case_ids(make_run)
    assert ids == _case_ids(snakemake_run) and len(ids) == 4
    for case_id in ids:
        a, b = _displacement(make_run / case_id), _displacement(snakemake_run / case_id)
        assert a.shape[0] == 3 and np.abs(a[-1]).max() > 0  # 4 steps, every 2nd output, and it moved
        assert np.array_equal(a, b), case_id
    for out in (make_run, snakemake_run):  # each wrote the report when its cases were done
        rows = (out / "report.csv").read_text().splitlines()
        assert len(rows) == 5 and all(",ok," in r for r in rows[1:])


def test_report_tabulates_every_case_against_the_reference(make_run, study, capsys):
    assert main(["sweep", "report", str(study), "--out", str(make_run)]) == 0
    import csv

    rows = {r["case"]: r for r in csv.DictReader((make_run / "report.csv").open())}
    assert set(rows) == {"E1e5-coarsen1", "E1e5-coarsen2", "E1e6-coarsen1", "E1e6-coarsen2"}
    for r in rows.values():
        assert r["status"] == "ok" and float(r["max_von_mises_pa.rubber"]) == float(r["max_von_mises_pa"]) > 0
        assert float(r["steps_per_s"]) > 0 and int(r["cg_iterations"]) > 0 and int(r["steps"]) == 4
    assert float(rows["E1e6-coarsen1"]["error_vs_reference"]) == 0.0  # the reference itself
    # ten times softer: the displacement differs by most of itself; another mesh cannot be compared
    assert float(rows["E1e5-coarsen1"]["error_vs_reference"]) > 1.0
    assert rows["E1e5-coarsen2"]["error_vs_reference"] == rows["E1e6-coarsen2"]["error_vs_reference"] == "n/a"
    u_soft = _displacement(make_run / "E1e5-coarsen1")[-1]
    u_ref = _displacement(make_run / "E1e6-coarsen1")[-1]
    expected = np.linalg.norm(u_soft - u_ref) / np.linalg.norm(u_ref)
    assert float(rows["E1e5-coarsen1"]["error_vs_reference"]) == pytest.approx(expected, rel=1e-12)
    assert float(rows["E1e5-coarsen1"]["max_displacement_m"]) > 5 * float(rows["E1e6-coarsen1"]["max_displacement_m"])
    md = (make_run / "report.md").read_text()
    assert "| case | status | materials.1.E | mesh.coarsen |" in md and md.count("| E1e") == 4
    png = make_run / "report_max_displacement_m_vs_E.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f"]({png.name})" in md
    assert main(["sweep", "report", str(study), "--out", str(make_run), "--against", "solver.dt"]) == EXIT_INPUT


def _cases_mk(out: Path) -> str:
    return f"SWEEP_CASES_MK={out / 'cases.mk'}"


def test_make_reruns_nothing_then_only_the_deleted_case(make_run, study):
    ids = _case_ids(make_run)
    assert _make("-q", "sweep-cases", _cases_mk(make_run)).returncode == 0  # make itself: all up to date
    before = _mtimes(make_run)
    again = _make("-j2", "sweep", f"SWEEP={study}", f"SWEEP_OUT={make_run}")
    assert again.returncode == 0 and "sweep: case" not in again.stdout
    after = _mtimes(make_run)
    assert {k: v for k, v in after.items() if not k.name.startswith("report")} == \
        {k: v for k, v in before.items() if not k.name.startswith("report")}  # only the sweep report is new
    gone = ids[2]
    u = _displacement(make_run / gone)
    (make_run / gone / "report.json").unlink()
    (make_run / gone / "results.h5").unlink()
    third = _make("-j2", "sweep", f"SWEEP={study}", f"SWEEP_OUT={make_run}")
    assert third.returncode == 0, third.stderr[-2000:]
    assert re.findall(r"sweep: case (\S+):", third.stdout) == [gone]
    assert np.array_equal(_displacement(make_run / gone), u)
    final = _mtimes(make_run)
    for case_id in ids:
        same = final[Path(case_id) / "report.json"] == before[Path(case_id) / "report.json"]
        assert same == (case_id != gone), case_id


def test_snakemake_reruns_nothing_then_only_the_deleted_case(snakemake_run, study):
    ids = _case_ids(snakemake_run)
    before = _mtimes(snakemake_run)
    again = _snakemake(study, snakemake_run)
    assert again.returncode == 0 and "Nothing to be done" in again.stdout + again.stderr
    assert {k: v for k, v in _mtimes(snakemake_run).items() if not k.name.startswith("report")} == \
        {k: v for k, v in before.items() if not k.name.startswith("report")}
    gone = ids[1]
    (snakemake_run / gone / "report.json").unlink()
    (snakemake_run / gone / "results.h5").unlink()
    third = _snakemake(study, snakemake_run)
    assert third.returncode == 0, third.stderr[-2000:]
    assert re.findall(r"sweep: case (\S+):", third.stdout + third.stderr) == [gone]
    final = _mtimes(snakemake_run)
    for case_id in ids:
        same = final[Path(case_id) / "report.json"] == before[Path(case_id) / "report.json"]
        assert same == (case_id != gone), case_id


def _looks_finished_only_when_finished(out: Path) -> list[str]:
    """The cases with a report.json; each must be whole: its results.h5 complete, its report readable."""
    done = []
    for case_id in _case_ids(out):
        case = out / case_id
        if (case / "report.json").exists():
            json.loads((case / "report.json").read_text())
            with h5py.File(case / "results.h5", "r") as f:
                assert bool(f.attrs["complete"]), case_id
            done.append(case_id)
    return done


def test_killed_sweep_loses_no_finished_case_and_finishes_on_rerun(study, make_run, tmp_path):
    out = tmp_path / "killed"
    log = (tmp_path / "make.log").open("w")
    proc = subprocess.Popen(["make", "--no-print-directory", "-o", ".venv/.installed", f"PY={sys.executable}",
                             "-j1", "sweep", f"SWEEP={study}", f"SWEEP_OUT={out}"], cwd=ROOT, env=_env(),
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 300
    while not list(out.glob("*/report.json")):
        assert proc.poll() is None and time.monotonic() < deadline, "the sweep ended before a case finished"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # make, its case wrapper and that one's hexcut run, all at once
    proc.wait()
    log.close()
    finished = _looks_finished_only_when_finished(out)
    assert 1 <= len(finished) < 4
    stamps = {c: (out / c / "report.json").stat().st_mtime_ns for c in finished}
    assert _make("-q", "sweep-cases", _cases_mk(out)).returncode != 0  # make knows work is left
    assert main(["sweep", "report", str(study), "--out", str(out)]) == 0
    status = {r.split(",")[0]: r.split(",")[1] for r in (out / "report.csv").read_text().splitlines()[1:]}
    assert {c for c, s in status.items() if s == "ok"} == set(finished)
    assert set(status.values()) <= {"ok", "not run", "stopped"}
    rerun = _make("-j2", "sweep", f"SWEEP={study}", f"SWEEP_OUT={out}")
    assert rerun.returncode == 0, rerun.stdout[-2000:] + rerun.stderr[-2000:]
    ran = set(re.findall(r"sweep: case (\S+):", rerun.stdout))
    assert ran == set(_case_ids(out)) - set(finished)  # no finished case ran again
    assert {c: (out / c / "report.json").stat().st_mtime_ns for c in finished} == stamps
    for case_id in _case_ids(out):  # and every case is what an uninterrupted sweep gives
        assert np.array_equal(_displacement(out / case_id), _displacement(make_run / case_id)), case_id
    assert _looks_finished_only_when_finished(out) == _case_ids(out)


def test_a_failing_case_is_recorded_while_the_others_finish(tmp_path, capfd):
    _tiny_base(tmp_path)
    path = _sweep_file(tmp_path, "name: failing\nbase: base.yaml\nparameters:\n"
                       "  solver.max_iterations: [1, 10000]\n  materials.1.E: [1e6]\n")
    for engine in ("make", "snakemake"):
        out = tmp_path / engine
        if engine == "make":
            run = _make("-k", "-j2", "sweep", f"SWEEP={path}", f"SWEEP_OUT={out}")
        else:
            run = _snakemake(path, out, "--keep-going")
        assert run.returncode != 0
        bad, good = out / "max_iterations1-E1e6", out / "max_iterations10000-E1e6"
        assert (good / "report.json").is_file() and not (bad / "report.json").exists()
        failed = json.loads((bad / "failed.json").read_text())
        assert failed["exit_code"] == 1 and "did not converge" in failed["error"] and "\n" not in failed["error"]
        import csv

        rows = {r["case"]: r for r in csv.DictReader((out / "report.csv").open())}
        assert rows[bad.name]["status"] == "failed" and rows[bad.name]["exit_code"] == "1"
        assert "solver.max_iterations (1)" in rows[bad.name]["message"]
        assert rows[good.name]["status"] == "ok" and float(rows[good.name]["max_displacement_m"]) > 0
    # the next sweep (hexcut sweep run: make) runs the failed case again, with --resume: its partial is kept; not
    # the finished one
    out = tmp_path / "make"
    good_stamp = (out / "max_iterations10000-E1e6" / "report.json").stat().st_mtime_ns
    capfd.readouterr()
    with pytest.raises(SystemExit) as stopped:
        main(["sweep", "run", str(path), "--out", str(out), "-j", "2", "--keep-going"])
    assert stopped.value.code == 2  # make's status when a target failed
    assert re.findall(r"sweep: case (\S+: .*)", capfd.readouterr().out) == [
        f"max_iterations1-E1e6: hexcut run {out}/max_iterations1-E1e6/scene.yaml --out {out}/max_iterations1-E1e6 "
        "--no-progress --resume"]
    assert (out / "max_iterations10000-E1e6" / "report.json").stat().st_mtime_ns == good_stamp


HYBRID_BASE = """\
name: beams
volume: {phantom: beams, size: [8, 2, 2], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: a, E: 1.0e7, nu: 0.3, density: 1000.0}
  2: {name: b, E: 3.0e5, nu: 0.3, density: 1000.0}
boundary: {fixed: [{face: xmin}]}
loads: {traction: [{face: xmax, value: [0, 0, -1.0e3]}]}
solver: {dt: 0.01, steps: 3, coupling: hybrid, precision: float64, tolerance: 1.0e-10, coupling_iterations: 1,
         coupling_tolerance: 1.0e-9}
output: {every: 1, png: false}
"""


def test_the_report_says_where_a_case_s_coupling_stopped_short(tmp_path):
    """A case whose hybrid coupling stopped above its tolerance converged, to that approximation: its row stays
    ok and says how many steps (the co-rotating beams of tests/test_hybrid.py: 2 of 3 at one iteration a step,
    none at 200)."""
    import csv

    (tmp_path / "base.yaml").write_text(HYBRID_BASE)
    path = _sweep_file(tmp_path, "name: coupling\nbase: base.yaml\nparameters:\n"
                       "  solver.coupling_iterations: [1, 200]\n")
    out = tmp_path / "out"
    run = _make("-j2", "sweep", f"SWEEP={path}", f"SWEEP_OUT={out}")
    assert run.returncode == 0, run.stderr[-2000:]
    rows = {r["solver.coupling_iterations"]: r for r in csv.DictReader((out / "report.csv").open())}
    assert rows["1"]["status"] == rows["200"]["status"] == "ok"
    assert rows["1"]["message"].startswith("2 of 3 steps: the hybrid coupling stopped at solver.coupling_iterations")
    assert rows["200"]["message"] == ""


def test_case_runs_on_the_gpu_of_its_index_round_robin(tmp_path, monkeypatch):
    _tiny_base(tmp_path)
    path = _sweep_file(tmp_path, "base: base.yaml\nparameters:\n  materials.1.E: [1e5, 1e6, 1e7]\n")
    out = tmp_path / "out"
    sweeps.plan(sweeps.load_sweep(path), out)
    seen = []

    class FakeRun:
        def __init__(self, command, env, **_):
            seen.append((command, env.get("CUDA_VISIBLE_DEVICES")))
            self.stderr = iter(["hexcut: error: nothing ran\n"])

        def wait(self):
            return 1

    monkeypatch.setattr(sweeps.subprocess, "Popen", FakeRun)
    for case_id in _case_ids(out):
        assert sweeps.run_case(out / case_id, ("3", "5"), log=lambda *a, **k: None) == 1
        assert json.loads((out / case_id / "failed.json").read_text())["error"] == "hexcut: error: nothing ran"
    assert [gpu for _, gpu in seen] == ["3", "5", "3"]
    assert all("--resume" not in command for command, _ in seen)


def test_make_and_snakemake_hand_each_job_the_gpu_list(study, tmp_path):
    out = tmp_path / "dry"
    dry = _make("-n", "sweep", f"SWEEP={study}", f"SWEEP_OUT={out}", "GPUS=0 1")
    assert dry.returncode == 0 and dry.stdout.count('--gpus "0 1"') == 4, dry.stdout
    dry = _snakemake(study, out, "gpus=0 1", "-n", "-p")
    assert dry.returncode == 0 and (dry.stdout + dry.stderr).count("--gpus '0 1'") == 4, dry.stdout + dry.stderr
    assert not list(out.glob("*/report.json"))  # dry runs ran nothing


def test_slurm_profile_asks_one_gpu_a_job():
    profile = yaml.safe_load((ROOT / "workflows" / "profiles" / "slurm" / "config.yaml").read_text())
    assert profile["executor"] == "slurm"
    snakefile = (ROOT / "workflows" / "Snakefile").read_text()
    assert re.search(r"resources:\s+gpu=1,", snakefile)
