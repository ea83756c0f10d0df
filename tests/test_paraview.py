"""ParaView itself opens the outputs (issue 15): the demo (steak), the octree steak, the hybrid bar and the cut bar,
shortened, through the PVD and both XDMF files, and a steak with ``output.format: vtkhdf`` through its VTKHDF.
ParaView's readers step through every time step (tests/paraview/check_outputs.py, in pvpython, on one Xvfb for
the module when there is no DISPLAY), and what they read must be what results.h5 holds: time steps, points and
cells, every field's components and range. ``hexcut view`` saves a screenshot of each run
(postprocess/paraview/open_run.py), once through xvfb-run as it does without a display.

Skipped when pvpython is not on the PATH (``make test-paraview`` installs Debian's ParaView and sets
HEXCUT_REQUIRE_PARAVIEW=1, which makes a missing pvpython a failure). HEXCUT_PARAVIEW_OUT keeps the runs and the
screenshots there. ``hexcut view`` without pvpython is tested everywhere.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT
from tests.paraview.runs import expected_outputs, run_scene, short_scene

CHECKER = ROOT / "tests" / "paraview" / "check_outputs.py"
PVPYTHON = shutil.which("pvpython")
REQUIRED = os.environ.get("HEXCUT_REQUIRE_PARAVIEW") == "1"
#: scene -> (steps, every): short, but the cut bar reaches its cuts (t = 0.1 .. 0.2 s)
RUNS = {"steak": (10, 5), "steak_octree": (10, 5), "bar": (10, 5), "bar_cut": (25, 5), "bar_cut_fine": (25, 5)}
#: --source -> (the file in post/, the ParaView reader that opens it)
SOURCES = {"pvd": ("results.pvd", "PVDReader"), "xdmf": ("results.xdmf", "Xdmf3ReaderS"),
           "xdmf2": ("results.xdmf2", "XDMFReader")}

needs_paraview = pytest.mark.skipif(
    PVPYTHON is None and not REQUIRED,
    reason="ParaView's pvpython is not on the PATH (make test-paraview installs Debian's ParaView 5.11)")


def test_hexcut_view_without_pvpython_says_so_in_one_line_and_exits_2(tmp_path):
    empty = tmp_path / "bin"  # a PATH with no pvpython (nor anything else)
    empty.mkdir()
    env = dict(os.environ, PATH=str(empty), PYTHONPATH=str(ROOT))
    env.pop("DISPLAY", None)
    proc = subprocess.run([sys.executable, "-m", "pipeline", "view", str(tmp_path), "--png",
                           str(tmp_path / "x.png")], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "pvpython" in lines[0] and "PATH" in lines[0], proc.stderr
    assert not (tmp_path / "x.png").exists()


@pytest.fixture(scope="module")
def display():
    """An X display for ParaView: this one's, else one Xvfb for the module (of 24-bit colour, as ParaView needs;
    one server rather than an xvfb-run per call, whose servers come and go in quick succession)."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    if shutil.which("Xvfb") is None:
        (pytest.fail if REQUIRED else pytest.skip)("no DISPLAY and no Xvfb (Debian: apt-get install xvfb xauth)")
    ready, tell = os.pipe()
    # the pipe stays open while the server runs: Xvfb wrote its number to it again later (-noreset or not) and,
    # with the pipe closed, stopped ("Cannot write display number to fd"), failing every pvpython after it
    server = subprocess.Popen(["Xvfb", "-displayfd", str(tell), "-screen", "0", "1920x1080x24", "-nolisten", "tcp",
                               "-noreset"], pass_fds=(tell,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(tell)
    number = os.read(ready, 16).decode().strip()  # Xvfb writes its display number once it takes clients
    try:
        assert number, "Xvfb did not start"
        yield f":{number}"
    finally:
        server.terminate()
        server.wait(timeout=30)
        os.close(ready)


@pytest.fixture(scope="module")
def paraview_runs(tmp_path_factory, display):
    """The runs, and what ParaView's readers read of each (file -> check_outputs.py's record)."""
    if PVPYTHON is None:
        pytest.fail("HEXCUT_REQUIRE_PARAVIEW=1 but pvpython is not on the PATH")
    from postprocess.paraview import pvpython_command

    keep = os.environ.get("HEXCUT_PARAVIEW_OUT")
    base = Path(keep) if keep else tmp_path_factory.mktemp("paraview")
    base.mkdir(parents=True, exist_ok=True)
    runs = {}
    for name, (steps, every) in RUNS.items():
        runs[name] = run_scene(short_scene(name, base, steps, every), base / name)
    runs["steak_vtkhdf"] = run_scene(short_scene("steak", base, 10, 5, rename="steak_vtkhdf", format="vtkhdf"),
                                     base / "steak_vtkhdf")
    requests = [{"file": str(run / "post" / SOURCES[s][0]), "reader": SOURCES[s][1]}
                for name, run in runs.items() for s in SOURCES if (run / "post" / SOURCES[s][0]).is_file()]
    requests.append({"file": str(runs["steak_vtkhdf"] / "post" / "results.vtkhdf"), "reader": "VTKHDFReader"})
    (base / "requests.json").write_text(json.dumps(requests))
    proc = subprocess.run(pvpython_command(CHECKER, str(base / "requests.json"), str(base / "read.json")),
                          capture_output=True, text=True, timeout=900, env=dict(os.environ, DISPLAY=display))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return base, runs, json.loads((base / "read.json").read_text())


def _compare(read: dict, expected: list[dict], exact_times: bool = True) -> None:
    assert "error" not in read, read
    rtol = 0.0 if exact_times else 1e-6  # VTK's VTKHDF writer keeps times in single precision
    np.testing.assert_allclose(read["times"], [e["time"] for e in expected], rtol=rtol, atol=1e-12)
    for got, want in zip(read["steps"], expected, strict=True):
        where = f"step {want['step']} (t = {want['time']:g} s)"
        assert "error" not in got, f"{where}: {got}"
        assert (got["points"], got["cells"]) == (want["points"], want["cells"]), where
        for kind in ("point_data", "cell_data"):
            missing = set(want[kind]) - set(got[kind])
            assert not missing, f"{where}: {kind} has no {sorted(missing)} (has {sorted(got[kind])})"
            for name, (components, tuples, lo, hi) in want[kind].items():
                g = got[kind][name]
                assert g[:2] == [components, tuples], f"{where}: {name}: {g[:2]} != {[components, tuples]}"
                scale = max(abs(lo), abs(hi), 1e-300)
                np.testing.assert_allclose(g[2:], [lo, hi], rtol=1e-5, atol=1e-6 * scale, err_msg=f"{where}: {name}")


@needs_paraview
@pytest.mark.parametrize("source", SOURCES)
@pytest.mark.parametrize("name", RUNS)
def test_paraview_reads_every_time_step_as_results_h5_has_it(paraview_runs, name, source):
    base, runs, read = paraview_runs
    _compare(read[str(runs[name] / "post" / SOURCES[source][0])], expected_outputs(runs[name]))


@needs_paraview
@pytest.mark.parametrize("name", ["bar_cut", "bar_cut_fine"])
def test_paraview_reads_the_cut_runs_topology_changes(paraview_runs, name):
    """Not only the fields: a cut bar's node count grows at its cuts, in every reader (bar_cut_fine: on the
    quarter-voxel lattice, refined below the voxel when meshing)."""
    base, runs, read = paraview_runs
    counts = {s: [step["points"] for step in read[str(runs[name] / "post" / f)]["steps"]]
              for s, (f, _) in SOURCES.items()}
    assert len({tuple(c) for c in counts.values()}) == 1, counts
    assert counts["pvd"][-1] > counts["pvd"][0], counts


@needs_paraview
def test_paraview_reads_the_vtkhdf_series(paraview_runs):
    base, runs, read = paraview_runs
    record = read[str(runs["steak_vtkhdf"] / "post" / "results.vtkhdf")]
    if tuple(record["paraview"]) < (5, 12):
        pytest.skip(f"ParaView {'.'.join(map(str, record['paraview']))} reads VTKHDF 1.0 only, without time "
                    "steps (transient VTKHDF came with 5.12); tests/test_vtkhdf.py reads it with VTK's reader")
    _compare(record, expected_outputs(runs["steak_vtkhdf"]), exact_times=False)


def _view(run: Path, png: Path, display: str | None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("DISPLAY", None)
    if display is not None:
        env["DISPLAY"] = display
    png.unlink(missing_ok=True)
    return subprocess.run([sys.executable, "-m", "pipeline", "view", str(run), "--png", str(png)],
                          capture_output=True, text=True, cwd=ROOT, timeout=300, env=env)


@needs_paraview
@pytest.mark.parametrize("name", [*RUNS, "steak_vtkhdf"])
def test_hexcut_view_saves_a_screenshot_of_the_run(paraview_runs, display, name):
    from matplotlib.image import imread

    base, runs, _ = paraview_runs
    png = base / "screenshots" / f"{name}.png"
    proc = _view(runs[name], png, display)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "open_run:" in proc.stdout and "screenshot" in proc.stdout, proc.stdout
    image = imread(png)[..., :3]
    assert image.shape[:2] == (700, 1600)
    drawn = np.any(image < 0.9, axis=2)  # not the white background
    assert drawn.mean() > 0.05, f"{png}: {drawn.mean():.1%} of the picture drawn"
    colours = np.unique((image[drawn] * 255).astype(np.uint8), axis=0)
    assert len(colours) > 50, f"{png}: {len(colours)} colours: no shading or colour map"
    if name == "bar_cut":  # the crack, drawn magenta, shows after the cuts
        red, green, blue = image[..., 0], image[..., 1], image[..., 2]
        magenta = (green < 0.15) & (red > 0.3) & (np.abs(red - blue) < 0.08)  # lit or in shade
        assert magenta.sum() > 100, f"{png}: no cut surface drawn"


@needs_paraview
@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="no xvfb-run")
def test_hexcut_view_without_a_display_runs_pvpython_under_xvfb_run(paraview_runs):
    base, runs, _ = paraview_runs
    png = base / "screenshots" / "steak_xvfb_run.png"
    proc = _view(runs["steak"], png, None)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert png.stat().st_size > 10_000
