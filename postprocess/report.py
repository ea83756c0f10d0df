"""The post stage: results.h5 -> per-step VTU + PVD, PNG previews and report.json."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from pipeline.artifacts import atomic_dir, named, write_json
from postprocess.render import plot_series, render_von_mises
from postprocess.vtu import write_pvd, write_step_vtu
from simulate.model import read_model


def _attr(f, k, default=None):
    v = f.attrs.get(k, default)
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def write_post(scene, model_path: Path, results_path: Path, post_dir: Path, report_path: Path, digest: str) -> None:
    """``post_dir`` (replaced whole), then ``report.json``: the stage's completion mark, taken away first, so
    a post stage that stops half way (disk full, a kill) leaves none that says it is up to date."""
    report_path.unlink(missing_ok=True)
    model = read_model(model_path)
    mesh = model.mesh
    fields = set(scene.output.fields)
    with h5py.File(results_path, "r") as f:
        steps = f["fields/step"][()]
        times = f["fields/time"][()]
        series = {k: f["series"][k][()] for k in f["series"]}
        if "failure" in series:
            series["failure"] = np.array(
                [x.decode() if isinstance(x, bytes) else str(x) for x in series["failure"]], dtype=object
            )
        meta = {
            k: _attr(f, k)
            for k in (
                "device",
                "device_name",
                "precision",
                "analysis",
                "corotational",
                "coupling",
                "hexcut_version",
                "git_commit",
                "started",
                "finished",
                "dt",
                "steps",
                "element",
                "on_failure",
                "notes",
            )
        }
        selection = json.loads(_attr(f, "boundary_selection") or "[]")
        vtus, pvd_entries = [], []
        overlap = None
        if "overlap" in f:  # a hybrid run: mark the meshless layer's elements
            overlap = np.zeros(mesh.n_elements, np.int32)
            overlap[f["overlap/elements"][()]] = 1
        with atomic_dir(post_dir) as tmp:
            for k, (step, t) in enumerate(zip(steps, times, strict=False)):
                if not scene.output.vtu:
                    break
                u = f["fields/displacement"][k]
                point_data = {"displacement": u}
                if "velocity" in fields:
                    point_data["velocity"] = f["fields/velocity"][k]
                cell_data = {
                    "material_id": mesh.material.astype(np.int32),
                    "label": mesh.label.astype(np.int32),
                    "level": mesh.level.astype(np.int32),
                }
                if "subdomain" in model.domains:
                    cell_data["subdomain"] = np.asarray(model.domains["subdomain"], dtype=np.int32)
                if overlap is not None:
                    cell_data["overlap"] = overlap
                    point_data["efg_correction"] = f["fields/efg_correction"][k]
                if "von_mises" in fields:
                    cell_data["von_mises"] = f["fields/von_mises"][k]
                if "stress" in fields:
                    cell_data["stress"] = f["fields/stress"][k]
                name = f"step_{int(step):05d}.vtu"
                with named(tmp / name):
                    write_step_vtu(tmp / name, mesh.nodes, mesh.hexes, point_data, cell_data)
                vtus.append(name)
                pvd_entries.append((float(t), name))
            if vtus:
                with named(tmp / "results.pvd"):
                    write_pvd(tmp / "results.pvd", pvd_entries)
            pngs = []
            u_last = f["fields/displacement"][-1]
            vm_last = f["fields/von_mises"][-1]
            if scene.output.png:
                with named(tmp / "von_mises.png"):
                    render_von_mises(
                        tmp / "von_mises.png",
                        mesh.nodes,
                        mesh.hexes,
                        u_last,
                        vm_last,
                        f"{scene.name}: von Mises at t = {times[-1]:.4g} s",
                    )
                pngs.append("von_mises.png")
                if len(series["time"]) > 1:
                    with named(tmp / "energy.png"):
                        plot_series(tmp / "energy.png", series, f"{scene.name}: energy and solver effort")
                    pngs.append("energy.png")
    wall = series["wall_s"]
    converged = series["converged"].astype(bool) if "converged" in series else np.ones(len(wall), bool)
    work = (
        series["external_work"][-1] + (series["prescribed_work"][-1] if "prescribed_work" in series else 0.0)
        if len(wall)
        else 0.0
    )
    failed = [
        {
            "step": int(series["step"][i]),
            "time": float(series["time"][i]),
            "reason": str(series["failure"][i]),
            "residual": float(series["residual"][i]),
        }
        for i in np.flatnonzero(~converged)
    ]
    report = {
        "scene": scene.name,
        "inputs_digest": digest,
        "run": meta,
        "problem": {
            "elements": mesh.n_elements,
            "nodes": mesh.n_nodes,
            "dofs": 3 * mesh.n_nodes,
            "hanging_nodes": model.constraints.count,
            "elements_per_level": np.bincount(mesh.level.astype(np.int64)).tolist(),
            "subdomains": int(len(model.domains["material"])) if "material" in model.domains else None,
            "materials": [m.name for m in model.materials],
            "overlap_elements": int(overlap.sum()) if overlap is not None else 0,
        },
        # the source image's voxel -> world map (the VTU points are already world coordinates)
        "model": {
            k: np.asarray(model.metadata[k]).tolist()
            for k in ("index_to_world", "space", "volume_source")
            if k in model.metadata
        },
        "summary": {
            "steps": int(len(wall)),
            "total_wall_s": float(wall.sum()),
            "median_step_s": float(np.median(wall)) if len(wall) else 0.0,
            "total_cg_iterations": int(series["cg_iterations"].sum()),
            "max_final_residual": float(series["residual"].max()) if len(wall) else 0.0,
            "max_displacement_m": float(np.linalg.norm(u_last, axis=1).max()),
            "max_von_mises_pa": float(vm_last.max()),
            "final_kinetic_energy_j": float(series["kinetic_energy"][-1]) if len(wall) else 0.0,
            "final_elastic_energy_j": float(series["elastic_energy"][-1]) if len(wall) else 0.0,
            "external_work_j": float(series["external_work"][-1]) if len(wall) else 0.0,
            # reactions times the prescribed increments: what driven supports put in
            "prescribed_work_j": float(series["prescribed_work"][-1])
            if "prescribed_work" in series and len(wall)
            else 0.0,
            # kinetic + elastic against all work done (damping and backward Euler only take energy out)
            "energy_balance_j": float(series["kinetic_energy"][-1] + series["elastic_energy"][-1] - work)
            if len(wall)
            else 0.0,
            "converged_steps": int(converged.sum()),
            "failed_steps": int((~converged).sum()),
            "failures": failed[:100],
        },
        "converged": converged.tolist(),
        "boundary": selection,  #: per boundary/load entry: the nodes (and faces) it selected
        "steps": [
            {k: (series[k][i].item() if hasattr(series[k][i], "item") else series[k][i]) for k in series}
            for i in range(len(wall))
        ],
        "outputs": {
            "post_dir": str(post_dir),
            "vtu": vtus,
            "pvd": "results.pvd" if vtus else None,
            "png": pngs,
            "results_h5": str(results_path),
        },
    }
    write_json(report_path, report)
