"""Short runs of the built-in scenes and what their outputs must show, read from results.h5 and model.h5 with
h5py (tests/test_paraview.py, tests/test_xdmf.py, tests/test_vtkhdf.py)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "workflows" / "scenes"


def short_scene(name: str, folder: Path, steps: int, every: int, rename: str | None = None, **output) -> Path:
    """``workflows/scenes/<name>.yaml`` with ``steps`` steps and an output every ``every`` (and ``output``
    keys), written into ``folder``; its phantom volume needs no other file."""
    data = yaml.safe_load((SCENES / f"{name}.yaml").read_text())
    data["name"] = rename or name
    data["solver"]["steps"] = steps
    data["solver"].pop("t_end", None)
    data["output"] = {**data.get("output", {}), "every": every, **output}
    path = Path(folder) / f"{data['name']}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def run_scene(scene_path: Path, out: Path) -> Path:
    """All stages in this process (Warp on the CPU, as the test suite runs)."""
    from pipeline import api
    from pipeline.scene import load_scene

    api.run_all(load_scene(scene_path), out, device="cpu", progress=False, log=lambda line: None)
    return out


def _range(values: np.ndarray) -> list[float]:
    """VTK's GetRange(-1): of one component its values, of several their magnitude."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim > 1:
        v = np.linalg.norm(v.reshape(len(v), -1), axis=1)
    return [float(v.min()), float(v.max())]


def _components(values: np.ndarray) -> int:
    return int(np.prod(values.shape[1:])) if values.ndim > 1 else 1


def expected_outputs(run: Path) -> list[dict]:
    """Per output step in time order: time, points, cells, and per point and cell array [components, tuples,
    lowest, highest] (as tests/paraview/check_outputs.py reports what ParaView read)."""
    out = []
    with h5py.File(run / "results.h5", "r") as f, h5py.File(run / "model.h5", "r") as m:
        overlap = f["overlap/elements"][()] if "overlap" in f else None
        tops = [(f["fields"], m["mesh/material"][()], m["mesh/label"][()], m["mesh/level"][()], overlap)]
        for k in sorted(f.get("topologies", {}), key=int):
            g = f["topologies"][k]
            tops.append((g["fields"], g["material_id"][()], g["label"][()], g["level"][()],
                         g["overlap_elements"][()] if "overlap_elements" in g else overlap))
        subdomain = m["domains/subdomain"][()] if "domains/subdomain" in m else None
        for fg, material, label, level, overlap_here in tops:
            for k in range(fg["step"].shape[0]):
                point = {name: fg[name][k] for name in ("displacement", "velocity", "efg_correction") if name in fg}
                cell = {"material_id": material, "label": label, "level": level,
                        **{name: fg[name][k] for name in ("von_mises", "stress")}}
                if subdomain is not None:
                    cell["subdomain"] = subdomain
                if overlap_here is not None:
                    cell["overlap"] = np.isin(np.arange(len(material)), overlap_here).astype(np.int32)
                out.append({
                    "step": int(fg["step"][k]), "time": float(fg["time"][k]),
                    "points": int(fg["displacement"].shape[1]), "cells": int(len(material)),
                    "point_data": {n: [_components(v), len(v), *_range(v)] for n, v in point.items()},
                    "cell_data": {n: [_components(v), len(v), *_range(v)] for n, v in cell.items()},
                })
    return sorted(out, key=lambda e: e["time"])
