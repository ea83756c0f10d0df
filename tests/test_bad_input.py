"""Bad input: one line naming the file and the field, exit code 2, no traceback, no complete-looking output."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import EXIT_INPUT, main

BASE = """\
name: bad
volume:
  path: vol.npy
  spacing: [0.01, 0.01, 0.01]
materials:
  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}
boundary:
  fixed:
    - {face: xmin}
solver:
  dt: 0.01
  steps: 2
  device: cpu
"""


def _volume(tmp: Path, labels=None, name="vol.npy"):
    labels = np.ones((4, 2, 2), dtype=np.int32) if labels is None else labels
    np.save(tmp / name, labels)


def _truncated(tmp):
    _volume(tmp)
    data = (tmp / "vol.npy").read_bytes()
    (tmp / "vol.npy").write_bytes(data[: len(data) - 20])


def _garbage_vti(tmp):
    (tmp / "vol.vti").write_bytes(b"<?xml version='1.0'?><VTKFile type='ImageData'><Image" + bytes(range(256)))


CASES = {
    # id: (scene text or None for "no scene file", prepare(tmp), expected file name, expected field)
    "missing scene": (None, None, "scene.yaml", "<file>"),
    "not yaml": ("name: [unclosed\n  - x: {", None, "scene.yaml", "line"),
    "unknown top key": (BASE + "colour: red\n", _volume, "scene.yaml", "colour"),
    "unknown solver key": (BASE.replace("dt: 0.01", "dtt: 0.01"), _volume, "scene.yaml", "solver.dtt"),
    "missing volume file": (BASE, None, "vol.npy", "volume.path"),
    "truncated volume": (BASE, _truncated, "vol.npy", "volume.path"),
    "label without material": (BASE, lambda t: _volume(t, np.full((4, 2, 2), 7, np.int32)), "scene.yaml",
                               "materials"),
    "nu at 0.5": (BASE.replace("nu: 0.3", "nu: 0.5"), _volume, "scene.yaml", "materials.1.nu"),
    "E negative": (BASE.replace("E: 1.0e6", "E: -5"), _volume, "scene.yaml", "materials.1.E"),
    "E zero": (BASE.replace("E: 1.0e6", "E: 0"), _volume, "scene.yaml", "materials.1.E"),
    "dt zero": (BASE.replace("dt: 0.01", "dt: 0"), _volume, "scene.yaml", "solver.dt"),
    "NaN spacing": (BASE.replace("[0.01, 0.01, 0.01]", "[.nan, 0.01, 0.01]"), _volume, "scene.yaml",
                    "volume.spacing"),
    "negative spacing": (BASE.replace("[0.01, 0.01, 0.01]", "[-0.01, 0.01, 0.01]"), _volume, "scene.yaml",
                         "volume.spacing"),
    "empty volume": (BASE, lambda t: _volume(t, np.zeros((4, 2, 2), np.int32)), "vol.npy", "labels"),
    "zero-size volume": (BASE, lambda t: _volume(t, np.zeros((0, 2, 2), np.int32)), "vol.npy", "labels"),
    "float labels": (BASE, lambda t: _volume(t, np.ones((4, 2, 2), np.float32)), "vol.npy", "labels"),
    "2-D volume": (BASE, lambda t: _volume(t, np.ones((4, 2), np.int32)), "vol.npy", "labels"),
    "steps zero": (BASE.replace("steps: 2", "steps: 0"), _volume, "scene.yaml", "solver.steps"),
    "bad face": (BASE.replace("face: xmin", "face: left"), _volume, "scene.yaml", "boundary.fixed[0].face"),
    "box inverted": (BASE.replace("{face: xmin}", "{box: [[1, 0, 0], [0, 1, 1]]}"), _volume, "scene.yaml",
                     "boundary.fixed[0].box"),
    "curve not increasing": (BASE + "loads:\n  gravity: {acceleration: [0, 0, -9.81], curve: [[0, 0], [0, 1]]}\n",
                             _volume, "scene.yaml", "loads.gravity.curve"),
    "selection matches nothing": (BASE.replace("{face: xmin}", "{box: [[5, 5, 5], [6, 6, 6]]}"), _volume,
                                  "scene.yaml", "boundary.fixed[0]"),
    "static without support": (BASE.replace("  fixed:\n    - {face: xmin}\n", "").replace("dt: 0.01",
                               "analysis: static\n  dt: 0.01"), _volume, "scene.yaml", "boundary"),
    "spacing missing for npy": (BASE.replace("  spacing: [0.01, 0.01, 0.01]\n", ""), _volume, "vol.npy",
                                "volume.spacing"),
    "density missing": (BASE.replace(", density: 1000.0", ""), _volume, "scene.yaml", "materials.1.density"),
    "unknown precision": (BASE.replace("device: cpu", "device: cpu\n  precision: half"), _volume, "scene.yaml",
                          "solver.precision"),
    "corrupted vti": (BASE.replace("vol.npy", "vol.vti").replace("  spacing: [0.01, 0.01, 0.01]\n", ""),
                      _garbage_vti, "vol.vti", ""),
    "octree level beyond the volume": (BASE.replace("solver:", "mesh: {max_level: 3}\nsolver:"), _volume,
                                       "scene.yaml", "mesh.max_level"),
    "unknown preprocess operation": (BASE.replace("solver:", "preprocess:\n  - smooth: {}\nsolver:"), _volume,
                                     "scene.yaml", "preprocess[0].smooth"),
    "label table row without E": (BASE.replace("materials:\n  1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}",
                                               "materials: t.csv"),
                                  lambda t: (_volume(t),
                                             (t / "t.csv").write_text("label,name,nu,density\n1,a,0.3,1\n")),
                                  "t.csv", "row 2.E"),
    "cuda without a GPU": (BASE.replace("device: cpu", "device: cuda"), _volume, "scene.yaml", "solver.device"),
    "unsupported format": (BASE.replace("vol.npy", "vol.tiff"), lambda t: (t / "vol.tiff").write_bytes(b"II*\0"),
                           "vol.tiff", "volume.path"),
}


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_bad_input_gives_one_line_exit_2_and_no_output(case, tmp_path, capsys):
    import warp as wp

    if case == "cuda without a GPU" and wp.is_cuda_available():
        pytest.skip("this machine has a CUDA device")
    text, prepare, filename, field = CASES[case]
    scene = tmp_path / "scene.yaml"
    if text is not None:
        scene.write_text(text)
    if prepare is not None:
        prepare(tmp_path)
    out = tmp_path / "out"
    rc = main(["run", str(scene), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    err = [line for line in err if not line.startswith("Warp CUDA warning")]
    assert rc == EXIT_INPUT, err
    assert len(err) == 1, err
    line = err[0]
    assert line.startswith("hexcut: error: ") and "Traceback" not in line
    assert filename in line and field in line, line
    # nothing that looks complete, and no temporary left behind
    for name in ("model.h5", "results.h5", "report.json", "post"):
        assert not (out / name).exists() or name == "model.h5" and case in _FAILS_AFTER_MESH, name
    assert not list(out.glob(".*tmp*")) if out.exists() else True


# these pass the mesh stage (its model.h5 is complete and valid) and fail when simulate resolves the scene
_FAILS_AFTER_MESH = {"selection matches nothing", "cuda without a GPU"}
