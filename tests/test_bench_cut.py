"""benchmarks.bench_cut: its records name the cut and the steps they timed, and ``--twin`` times the same scene
uncut, in turn with the cut one, at the same step numbers (a small block here; no times asserted)."""

import pytest

from benchmarks import records
from benchmarks.bench_cut import layered_block, main, measure, square_blade
from simulate import cutting


def test_the_uncut_twin_steps_beside_the_cut_one_without_the_cut():
    model, event, before, after, twin = measure(6, 16, 2, "cpu", "float64", twin=True)
    assert event.faces_cut == 16 and len(before) == len(after) == len(twin) == 2
    assert model.mesh.n_elements == 216 and all(cg > 0 for _, cg in before + after + twin)
    assert measure(6, 16, 1, "cpu", "float64")[4] is None


def test_the_record_holds_the_cut_its_iterations_and_the_twin(tmp_path):
    out = tmp_path / "r.jsonl"
    assert main(["--sizes", "6", "--faces", "16", "--steps", "1", "--twin", "--out", str(out)]) == 0
    (rec,) = records.load_records(out)
    model = layered_block(6)
    found = cutting.find_cut(model.mesh, square_blade(6, 16))
    cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
    assert (rec["name"], rec["faces_cut"], rec["nodes_cloned"]) == ("cut_update", 16, cloning.n_clones)
    assert rec["dofs"] == 3 * (model.mesh.n_nodes + cloning.n_clones)
    assert rec["iterations"] == rec["cg_after"] and rec["cg_before"] > 0 and rec["cg_uncut"] > 0
    assert rec["step_ratio_uncut"] == rec["step_s_after"] / rec["step_s_uncut"]
    assert rec["step_ratio"] == rec["step_s_after"] / rec["step_s_before"]
    # the update's parts: the remap (state grown, fields carried over) is part of the rebuild
    assert 0.0 < rec["remap_ms"] < rec["rebuild_ms"] and rec["update_ms"] == pytest.approx(
        rec["find_ms"] + rec["refine_ms"] + rec["clone_ms"] + rec["rebuild_ms"], rel=1e-12)
