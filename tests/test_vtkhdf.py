"""``output.format: vtkhdf`` (postprocess.vtkhdf): the scene key is checked at load, the post stage writes one
post/results.vtkhdf instead of per-step VTUs and a PVD, VTK's own vtkHDFReader reads every step's fields back
as results.h5 holds them, and switching the format re-runs the post stage (not the simulation)."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import yaml

from pipeline import api
from pipeline.errors import InputError
from pipeline.scene import load_scene
from tests.paraview.runs import SCENES, run_scene, short_scene


def _scene_with_output(tmp_path, name: str, **output):
    data = yaml.safe_load((SCENES / f"{name}.yaml").read_text())
    data["output"] = {**data.get("output", {}), **output}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_output_format_defaults_to_vtu_and_takes_vtkhdf(tmp_path):
    assert load_scene(SCENES / "tiny.yaml").output.format == "vtu"
    assert load_scene(_scene_with_output(tmp_path, "tiny", format="vtkhdf")).output.format == "vtkhdf"


def test_another_output_format_is_refused_naming_the_file_and_the_key(tmp_path):
    path = _scene_with_output(tmp_path, "tiny", format="xdmf")
    with pytest.raises(InputError) as err:
        load_scene(path)
    assert (err.value.path, err.value.field) == (str(path), "output.format")
    assert "vtu, vtkhdf" in str(err.value)


def test_vtkhdf_is_refused_for_a_scene_that_cuts(tmp_path):
    path = _scene_with_output(tmp_path, "bar_cut", format="vtkhdf")
    with pytest.raises(InputError) as err:
        load_scene(path)
    assert err.value.field == "output.format"
    assert "blades" in err.value.message and "vtu" in err.value.message


def _read_every_step(path):
    """(time, points, cells, point data, cell data) per step, through VTK's vtkHDFReader."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonExecutionModel import vtkStreamingDemandDrivenPipeline as Pipeline
    from vtkmodules.vtkIOHDF import vtkHDFReader

    reader = vtkHDFReader()
    reader.SetFileName(str(path))
    reader.UpdateInformation()
    steps = []
    for t in reader.GetOutputInformation(0).Get(Pipeline.TIME_STEPS()):
        reader.UpdateTimeStep(t)
        grid = reader.GetOutput()

        def arrays(data):
            # copies: the reader reuses its arrays for the next step
            return {data.GetArrayName(i): vtk_to_numpy(data.GetArray(i)).copy()
                    for i in range(data.GetNumberOfArrays())}

        steps.append((t, vtk_to_numpy(grid.GetPoints().GetData()).copy(), grid.GetNumberOfCells(),
                      arrays(grid.GetPointData()), arrays(grid.GetCellData())))
    return steps


@pytest.mark.parametrize("name", ["tiny", "bar"])  # the hybrid bar adds efg_correction and overlap
def test_every_step_of_the_vtkhdf_reads_back_as_results_h5_has_it(tmp_path, name):
    run = run_scene(short_scene(name, tmp_path, 4, 2, format="vtkhdf"), tmp_path / "run")
    post = run / "post"
    assert (post / "results.vtkhdf").is_file()
    assert not list(post.glob("*.vtu")) and not (post / "results.pvd").exists()
    steps = _read_every_step(post / "results.vtkhdf")
    with h5py.File(run / "results.h5", "r") as f, h5py.File(run / "model.h5", "r") as m:
        fg = f["fields"]
        np.testing.assert_allclose([s[0] for s in steps], fg["time"][()], rtol=1e-6)  # VTK keeps float32 times
        assert len(steps) == fg["step"].shape[0] == 3
        for k, (_, points, cells, point, cell) in enumerate(steps):
            np.testing.assert_array_equal(points, m["mesh/nodes"][()])
            assert cells == m["mesh/hexes"].shape[0]
            for field in ("displacement", "velocity") + (("efg_correction",) if "efg_correction" in fg else ()):
                np.testing.assert_array_equal(point[field], fg[field][k], err_msg=f"step {k}: {field}")
            np.testing.assert_array_equal(cell["von_mises"], fg["von_mises"][k])
            np.testing.assert_array_equal(cell["stress"], fg["stress"][k].reshape(-1, 9))
            np.testing.assert_array_equal(cell["material_id"], m["mesh/material"][()])
            np.testing.assert_array_equal(cell["level"], m["mesh/level"][()])
            if "overlap" in f:
                np.testing.assert_array_equal(np.flatnonzero(cell["overlap"]), np.sort(f["overlap/elements"][()]))


def test_switching_the_format_reruns_post_and_not_the_simulation(tmp_path):
    vtu_scene = short_scene("tiny", tmp_path, 4, 2)
    run = run_scene(vtu_scene, tmp_path / "run")
    results_digest = api.stored_digest(run / "results.h5")
    lines = []
    vtkhdf_scene = load_scene(short_scene("tiny", tmp_path, 4, 2, rename="tiny", format="vtkhdf"))
    api.run_all(vtkhdf_scene, run, device="cpu", progress=False, log=lines.append)
    assert any(line.startswith("simulate:") and "up to date" in line for line in lines), lines
    assert not any(line.startswith("post:") and "up to date" in line for line in lines), lines
    assert api.stored_digest(run / "results.h5") == results_digest
    assert (run / "post" / "results.vtkhdf").is_file() and not (run / "post" / "results.pvd").exists()
