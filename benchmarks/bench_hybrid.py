"""Hybrid FEM/EFG coupling against the monolithic solve: displacement error and time per step, by
stiffness contrast and by coupling (interface CG) iterations.

    python -m benchmarks.bench_hybrid [--steps 10] [--out benchmarks/results.jsonl]

Scenes: the paper's heterogeneous bar (phantom `bar`, 3 sections 6:1:3, 40x4x4) and the two coupled
beams (phantom `beams`, 32x4x4), clamped at xmin, gravity plus a tip traction, dynamic backward Euler
at dt = 1/60 s, float64, corotational. The stiff material is E = 8e8 Pa; the other has 8e8 / contrast.
Error: relative L2 norm of the final displacement against the monolithic run; time: median wall time
per step (same machine, same run: compare as ratios).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from benchmarks.records import append_records


def run(model, rb, steps, **kw):
    from simulate.settings import SolverSettings
    from simulate.simulation import Simulation

    s = SolverSettings(analysis="dynamic", corotational=True, dt=1 / 60, steps=steps, tolerance=1e-12,
                       max_iterations=20000, precision="float64", rayleigh_alpha=0.5, rayleigh_beta=5e-4, **kw)
    t = time.perf_counter()
    sim = Simulation(model, rb, s, device="cpu")
    init = time.perf_counter() - t
    walls = [sim.step().wall_s for _ in range(steps)]
    return sim.displacement(), float(np.median(walls)), init


def main(argv=None) -> int:
    from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, Traction, resolve
    from simulate.model import Material, Model
    from simulate.voxel_mesh import voxel_hex_mesh
    from workflows.phantoms import PHANTOMS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--contrasts", type=float, nargs="+", default=[1, 30, 1000, 1e4])
    ap.add_argument("--iterations", type=int, nargs="+", default=[2, 5, 10, 20])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results.jsonl"))
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    records = []
    for scene in ("bar", "beams"):
        labels = PHANTOMS[scene]()
        present = sorted(int(v) for v in np.unique(labels) if v > 0)
        for contrast in args.contrasts:
            # label 2 is the soft one in both phantoms (the bar's middle third, the second beam)
            mats = tuple(Material(f"l{lab}", lab, 8e8 / (contrast if lab == 2 else 1.0), 0.33, 1200.0)
                         for lab in present)
            model = Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3),
                                         {lab: i for i, lab in enumerate(present)}), mats)
            bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                                    tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -2e5)),),
                                    gravity=Gravity((0.0, 0.0, -9.81)))
            rb = resolve(model.mesh, bc, model.lumped_mass())
            u_ref, t_ref, _ = run(model, rb, args.steps)
            base = {"bench": "hybrid", "scene": scene, "contrast": contrast, "elements": model.mesh.n_elements,
                    "steps": args.steps, "cpu": platform.processor() or platform.machine(),
                    "date": time.strftime("%Y-%m-%d")}
            records.append({**base, "mode": "monolithic", "step_s": t_ref, "rel_l2_error": 0.0})
            print(json.dumps(records[-1]), flush=True)
            for it in args.iterations:
                u, t, init = run(model, rb, args.steps, coupling="hybrid", coupling_iterations=it,
                                 coupling_tolerance=1e-10)
                err = float(np.linalg.norm(u - u_ref) / np.linalg.norm(u_ref))
                records.append({**base, "mode": f"hybrid k={it}", "step_s": t, "time_ratio": t / t_ref,
                                "rel_l2_error": err, "init_s": init})
                print(json.dumps(records[-1]), flush=True)
    append_records(args.out, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
