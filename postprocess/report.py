"""The post stage: results.h5 -> per-step VTU + PVD (or one VTKHDF), the XDMF sidecars, PNG previews and
report.json."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from pipeline.artifacts import atomic_dir, named, write_json
from postprocess.render import plot_series, render_von_mises
from postprocess.vtkhdf import write_vtkhdf
from postprocess.vtu import write_polygons_vtp, write_pvd, write_step_vtu
from postprocess.xdmf import write_xdmf
from simulate.blades import swept_triangles
from simulate.boundary import outer_surface_of
from simulate.cutting import crack_faces, crack_faces_on_lattice
from simulate.model import read_model
from simulate.overlap import element_subdomains
from simulate.results import topology_nodes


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
        # a cutting run's outputs come in topologies: /fields on the model's mesh, then /topologies/<k>/fields
        # on copies of its nodes (simulate.results); every other run has the first only
        topologies = [(mesh.nodes, mesh.hexes, mesh.material, mesh.label, mesh.level, f["fields"])]
        cracks = [None]  # per topology, the crack's faces (both sides; simulate.cutting.crack_faces)
        grids = [mesh.node_grid_index]  # per topology, its nodes' lattice points (a clone keeps its parent's)
        subdomains = [model.domains.get("subdomain")]  # per topology, an octree model's sub-domain of each element
        overlaps = [f["overlap/elements"][()] if "overlap" in f else None]  # per topology, a hybrid run's overlap
        for name in sorted(f["topologies"], key=int) if "topologies" in f else ():
            g = f["topologies"][name]
            origin = g["origin"][()]
            topologies.append((topology_nodes(g, mesh.nodes), g["hexes"][()], g["material_id"][()], g["label"][()],
                               g["level"][()], g["fields"]))
            subdomains.append(g["subdomain"][()] if "subdomain" in g else subdomains[0])
            grids.append(g["node_grid_index"][()] if "node_grid_index" in g else mesh.node_grid_index[origin])
            cracks.append(crack_faces_on_lattice(topologies[-1][1], g["node_grid_index"][()])
                          if "node_grid_index" in g else crack_faces(mesh.hexes, topologies[-1][1], origin))
            overlaps.append(g["overlap_elements"][()] if "overlap_elements" in g else overlaps[0])
        outputs = [(piece, k) for piece in topologies for k in range(piece[5]["step"].shape[0])]
        counts = [piece[5]["step"].shape[0] for piece in topologies]  # outputs per topology
        crack_of = [c for c, n in zip(cracks, counts, strict=True) for _ in range(n)]
        topology_of = [j for j, n in enumerate(counts) for _ in range(n)]
        subdomain_of = [d for d, n in zip(subdomains, counts, strict=True) for _ in range(n)]
        overlap_of = [o for o, n in zip(overlaps, counts, strict=True) for _ in range(n)]
        steps = np.concatenate([piece[5]["step"][()] for piece in topologies])
        times = np.concatenate([piece[5]["time"][()] for piece in topologies])
        events = ({k: f["topology_events"][k][()] for k in f["topology_events"]} if "topology_events" in f
                  else None)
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
        vtus, pvd_entries, cut_vtps, blade_vtps, surface_vtps = [], [], [], [], []
        outer_faces = {}  # per topology, its outer surface's faces (the crack's walls not among them)
        overlap = None
        if "overlap" in f:  # a hybrid run: mark the meshless layer's elements
            overlap = np.zeros(mesh.n_elements, np.int32)
            overlap[f["overlap/elements"][()]] = 1
        def step_arrays(i: int) -> tuple[dict, dict]:
            """Output ``i``'s point and cell data, as the VTU (and the VTKHDF) has them."""
            (_, _, material, label, level, fg), k = outputs[i]
            point_data = {"displacement": fg["displacement"][k]}
            if "velocity" in fields:
                point_data["velocity"] = fg["velocity"][k]
            cell_data = {
                "material_id": material.astype(np.int32),
                "label": label.astype(np.int32),
                "level": level.astype(np.int32),
            }
            if subdomain_of[i] is not None:
                cell_data["subdomain"] = np.asarray(subdomain_of[i], dtype=np.int32)
            if overlap is not None:  # the overlap of this output's topology
                cell_data["overlap"] = np.zeros(material.shape[0], np.int32)
                cell_data["overlap"][overlap_of[i]] = 1
                point_data["efg_correction"] = fg["efg_correction"][k]
            if "von_mises" in fields:
                cell_data["von_mises"] = fg["von_mises"][k]
            if "stress" in fields:
                cell_data["stress"] = fg["stress"][k]
            return point_data, cell_data

        vtkhdf = None
        with atomic_dir(post_dir) as tmp:
            if scene.output.vtu and scene.output.format == "vtkhdf":  # one topology (scene: no blades)
                vtkhdf = "results.vtkhdf"
                with named(tmp / vtkhdf):
                    write_vtkhdf(tmp / vtkhdf, mesh.nodes, mesh.hexes, times, step_arrays)
            for i, (((nodes, hexes, *_), _), step, t) in enumerate(zip(outputs, steps, times, strict=True)):
                if not scene.output.vtu or vtkhdf:
                    break
                point_data, cell_data = step_arrays(i)
                u = point_data["displacement"]
                name = f"step_{int(step):05d}.vtu"
                with named(tmp / name):
                    write_step_vtu(tmp / name, nodes, hexes, point_data, cell_data)
                vtus.append(name)
                pvd_entries.append((float(t), name))
                crack = crack_of[i]
                if scene.blades:  # the crack so far (rest positions, displacement as point data) ...
                    cut_name = f"cut_{int(step):05d}.vtp"
                    with named(tmp / cut_name):
                        write_polygons_vtp(tmp / cut_name, nodes, crack if crack is not None else
                                           np.zeros((0, 4), np.int64), {"displacement": u}, compact=True)
                    cut_vtps.append(cut_name)
                    # ... and what the blades swept since the output before (world coordinates)
                    t_before = float(times[i - 1]) if i > 0 else float(t)
                    swept = np.concatenate([swept_triangles(b, t_before, float(t)) for b in scene.blades])
                    blade_name = f"blade_{int(step):05d}.vtp"
                    with named(tmp / blade_name):
                        write_polygons_vtp(tmp / blade_name, swept.reshape(-1, 3),
                                           np.arange(swept.shape[0] * 3).reshape(-1, 3))
                    blade_vtps.append(blade_name)
                    # ... and the body's whole surface, the crack's walls marked (cell data cut = 1)
                    j = topology_of[i]
                    if j not in outer_faces:
                        outer_faces[j] = outer_surface_of(hexes, grids[j]).nodes(hexes)
                    walls = crack if crack is not None else np.zeros((0, 4), np.int64)
                    surface_name = f"surface_{int(step):05d}.vtp"
                    with named(tmp / surface_name):
                        write_polygons_vtp(tmp / surface_name, nodes, np.concatenate([outer_faces[j], walls]),
                                           {"displacement": u},
                                           {"cut": np.repeat(np.array([0, 1], np.int32),
                                                             [len(outer_faces[j]), len(walls)])}, compact=True)
                    surface_vtps.append(surface_name)
            if vtus:
                with named(tmp / "results.pvd"):
                    write_pvd(tmp / "results.pvd", pvd_entries)
            # results.h5 and model.h5 as ParaView's XDMF readers open them (paths relative to post/)
            xdmf = write_xdmf(tmp, results_path, model_path, final_folder=post_dir, title=scene.name)
            pngs = []
            last_nodes, last_hexes, *_, last = topologies[-1] if topologies[-1][5]["step"].shape[0] else \
                topologies[-2]
            u_last = last["displacement"][-1]
            vm_last = last["von_mises"][-1]
            if scene.output.png:
                with named(tmp / "von_mises.png"):
                    render_von_mises(
                        tmp / "von_mises.png",
                        last_nodes,
                        last_hexes,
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
            # an octree model keeps its sub-domains' materials; a voxel model's are its connected pieces of one
            # material, counted (a hybrid run couples them)
            "subdomains": int(len(model.domains["material"])) if "material" in model.domains else
            int(element_subdomains(model).max(initial=-1)) + 1,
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
            # hybrid: steps whose coupling stopped at solver.coupling_iterations above solver.coupling_tolerance
            "coupling_short_steps": int((~series["coupling_reached"].astype(bool)).sum())
            if "coupling_reached" in series else 0,
            "failures": failed[:100],
        },
        # a cutting run: each cut (simulate.cut_stepper.TopologyEvent) and the topology it left
        "cutting": None if events is None else {
            "cuts": int(len(events["step"])),
            "faces_cut": int(events["faces_cut"].sum()),
            "nodes_cloned": int(events["nodes_cloned"].sum()),
            "final_nodes": int(last_nodes.shape[0]),
            "elements_refined": int(events["elements_refined"].sum()) if "elements_refined" in events else 0,
            "final_elements": int(last_hexes.shape[0]),
            "levels_below_voxel": int(mesh.voxel_level),  # cutting.refine_below_voxel: level 0 is 2**-k a voxel
            "update_ms_total": float((events["find_ms"] + events.get("refine_ms", 0.0) + events["clone_ms"]
                                      + events["rebuild_ms"]).sum()),
            "events": [{k: events[k][i].item() for k in events} for i in range(len(events["step"]))],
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
            "vtkhdf": vtkhdf,  # output.format: vtkhdf: the whole series in one file
            "xdmf": xdmf,  # results.xdmf (Xdmf3 readers), results.xdmf2 (XDMF Reader) [, xdmf_arrays.h5]
            "cut_vtp": cut_vtps,  # a cutting run: the crack's faces per output step (post/cut_NNNNN.vtp)
            "blade_vtp": blade_vtps,  # and the surface the blades swept since the output before
            "surface_vtp": surface_vtps,  # and the body's surface with the crack's walls marked (cut = 1)
            "png": pngs,
            "results_h5": str(results_path),
        },
    }
    write_json(report_path, report)
