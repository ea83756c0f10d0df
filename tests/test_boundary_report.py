"""Every boundary condition and load says what it selected (log and report.json); one that selects
nothing names the mesh's bounds, so the user sees where the mesh is."""

import json

import numpy as np
import pytest

from conftest import block_model
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, SelectionError, Traction, resolve


def test_resolve_counts_what_each_entry_selected():
    model = block_model(shape=(6, 2, 2))  # 7 x 3 x 3 nodes
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin"), source="boundary.fixed[0]"),),
                            tractions=(Traction(Selection(face="xmax"), (0, 0, -1.0), source="loads.traction[0]"),),
                            gravity=Gravity((0, 0, -9.81)))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    got = {(s.source, s.nodes, s.faces) for s in rb.selected}
    assert got == {("boundary.fixed[0]", 9, 0), ("loads.traction[0]", 9, 4), ("loads.gravity", 63, 0)}


def test_a_box_that_selects_nothing_names_the_mesh_bounds():
    model = block_model(shape=(6, 2, 2))
    bc = BoundaryConditions(constraints=(Constraint(Selection(box=((5.0, 5.0, 5.0), (6.0, 6.0, 6.0))),
                                                    source="boundary.fixed[0]"),))
    with pytest.raises(SelectionError, match=r"selects no node of the mesh \(the mesh spans .*\.\..* m\)"):
        resolve(model.mesh, bc, model.lumped_mass())


def test_the_report_lists_the_selections(tmp_path):
    from pipeline.cli import main

    scene = tmp_path / "s.yaml"
    scene.write_text("volume: {phantom: block, size: [6, 2, 2], spacing: [0.01, 0.01, 0.01]}\n"
                     "materials: {1: {name: m, E: 1.0e6, nu: 0.3, density: 1000.0}}\n"
                     "boundary: {fixed: [{face: xmin}]}\n"
                     "loads: {traction: [{face: xmax, value: [0, 0, -10.0]}]}\n"
                     "solver: {analysis: static, corotational: false, dt: 1.0, steps: 1, precision: float64}\n"
                     "output: {png: false, vtu: false}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--no-progress"]) == 0
    report = json.loads((tmp_path / "o" / "report.json").read_text())
    assert [(b["source"], b["nodes"], b["faces"]) for b in report["boundary"]] == [
        ("boundary.fixed[0]", 9, 0), ("loads.traction[0]", 9, 4)]
    assert np.isfinite(report["summary"]["max_displacement_m"])


def test_a_t_end_that_is_not_a_multiple_of_dt_is_rounded_with_a_note(tmp_path):
    from pipeline.scene import load_scene

    scene = tmp_path / "t.yaml"
    scene.write_text("volume: {phantom: block, size: [4, 2, 2], spacing: [0.01, 0.01, 0.01]}\n"
                     "materials: {1: {name: m, E: 1.0e6, nu: 0.3, density: 1000.0}}\n"
                     "boundary: {fixed: [{face: xmin}]}\nsolver: {dt: 0.03, t_end: 0.1}\n")
    s = load_scene(scene)
    assert s.solver.steps == 3
    assert s.notes == ("solver.t_end 0.1 s is not a multiple of dt 0.03 s: the run takes 3 steps, to t = 0.09 s",)
    scene.write_text(scene.read_text().replace("t_end: 0.1", "t_end: 0.09"))
    assert load_scene(scene).notes == ()


def test_a_face_band_within_n_voxels_selects_the_nodes_near_the_extreme_plane():
    model = block_model(shape=(6, 2, 2))  # node planes x = -0.005 + 0.01 k
    for within, planes in ((None, 1), (1.0, 2), (2.5, 3)):
        sel = Selection(face="xmin", within=within).node_mask(model.mesh)
        assert sel.sum() == 9 * planes, within
