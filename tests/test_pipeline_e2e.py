"""End to end through the CLI: a tiny scene writes VTU/PVD/HDF5/report; stages skip when up to date."""

import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ROOT

TINY = ROOT / "workflows" / "scenes" / "tiny.yaml"


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "pipeline", "run", str(TINY), "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out, proc


def test_vtu_opens_in_vtk_with_the_fields(tiny_run):
    import vtk

    out, _ = tiny_run
    files = sorted((out / "post").glob("step_*.vtu"))
    assert [f.name for f in files] == ["step_00000.vtu", "step_00002.vtu", "step_00004.vtu"]
    reader = vtk.vtkXMLUnstructuredGridReader()
    reader.SetFileName(str(files[-1]))
    reader.Update()
    grid = reader.GetOutput()
    assert grid.GetNumberOfCells() == 6 * 2 * 2
    assert grid.GetCellType(0) == 12  # VTK_HEXAHEDRON
    cd, pd = grid.GetCellData(), grid.GetPointData()
    for name in ("von_mises", "material_id", "stress"):
        assert cd.GetArray(name) is not None, name
    assert cd.GetArray("stress").GetNumberOfComponents() == 9
    assert pd.GetArray("displacement") is not None and pd.GetArray("displacement").GetNumberOfComponents() == 3
    from vtk.util.numpy_support import vtk_to_numpy

    u = vtk_to_numpy(pd.GetArray("displacement"))
    assert u[:, 2].min() < 0.0  # gravity pulls the free end down
    with h5py.File(out / "results.h5") as f:
        assert np.allclose(u, f["fields/displacement"][-1], rtol=1e-6, atol=1e-12)


def test_results_h5_holds_every_output_step_and_metadata(tiny_run):
    out, _ = tiny_run
    with h5py.File(out / "results.h5") as f:
        assert list(f["fields/step"][()]) == [0, 2, 4]
        assert f["fields/displacement"].shape == (3, f["mesh/nodes"].shape[0], 3)
        assert f["fields/von_mises"].shape == (3, 24)
        assert len(f["series/time"]) == 4 and np.allclose(f["series/time"][()], [0.01, 0.02, 0.03, 0.04])
        assert bool(f.attrs["complete"]) and f.attrs["precision"] == "float32"
        assert "name: tiny" in f.attrs["scene"]
    pvd = (out / "post" / "results.pvd").read_text()
    assert pvd.count("<DataSet") == 3 and 'timestep="0.04"' in pvd


def test_report_json_and_pngs(tiny_run):
    out, proc = tiny_run
    report = json.loads((out / "report.json").read_text())
    assert report["problem"]["elements"] == 24
    assert report["problem"]["subdomains"] == 1  # one material in one piece (a voxel model's, counted)
    steps = report["steps"]
    assert len(steps) == 4
    for s in steps:
        assert s["cg_iterations"] > 0 and s["residual"] <= 1e-4 and s["wall_s"] > 0  # float32 default tolerance
        assert s["kinetic_energy"] >= 0 and s["elastic_energy"] >= 0
    assert (out / "post" / "von_mises.png").stat().st_size > 5000
    assert (out / "post" / "energy.png").stat().st_size > 5000
    assert str(out.resolve()) in proc.stdout


def test_stages_skip_when_up_to_date_and_redo_when_scene_changes(tiny_run, tmp_path):
    from pipeline.cli import main

    out, _ = tiny_run
    stamp = (out / "results.h5").stat().st_mtime_ns
    assert main(["run", str(TINY), "--out", str(out), "--no-progress"]) == 0
    assert (out / "results.h5").stat().st_mtime_ns == stamp  # nothing redone
    changed = tmp_path / "tiny.yaml"
    changed.write_text(TINY.read_text().replace("steps: 4", "steps: 2"))
    assert main(["simulate", str(changed), "--out", str(out), "--no-progress"]) == 0
    with h5py.File(out / "results.h5") as f:
        assert list(f["fields/step"][()]) == [0, 2]


def test_preview_deformation_scale_is_one_two_five_and_never_shrinks():
    from postprocess.render import deformation_scale

    nodes = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    assert deformation_scale(nodes, np.array([[0.0, 0, 0], [1e-3, 0, 0]])) == 50.0  # 0.05 / 1e-3
    assert deformation_scale(nodes, np.array([[0.0, 0, 0], [0.3, 0, 0]])) == 1.0
    assert deformation_scale(nodes, np.zeros((2, 3))) == 1.0


def test_interrupted_run_resumes_from_its_checkpoint_to_the_same_result(tmp_path, monkeypatch):
    from pipeline.cli import main
    from conftest import interrupt_simulation_at

    scene = tmp_path / "tiny6.yaml"
    scene.write_text(TINY.read_text().replace("steps: 4", "steps: 6").replace("name: tiny", "name: tiny6"))
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0

    restore = interrupt_simulation_at(monkeypatch, 4)  # Ctrl-C after step 4
    assert main(["run", str(scene), "--out", str(cut), "--no-progress"]) == 130  # interrupted
    assert not (cut / "results.h5").exists() and (cut / "results.h5.partial").exists()
    restore()
    assert main(["run", str(scene), "--out", str(cut), "--no-progress", "--resume"]) == 0
    assert not (cut / "results.h5.partial").exists()
    with h5py.File(full / "results.h5") as a, h5py.File(cut / "results.h5") as b:
        assert list(b["fields/step"][()]) == [0, 2, 4, 6]
        assert np.array_equal(a["fields/displacement"][()], b["fields/displacement"][()])
        for k in ("step", "time", "cg_iterations", "kinetic_energy", "elastic_energy", "external_work"):
            assert np.array_equal(a["series"][k][()], b["series"][k][()]), k
