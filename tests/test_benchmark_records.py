"""Benchmark records in one schema (benchmarks/records.py): the record file, the helper, the conversion."""

import json
from pathlib import Path

import pytest

from benchmarks import records
from benchmarks.convert_records import convert, convert_file

RESULTS = Path(__file__).resolve().parents[1] / "benchmarks" / "results.jsonl"

TYPES = {  # key -> allowed types of its value (None: not applicable)
    "name": (str,),
    "device": (str,),
    "device_name": (str,),
    "elements": (int, type(None)),
    "dofs": (int, type(None)),
    "steps_per_s": (int, float, type(None)),
    "iterations": (int, float, type(None)),
    "error": (int, float, type(None)),
    "error_measure": (str, type(None)),
    "peak_memory_bytes": (int, type(None)),
    "date": (str,),
    "commit": (str, type(None)),
    "command": (str, type(None)),
}


def common(**over) -> dict:
    kw = dict(
        device="cpu",
        elements=512,
        dofs=2187,
        steps_per_s=20.0,
        iterations=137,
        error=1.5e-5,
        error_measure="rel_l2_u_vs_float64_ref",
        peak_memory_bytes=1 << 20,
        command="python -m x",
        commit="abc1234",
        device_name="Test CPU",
    )
    kw.update(over)
    return kw


def test_every_record_in_the_file_has_the_common_keys_with_their_types():
    lines = [line for line in RESULTS.read_text().splitlines() if line.strip()]
    assert lines
    for i, line in enumerate(lines, 1):
        rec = json.loads(line)
        assert tuple(rec)[: len(records.COMMON)] == records.COMMON, f"line {i}: common keys first, in order"
        for key, types in TYPES.items():
            value = rec[key]
            assert isinstance(value, types) and not isinstance(value, bool), f"line {i}: {key} = {value!r}"
        assert rec["device"] in ("cpu", "cuda"), f"line {i}"
        assert rec["name"] and rec["device_name"], f"line {i}"
        assert rec["error"] is None or rec["error_measure"], f"line {i}: an error names its measure"
        assert "bench" not in rec and "benchmark" not in rec, f"line {i}"
        assert records.problems(rec) == [], f"line {i}"


def test_the_helper_fills_the_common_keys():
    rec = records.record("unit", **common(device="cuda:0", device_name="Card"), n=8, tolerance=1e-4)
    assert tuple(rec)[: len(records.COMMON)] == records.COMMON
    assert rec["device"] == "cuda" and rec["device_id"] == "cuda:0" and rec["device_name"] == "Card"
    assert rec["n"] == 8 and rec["tolerance"] == 1e-4
    assert records.problems(rec) == []
    rec = records.record("unit", **{**common(), "commit": records._AUTO, "device_name": None}, date=None)
    assert rec["device_name"] == records.cpu_model()
    assert rec["date"].endswith("+00:00")
    assert rec["commit"] is None or isinstance(rec["commit"], str)


@pytest.mark.parametrize(
    "key", ["device", "elements", "dofs", "steps_per_s", "iterations", "error", "peak_memory_bytes", "command"]
)
def test_the_helper_refuses_a_record_missing_a_common_key(key):
    kw = common()
    del kw[key]
    with pytest.raises(TypeError):
        records.record("unit", **kw)


def test_validation_refuses_missing_keys_and_wrong_types(tmp_path):
    good = records.record("unit", **common())
    for key in records.COMMON:
        bad = dict(good)
        del bad[key]
        with pytest.raises(records.RecordError, match=key):
            records.validate(bad)
    for key, value in [
        ("device", "cuda:0"),
        ("elements", 3.5),
        ("dofs", True),
        ("iterations", "137"),
        ("error", float("nan")),
        ("name", None),
        ("date", "yesterday"),
        ("peak_memory_bytes", 1.0),
    ]:
        with pytest.raises(records.RecordError):
            records.validate({**good, key: value})
    with pytest.raises(records.RecordError, match="error_measure"):
        records.validate({**good, "error_measure": None})
    with pytest.raises(records.RecordError, match="bench"):
        records.validate({**good, "bench": "old"})
    out = tmp_path / "r.jsonl"
    with pytest.raises(records.RecordError):
        records.append_records(out, [good, {**good, "elements": "many"}])
    assert not out.exists() or out.read_text() == "", "nothing written when one record does not fit"
    records.append_records(out, [good])
    assert records.load_records(out) == [good]


