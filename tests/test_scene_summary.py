"""benchmarks.scene_summary: a run's steps against its cuts, read from results.h5 (synthetic files here)."""

import json

import h5py
import numpy as np
import pytest

from benchmarks import records
from benchmarks.scene_summary import main, summary


def _results(path, wall, cg, converged, events=None):
    with h5py.File(path, "w") as f:
        f["mesh/hexes"] = np.zeros((5, 8), np.int32)
        f["mesh/nodes"] = np.zeros((12, 3))
        f["series/wall_s"] = np.asarray(wall, np.float64)
        f["series/cg_iterations"] = np.asarray(cg, np.int32)
        f["series/converged"] = np.asarray(converged, bool)
        for name, values in (events or {}).items():
            f[f"topology_events/{name}"] = np.asarray(values)
    return path


def test_the_summary_takes_medians_sums_and_the_cuts_updates(tmp_path):
    events = {"find_ms": [1.0, 2.0, 3.0], "refine_ms": [0.0, 0.0, 4.0], "clone_ms": [1.0, 1.0, 1.0],
              "rebuild_ms": [10.0, 20.0, 30.0], "faces_cut": [5, 6, 7]}
    s = summary(_results(tmp_path / "cut.h5", [0.4, 0.1, 0.2, 0.3], [10, 12, 14, 16], [1, 1, 1, 1], events))
    assert s["steps"] == 4 and s["median_step_s"] == pytest.approx(0.25)
    assert s["steps_per_s"] == pytest.approx(4.0)
    assert s["cg_total"] == 52 and s["cg_per_step"] == pytest.approx(13.0) and s["all_converged"]
    # per cut: 12, 23, 38 ms
    assert s["cuts"] == 3 and s["faces_cut"] == 18
    assert s["update_ms_median"] == pytest.approx(23.0) and s["update_s_total"] == pytest.approx(0.073)
    assert s["update_parts_ms_median"] == {"find": 2.0, "refine": 0.0, "clone": 1.0, "rebuild": 20.0}
    assert (s["elements"], s["nodes"]) == (5, 12)


def test_the_steps_right_after_a_cut_are_told_apart_and_set_against_the_uncut_twin(tmp_path):
    """A topology event's step is the first step its new topology solves: steps 2 and 3 here. Their median wall
    time and iterations apart from the others', and each over the uncut run's step of the same number."""
    events = {"find_ms": [1.0, 1.0], "clone_ms": [1.0, 1.0], "rebuild_ms": [1.0, 1.0], "faces_cut": [1, 1],
              "step": [2, 3]}
    cut = _results(tmp_path / "cut.h5", [0.1, 0.6, 0.4, 0.2], [10, 20, 30, 12], [1, 1, 1, 1], events)
    with h5py.File(cut, "a") as f:
        f["series/step"] = np.arange(1, 5, dtype=np.int32)
    uncut = _results(tmp_path / "uncut.h5", [0.1, 0.2, 0.2, 0.1], [10, 11, 12, 12], [1, 1, 1, 1])
    s = summary(cut, uncut)
    assert (s["after_cut_steps"], s["other_steps"]) == (2, 2)
    assert s["after_cut_median_step_s"] == pytest.approx(0.5) and s["after_cut_median_cg"] == pytest.approx(25.0)
    assert s["other_median_step_s"] == pytest.approx(0.15) and s["other_median_cg"] == pytest.approx(11.0)
    assert s["after_cut_vs_uncut"] == pytest.approx(2.5)  # 0.6 / 0.2 and 0.4 / 0.2
    assert s["other_vs_uncut"] == pytest.approx(1.5)  # 0.1 / 0.1 and 0.2 / 0.1
    assert "after_cut_vs_uncut" not in summary(cut)


def test_an_uncut_run_has_no_cuts_and_a_failed_step_shows(tmp_path):
    s = summary(_results(tmp_path / "plain.h5", [0.2, 0.2], [3, 4], [1, 0]))
    assert s["cuts"] == 0 and s["update_ms_median"] is None and not s["all_converged"]


def test_the_records_it_appends_are_in_the_schema(tmp_path, capsys):
    a = _results(tmp_path / "a.h5", [0.5], [7], [1])
    b = _results(tmp_path / "b.h5", [0.25], [9], [1], {"find_ms": [1.0], "clone_ms": [2.0], "rebuild_ms": [3.0],
                                                          "faces_cut": [4]})
    out = tmp_path / "records.jsonl"
    assert main([str(a), str(b), "--label", "uncut", "cut", "--device", "cpu", "--commit", "abc1234",
                 "--out", str(out)]) == 0
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [line["scene"] for line in lines] == ["uncut", "cut"]
    written = records.load_records(out)
    assert [r["scene"] for r in written] == ["uncut", "cut"]
    assert all(r["name"] == "scene_steps" and r["commit"] == "abc1234" and not records.problems(r) for r in written)
    assert written[1]["update_ms_median"] == pytest.approx(6.0) and written[0]["steps_per_s"] == pytest.approx(2.0)


def test_the_device_comes_from_the_file_and_a_file_without_one_needs_the_flag(tmp_path, capsys):
    a = _results(tmp_path / "a.h5", [0.5], [7], [1])
    out = tmp_path / "records.jsonl"
    with pytest.raises(SystemExit) as stopped:
        main([str(a), "--out", str(out)])
    assert stopped.value.code == 2 and "its attrs name no device" in capsys.readouterr().err
    with h5py.File(a, "a") as f:
        f.attrs["device"], f.attrs["device_name"] = "cuda:0", "NVIDIA H100 80GB HBM3"
    assert main([str(a), "--out", str(out), "--commit", "abc1234"]) == 0  # no card here: the file names it
    written = records.load_records(out)[-1]
    assert (written["device"], written["device_name"]) == ("cuda", "NVIDIA H100 80GB HBM3")
    assert not records.problems(written)
