"""Octree domains against the uniform grid on the same voxels: elements, DoFs, displacement error,
time per step; and the build time and memory of a 256^3 octree.

    python -m benchmarks.bench_octree [--device cpu] [--build-n 256] [--out benchmarks/results.jsonl]

Error: relative L2 norm of the octree displacement minus the uniform-grid displacement at the octree's
nodes (every octree node is a uniform-grid node), both static linear float64 solves to 1e-10.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from benchmarks.records import append_records, command_line, load_records, record


def _cases():
    from workflows.phantoms import PHANTOMS

    bar = np.zeros((64, 16, 16), np.int32)
    bar[:, :, 8:] = 1
    steak = PHANTOMS["steak"]((80, 56, 16)) - 1  # labels 1..3 -> materials 0..2, void -1
    return {"cantilever 64x16x16 (2 layers)": (bar, 0.004), "steak 80x56x16": (steak, 0.002)}


def _solve(model, device):
    from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, resolve
    from simulate.settings import SolverSettings
    from simulate.simulation import Simulation

    bc = BoundaryConditions(
        constraints=(Constraint(Selection(face="xmin")),),
        tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -1e4)),),
    )
    settings = SolverSettings(
        analysis="static",
        corotational=False,
        dt=1.0,
        steps=1,
        tolerance=1e-10,
        max_iterations=50000,
        precision="float64",
    )
    sim = Simulation(model, resolve(model.mesh, bc, model.lumped_mass()), settings, device=device)
    stats = sim.step()
    return sim.displacement(), stats


def compare(device: str) -> list[dict]:
    from simulate.model import Material, Model
    from simulate.octree import octree_hex_mesh
    from simulate.voxel_mesh import voxel_hex_mesh

    rows = []
    for name, (mat, h) in _cases().items():
        n_mat = int(mat.max()) + 1
        mats = tuple(
            Material(f"m{i}", i + 1, E, 0.3, 1000.0) for i, E in zip(range(n_mat), (1e7, 3e8, 5e7), strict=False)
        )
        spacing = np.full(3, h)
        labels = np.where(mat >= 0, mat + 1, 0)
        uniform = Model(voxel_hex_mesh(labels, spacing, np.zeros(3), np.eye(3), {i + 1: i for i in range(n_mat)}), mats)
        u_uni, st_uni = _solve(uniform, device)
        key = {tuple(g): i for i, g in enumerate(uniform.mesh.node_grid_index)}
        rows.append(
            {
                "case": name,
                "mesh": "uniform",
                "elements": uniform.mesh.n_elements,
                "dofs": 3 * uniform.mesh.n_nodes,
                "hanging": 0,
                "rel_l2_error": 0.0,
                "step_s": st_uni.wall_s,
                "cg_iterations": st_uni.cg_iterations,
            }
        )
        for L in (1, 2, 3):
            om = octree_hex_mesh(mat, labels, spacing, np.zeros(3), np.eye(3), L)
            model = Model(om.mesh, mats, constraints=om.constraints)
            u, st = _solve(model, device)
            idx = np.array([key[tuple(g)] for g in model.mesh.node_grid_index])
            err = float(np.linalg.norm(u - u_uni[idx]) / np.linalg.norm(u_uni[idx]))
            rows.append(
                {
                    "case": name,
                    "mesh": f"octree L={L}",
                    "elements": model.mesh.n_elements,
                    "dofs": 3 * (model.mesh.n_nodes - om.constraints.count),
                    "hanging": om.constraints.count,
                    "rel_l2_error": err,
                    "step_s": st.wall_s,
                    "cg_iterations": st.cg_iterations,
                }
            )
            print(rows[-1], flush=True)
    return rows


def build(n: int) -> dict:
    from simulate.octree import octree_hex_mesh

    mat = np.zeros((n, n, n), np.int32)
    c = (n - 1) / 2
    for z in range(n):  # nested ellipsoids, as bench_preprocess
        x = (np.arange(n)[:, None] - c) / (0.45 * n)
        y = (np.arange(n)[None, :] - c) / (0.40 * n)
        r2 = x * x + y * y + ((z - c) / (0.42 * n)) ** 2
        sl = mat[:, :, z]
        sl[r2 >= 1.0] = -1
        sl[r2 < 0.45] = 1
        sl[r2 < 0.12] = 2
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    om = octree_hex_mesh(mat, mat + 1, np.full(3, 1e-3), np.zeros(3), np.eye(3), 4)
    wall = time.perf_counter() - t
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "n": n,
        "voxels": int((mat >= 0).sum()),
        "elements": om.mesh.n_elements,
        "nodes": om.mesh.n_nodes,
        "hanging": om.constraints.count,
        "elements_per_level": np.bincount(om.mesh.level).tolist(),
        "build_s": round(wall, 2),
        "peak_rss_bytes": rss * 1024,
        "peak_rss_gib": round(rss / 2**20, 2),
        "rss_growth_gib": round((rss - rss0) / 2**20, 2),
    }


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for case in dict.fromkeys(r["case"] for r in rows):
        rs = [r for r in rows if r["case"] == case]
        base = next(r for r in rs if r["mesh"] == "uniform")
        octs = [r for r in rs if r["mesh"] != "uniform"]
        x = [r["step_s"] / base["step_s"] for r in octs]
        y = [r["error"] for r in octs]
        ax.plot(x, y, "o", label=f"{case}: {octs[-1]['elements'] / base['elements']:.0%} of the elements")
        for r, xi, yi in zip(octs, x, y, strict=True):
            ax.annotate(
                r["mesh"].replace("octree ", ""), (xi, yi), fontsize=7, xytext=(3, 3), textcoords="offset points"
            )
    ax.axvline(1.0, color="grey", ls="--", lw=1)
    ax.text(1.0, ax.get_ylim()[0], " uniform grid\n (reference)", fontsize=7, va="bottom")
    ax.set_xlabel("static solve time / uniform grid's")
    ax.set_ylabel("relative L2 displacement error vs uniform")
    ax.set_xlim(0.4, 1.2)
    ax.set_title("octree vs uniform grid (same voxels)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--build-n", type=int, default=256)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results.jsonl"))
    ap.add_argument("--plot-only", action="store_true", help="redraw the PNG from the records in --out")
    args = ap.parse_args(argv)
    if args.plot_only:
        rows = [r for r in load_records(args.out) if r["name"] == "octree_vs_uniform"]
        latest = rows[-len({(r["case"], r["mesh"]) for r in rows}) :]
        plot(latest, Path("benchmarks/octree_speed_vs_error.png"))
        return 0
    import warp as wp

    wp.config.quiet = True
    b = build(args.build_n)
    print(json.dumps(b))
    rows = compare(args.device)
    command = command_line("benchmarks.bench_octree", argv)
    build_rec = record(
        "octree_build",
        device="cpu",
        elements=b.pop("elements"),
        dofs=None,
        steps_per_s=None,
        iterations=None,
        error=None,
        peak_memory_bytes=int(b.pop("peak_rss_bytes")),
        command=command,
        **b,
    )
    recs = [
        record(
            "octree_vs_uniform",
            device=args.device,
            elements=r.pop("elements"),
            dofs=r.pop("dofs"),
            steps_per_s=1.0 / r["step_s"],
            iterations=r.pop("cg_iterations"),
            error=r.pop("rel_l2_error"),
            error_measure="rel_l2_u_vs_uniform",
            peak_memory_bytes=None,
            command=command,
            **r,
        )
        for r in (dict(r) for r in rows)
    ]
    append_records(args.out, [build_rec] + recs)
    plot(recs, Path("benchmarks/octree_speed_vs_error.png"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