def test_converting_twice_changes_nothing(tmp_path):
    copy = tmp_path / "results.jsonl"
    copy.write_bytes(RESULTS.read_bytes())
    n, changed = convert_file(copy)
    assert changed == 0, "results.jsonl holds records not yet converted: run python -m benchmarks.convert_records"
    assert copy.read_bytes() == RESULTS.read_bytes()
    for line in RESULTS.read_text().splitlines():
        rec = json.loads(line)
        assert convert(rec) == rec


OLD = [
    {
        "benchmark": "bench_step",
        "device": "cuda:0",
        "device_name": "NVIDIA H200",
        "n": 100,
        "elements": 1000000,
        "dofs": 3090903,
        "steps_per_s": 2.31,
        "step_s_median": 0.43,
        "cg_iterations": 1743.0,
        "rel_error": 2.0e-4,
        "peak_memory_bytes": 439000000,
        "precision": "float32",
        "date": "2026-12-14T20:09:00+00:00",
        "git_commit": "88ad1fc",
        "command": "python3 -m benchmarks.bench_step --device cuda",
        "baseline": True,
    },
    {
        "bench": "preprocess",
        "n": 512,
        "voxels": 134217728,
        "wall_s": 51.14,
        "peak_rss_gib": 3.21,
        "operations_s": {"open": 0.6},
        "cpu": "x86_64",
        "date": "2026-12-14",
    },
    {
        "bench": "hard_cases",
        "device": "cpu",
        "device_name": "CPU",
        "cpu": "x86_64",
        "date": "2026-12-16T06:36:00+00:00",
        "commit": "56266d3",
        "command": "python -m benchmarks.bench_hard_cases",
        "case": "capped",
        "elements": 640,
        "dofs": 3075,
        "cg_iterations": [5, 5],
        "cg_iterations_total": 10,
        "rel_l2_error": 1.0,
        "time_per_step_s": 0.05,
        "converged": False,
        "failure": "iteration_cap",
    },
    {
        "bench": "hybrid",
        "scene": "bar",
        "contrast": 30,
        "elements": 640,
        "steps": 20,
        "device": "cpu",
        "cpu": "x86_64",
        "date": "2026-12-15",
        "mode": "linear k=1",
        "rel_l2_error": 2e-7,
        "max_rel_l2_error": 7e-5,
        "monolithic_step_s": 0.1,
        "median_time_ratio": 0.84,
    },
]


def test_old_records_convert_without_losing_a_field(tmp_path):
    path = tmp_path / "old.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in OLD))
    assert convert_file(path) == (len(OLD), len(OLD))
    once = path.read_bytes()
    assert convert_file(path) == (len(OLD), 0)
    assert path.read_bytes() == once, "idempotent"
    step, pre, hard, hyb = records.load_records(path)
    assert (step["name"], step["device"], step["device_id"], step["iterations"], step["error"], step["commit"]) == (
        "bench_step",
        "cuda",
        "cuda:0",
        1743.0,
        2.0e-4,
        "88ad1fc",
    )
    assert step["baseline"] is True and step["error_measure"] == "rel_l2_u_vs_float64_ref"
    assert pre["device"] == "cpu" and pre["device_name"] == "x86_64" and pre["commit"] is None
    assert pre["peak_memory_bytes"] == round(3.21 * 2**30) and pre["peak_rss_gib"] == 3.21
    assert pre["operations_s"] == {"open": 0.6} and pre["command"] is None and pre["elements"] is None
    assert hard["iterations"] == 10 and hard["cg_iterations_per_step"] == [5, 5] and hard["cpu"] == "x86_64"
    assert hard["steps_per_s"] == pytest.approx(20.0) and hard["time_per_step_s"] == 0.05
    assert hyb["steps_per_s"] == pytest.approx(1 / 0.084) and hyb["error"] == 2e-7
    # every old value is still there, under its old key or the schema's
    renamed = {
        "benchmark": "name",
        "bench": "name",
        "git_commit": "commit",
        "rel_error": "error",
        "rel_l2_error": "error",
        "cg_iterations": "iterations",
        "cg_iterations_total": "iterations",
        "cpu": "device_name",
    }
    for old, new in zip(OLD, (step, pre, hard, hyb), strict=True):
        for key, value in old.items():
            if key in new and new[key] == value:
                continue
            if key == "device":
                assert new["device_id"] == value
            elif old.get("bench") == "hard_cases" and key == "cg_iterations":
                assert new["cg_iterations_per_step"] == value
            else:
                assert new[renamed[key]] == value, key
