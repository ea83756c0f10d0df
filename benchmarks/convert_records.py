"""Convert benchmark records written before the common schema (benchmarks/records.py) into it, in place.

    python -m benchmarks.convert_records [benchmarks/results.jsonl ...]

Idempotent: a record already in the schema is kept as it is, so a second run changes nothing (and records
appended later in the old form by an old checkout are converted by the next run). No field is lost:

* renamed (the same value under the schema's key, the old key dropped): ``benchmark`` / ``bench`` -> name;
  ``git_commit`` / ``commit`` -> commit; ``rel_error``, ``rel_l2_error``, ``final_rel_l2_vs_monolithic``
  -> error (``error_measure`` says which); ``cg_iterations`` (a number) -> iterations; hard_cases:
  ``cg_iterations_total`` -> iterations and its per-step list ``cg_iterations`` -> ``cg_iterations_per_step``;
  ``device`` ``cuda:0`` -> device ``cuda`` + ``device_id`` ``cuda:0``;
* derived (the source key kept beside it): steps_per_s from a per-step time (``step_s``,
  ``time_per_step_s``, ``hybrid_median_step_s``, or ``monolithic_step_s`` x ``median_time_ratio``);
  peak_memory_bytes from ``peak_rss_gib``; device_name from ``cpu`` where the record named no device
  (``cpu`` is kept as a field where it was not used so);
* missing: None (``device``: ``cpu``, where a record named none: every such benchmark ran on the CPU);
* every other key is kept as a benchmark-specific field, in its order.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from benchmarks.records import COMMON, RESULTS, problems, validate

#: name -> what its ``error`` measures
ERROR_MEASURES = {
    "bench_step": "rel_l2_u_vs_float64_ref",  # ||u - u_ref|| / ||u_ref||, u_ref float64 PCG 1e-10, same steps
    "bench_tolerance": "rel_l2_u_vs_float64_ref",
    "hard_cases": "rel_l2_u_vs_float64_ref",
    "octree_vs_uniform": "rel_l2_u_vs_uniform",  # at the octree's nodes, both float64 static solves
    "hybrid": "rel_l2_u_vs_monolithic_last_step",
    "hybrid_sweep": "rel_l2_u_vs_monolithic",
    "stability": "rel_l2_u_vs_monolithic_final_step",
    "locking": "tip_deflection_rel_vs_reference",  # signed: tip / converged reference - 1
}
_ERROR_KEYS = ("rel_error", "rel_l2_error", "final_rel_l2_vs_monolithic")


def is_current(rec: dict) -> bool:
    return not problems(rec)


def _number(x):
    return x if isinstance(x, (int, float)) and not isinstance(x, bool) else None


def convert(old: dict) -> dict:
    """One record in the schema (a record already in it comes back unchanged)."""
    if is_current(old):
        return old
    r = dict(old)
    if "name" in r and "bench" not in r and "benchmark" not in r:
        raise ValueError(f"a record with 'name' but not in the schema: {problems(r)}")
    name = r.pop("benchmark", None)
    if "bench" in r:
        if name is None:
            name = r.pop("bench")
        else:
            r["bench_alias"] = r.pop("bench")
    if name is None:
        raise ValueError(f"record with neither 'bench' nor 'benchmark': {sorted(old)}")

    dev = r.pop("device", None)
    device = "cpu" if dev is None else str(dev).split(":", 1)[0]
    if dev is not None and str(dev) != device:
        r["device_id"] = str(dev)
    dev_name = r.pop("device_name", None)
    if dev_name is None and "cpu" in r:
        dev_name = r.pop("cpu")
    if dev_name is None:
        dev_name = "unknown"

    commit = r.pop("git_commit", None)
    if "commit" in r:
        if commit is None:
            commit = r.pop("commit")
        else:
            r["commit_alias"] = r.pop("commit")

    error, measure = None, None
    for key in _ERROR_KEYS:
        if key in r and error is None:
            error, measure = r.pop(key), ERROR_MEASURES.get(name, key)
    if "error_measure" in r:  # not expected in an old record: keep it, the schema's one wins
        r["error_measure_alias"] = r.pop("error_measure")

    iterations = None
    if name == "hard_cases":
        if "cg_iterations" in r:
            r["cg_iterations_per_step"] = r.pop("cg_iterations")
        iterations = r.pop("cg_iterations_total", None)
    elif _number(r.get("cg_iterations")) is not None:
        iterations = r.pop("cg_iterations")

    steps_per_s = r.pop("steps_per_s", None)
    if steps_per_s is None:
        for key in ("step_s", "time_per_step_s", "hybrid_median_step_s"):
            t = _number(r.get(key))
            if t:
                steps_per_s = 1.0 / t
                break
        else:
            t, ratio = _number(r.get("monolithic_step_s")), _number(r.get("median_time_ratio"))
            if t and ratio:
                steps_per_s = 1.0 / (t * ratio)

    peak = r.pop("peak_memory_bytes", None)
    if peak is None and _number(r.get("peak_rss_gib")) is not None:
        peak = int(round(r["peak_rss_gib"] * 2**30))

    new = {
        "name": name,
        "device": device,
        "device_name": dev_name,
        "elements": r.pop("elements", None),
        "dofs": r.pop("dofs", None),
        "steps_per_s": steps_per_s,
        "iterations": iterations,
        "error": error,
        "error_measure": measure,
        "peak_memory_bytes": peak,
        "date": r.pop("date", None),
        "commit": commit,
        "command": r.pop("command", None),
    }
    assert tuple(new) == COMMON
    for key in COMMON:
        if key in r:  # cannot happen after the pops above; never drop a value silently
            r[f"{key}_alias"] = r.pop(key)
    new.update(r)
    return validate(new)


def convert_file(path: Path) -> tuple[int, int]:
    """Rewrite ``path`` with every record converted (atomically); (records, of which changed)."""
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    out, changed = [], 0
    for i, line in enumerate(lines, 1):
        old = json.loads(line)
        try:
            new = convert(old)
        except ValueError as exc:
            raise SystemExit(f"{path}:{i}: {exc}") from exc
        changed += new != old
        out.append(line if new == old else json.dumps(new, allow_nan=False))
    if changed:
        tmp = path.with_name(path.name + ".converting")
        tmp.write_text("".join(line + "\n" for line in out))
        os.replace(tmp, path)
    return len(out), changed


def main(argv=None) -> int:
    paths = [Path(p) for p in (sys.argv[1:] if argv is None else argv)] or [RESULTS]
    for path in paths:
        n, changed = convert_file(path)
        print(f"{path}: {n} records, {changed} converted")
    return 0


if __name__ == "__main__":
    sys.exit(main())
