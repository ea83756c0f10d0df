"""A scene run's steps against its cuts, from its results.h5 (issue 14: steps/s of a scene while cutting against
the same scene uncut).

    python -m benchmarks.scene_summary runs/steak/results.h5 runs/steak_cut/results.h5 [--out results.jsonl]
    python -m benchmarks.scene_summary runs/steak_cut/results.h5 --uncut runs/steak/results.h5 --device cpu

Per file one line: steps, steps/s (1 / the median step's wall time), CG iterations in all and per step, every
step converged or not, and for a cutting run the cuts and their topology updates (find + refine + clone +
rebuild per cut: median and total; each part's median, the rebuild's own parts too), and the median wall time
and CG iterations of the steps right after a cut (the first step each new topology solves) and of the other
steps apart, with ``--uncut`` each also as the median ratio to the uncut twin's step of the same number. With
``--out``, one ``scene_steps`` record per file (device and card from the file's metadata where it has them,
else ``--device``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

import h5py
import numpy as np

from benchmarks.records import append_records, command_line, record


def _steps(series) -> np.ndarray:
    n = series["wall_s"].shape[0]
    return np.asarray(series["step"], np.int64) if "step" in series else np.arange(1, n + 1)


def summary(path: Path, uncut: Path | None = None) -> dict:
    """``uncut``: the same scene's results.h5 without its blades: the steps right after a cut and the others
    are then also compared with the uncut run's steps of the same number (median of the per-step ratios)."""
    with h5py.File(path, "r") as f:
        series = f["series"]
        wall = np.asarray(series["wall_s"], np.float64)
        iterations = np.asarray(series["cg_iterations"], np.int64)
        converged = np.asarray(series["converged"], bool)
        out = {"results": str(path), "steps": int(wall.size),
               "steps_per_s": 1.0 / statistics.median(wall.tolist()) if wall.size else None,
               "median_step_s": statistics.median(wall.tolist()) if wall.size else None,
               "cg_total": int(iterations.sum()), "cg_per_step": float(iterations.mean()) if wall.size else None,
               "all_converged": bool(converged.all()), "cuts": 0, "update_ms_median": None, "update_s_total": None}
        if "topology_events" in f:
            ev = f["topology_events"]
            parts = [np.asarray(ev[k], np.float64) for k in ("find_ms", "refine_ms", "clone_ms", "rebuild_ms")
                     if k in ev]
            update = np.sum(parts, axis=0) if parts else np.zeros(0)
            out.update(cuts=int(update.size), faces_cut=int(np.asarray(ev["faces_cut"]).sum()),
                       update_ms_median=float(np.median(update)) if update.size else None,
                       update_s_total=float(update.sum() / 1e3))
            # each part's median (find, refine, clone, rebuild; and the rebuild's remap, hierarchy, preconditioner,
            # which overlap: the hierarchy is patched beside the rest)
            out["update_parts_ms_median"] = {k[:-3]: float(np.median(np.asarray(ev[k], np.float64)))
                                             for k in sorted(ev) if k.endswith("_ms") and ev[k].shape[0]}
            # a topology event's step is the first step its new Simulation solves (CuttingStepper.step): the
            # step right after a cut, whose graphs are recorded then, against the run's other steps
            steps = _steps(series)
            after = np.isin(steps, np.asarray(ev["step"], np.int64)) if "step" in ev else None
            twin = None
            if uncut is not None and after is not None:
                with h5py.File(uncut, "r") as g:
                    twin = dict(zip(_steps(g["series"]).tolist(), np.asarray(g["series/wall_s"], np.float64),
                                    strict=True))
            for name, rows in (() if after is None else (("after_cut", after), ("other", ~after))):
                out[f"{name}_steps"] = int(rows.sum())
                out[f"{name}_median_step_s"] = float(np.median(wall[rows])) if rows.any() else None
                out[f"{name}_median_cg"] = float(np.median(iterations[rows])) if rows.any() else None
                if twin is not None:
                    ratios = [w / twin[k] for k, w in zip(steps[rows].tolist(), wall[rows], strict=True)
                              if twin.get(k, 0.0) > 0.0]
                    out[f"{name}_vs_uncut"] = float(np.median(ratios)) if ratios else None
        # the device that ran it, as the simulate stage wrote it (older files have none)
        out["device"] = str(f.attrs["device"]) if "device" in f.attrs else None
        out["device_name"] = str(f.attrs["device_name"]) if "device_name" in f.attrs else None
        out["elements"] = int(f["mesh/hexes"].shape[0]) if "mesh/hexes" in f else None
        out["nodes"] = int(f["mesh/nodes"].shape[0]) if "mesh/nodes" in f else None
    return out


def _cuda_here() -> bool:
    import warp as wp

    return wp.is_cuda_available()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", nargs="+", type=Path, help="results.h5 files")
    p.add_argument("--label", nargs="*", help="a name per file (default: its folder's)")
    p.add_argument("--device", choices=("cpu", "cuda"),
                   help="the device that ran them, where a file does not say (its attrs device, device_name)")
    p.add_argument("--out", type=Path, help="append scene_steps records to this results.jsonl")
    p.add_argument("--commit", help="the commit that made the runs (default: this checkout's)")
    p.add_argument("--uncut", type=Path, help="the uncut twin's results.h5: the cutting runs' steps against its")
    a = p.parse_args(argv)
    labels = a.label or [r.parent.name for r in a.results]
    if len(labels) != len(a.results):
        p.error("--label: one per results file")
    records = []
    for label, path in zip(labels, a.results, strict=True):
        s = summary(path, a.uncut)
        print(json.dumps({"scene": label, **s}))
        own = {k: v for k, v in s.items() if k not in ("elements", "nodes", "steps_per_s", "results", "device",
                                                       "device_name")}
        device, device_name = s["device"] or a.device, s["device_name"]
        if device is None:
            p.error(f"{path}: its attrs name no device: give --device")
        if device_name is None and device.startswith("cuda") and not _cuda_here():
            p.error(f"{path}: ran on {device}, no card named in its attrs and none here: the record needs it")
        records.append(record("scene_steps", device=device, device_name=device_name, elements=s["elements"],
                              dofs=None if s["nodes"] is None else 3 * s["nodes"], steps_per_s=s["steps_per_s"],
                              iterations=s["cg_per_step"], error=None, peak_memory_bytes=None,
                              command=command_line("benchmarks.scene_summary", argv), scene=label, **own,
                              **({} if a.commit is None else {"commit": a.commit})))
    if a.out is not None:
        append_records(a.out, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
