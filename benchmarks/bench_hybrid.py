"""Hybrid FEM/EFG coupling against the monolithic solve: displacement error and time per step, by
stiffness contrast and by coupling (interface CG) iterations.

    python -m benchmarks.bench_hybrid [--steps 10] [--out benchmarks/results.jsonl]

Scenes: the paper's heterogeneous bar (phantom `bar`, 3 sections 6:1:3, 40x4x4) and the two coupled
beams (phantom `beams`, 32x4x4), clamped at xmin, gravity plus a tip traction (`--traction`, Pa; the
default 2e4 bends the contrast-30 beams to about 5 degrees of element rotation, 2e5 to 35), dynamic
backward Euler at dt = 1/60 s, float64, corotational, PCG to 1e-12. The stiff material is E = 8e8 Pa;
label 2 has 8e8 / contrast. Error: relative L2 norm of the displacement against the monolithic run,
at the last step and the worst step; time: mean and median wall time per step over the monolithic
one's (same machine, same run: compare as ratios). k = coupling iterations per step (each one more
domain-parallel solve); "relearnt" counts the steps whose interface memory was found stale.
The sweep (`--sweep`): one static small-strain solve from an empty memory, error after k iterations.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.records import append_records, command_line, record


#: (label, corotational, coupling_iterations, coupling_tolerance): Algorithm 1 as the paper runs it (one
#: correction per step) in small-strain and co-rotational form, co-rotational with up to 3, and the
#: adaptive default (up to 20 iterations until the interface residual fell 1000x)
MODES = (
    ("linear k=1", False, 1, 1e-3),
    ("corotational k=1", True, 1, 1e-3),
    ("corotational k<=3", True, 3, 1e-3),
    ("corotational adaptive", True, 20, 1e-3),
)


def settings(steps, corotational, **kw):
    from simulate.settings import SolverSettings

    return SolverSettings(
        analysis="dynamic",
        corotational=corotational,
        dt=1 / 60,
        steps=steps,
        tolerance=1e-12,
        max_iterations=20000,
        precision="float64",
        rayleigh_alpha=0.5,
        rayleigh_beta=5e-4,
        **kw,
    )


def run_pair(model, rb, steps, corotational, device="cpu", **kw):
    """Advance the monolithic and the coupled simulation side by side; errors per step and times."""
    from simulate.simulation import Simulation

    ref = Simulation(model, rb, settings(steps, corotational), device=device)
    t = time.perf_counter()
    sim = Simulation(model, rb, settings(steps, corotational, **kw), device=device)
    init = time.perf_counter() - t
    t_ref, t_sim, errors, relearnt, iters, cg_ref, cg_sim = [], [], [], 0, [], [], []
    for _ in range(steps):
        a, b = ref.step(), sim.step()
        t_ref.append(a.wall_s)
        t_sim.append(b.wall_s)
        cg_ref.append(a.cg_iterations)
        cg_sim.append(b.cg_iterations)
        u_ref = ref.displacement()
        errors.append(float(np.linalg.norm(sim.displacement() - u_ref) / max(np.linalg.norm(u_ref), 1e-300)))
        if sim.coupling is not None:
            relearnt += sim.coupling.stats.forgotten
            iters.append(sim.coupling.stats.iterations)
    return dict(
        errors=errors,
        t_ref=t_ref,
        t_sim=t_sim,
        init=init,
        relearnt=relearnt,
        iterations=iters,
        cg_ratio=sum(cg_sim) / sum(cg_ref),
    )


def iteration_sweep(model, rb, counts, device="cpu"):
    """One static solve, small strain, the memory empty (no warm-up): error against the monolithic
    solve and time after k coupling iterations, for each k in counts: how the coupling approaches the
    monolithic solution from nothing remembered."""
    from simulate.settings import SolverSettings
    from simulate.simulation import Simulation

    base = dict(
        analysis="static",
        corotational=False,
        dt=1.0,
        steps=1,
        tolerance=1e-12,
        max_iterations=20000,
        precision="float64",
    )
    ref = Simulation(model, rb, SolverSettings(**base), device=device)
    t_ref = ref.step().wall_s
    u_ref = ref.displacement()
    rows = []
    for k in counts:
        sim = Simulation(
            model,
            rb,
            SolverSettings(
                **base, coupling="hybrid", coupling_iterations=k, coupling_tolerance=1e-14, coupling_warmup=0
            ),
            device=device,
        )
        st = sim.step()
        rows.append(
            {
                "coupling_iterations": k,
                "iterations_done": sim.coupling.stats.iterations,
                "rel_l2_error": float(np.linalg.norm(sim.displacement() - u_ref) / np.linalg.norm(u_ref)),
                "interface_residual": sim.coupling.stats.residual,
                "time_ratio": st.wall_s / t_ref,
            }
        )
    return rows


def main(argv=None) -> int:
    from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, Traction, resolve
    from simulate.model import Material, Model
    from simulate.voxel_mesh import voxel_hex_mesh
    from workflows.phantoms import PHANTOMS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30, help="time steps of the side-by-side runs (0: sweep only)")
    ap.add_argument("--contrasts", type=float, nargs="+", default=[1, 30, 1000, 1e4])
    ap.add_argument("--traction", type=float, default=2e4)
    ap.add_argument("--scenes", nargs="+", default=["bar", "beams"])
    ap.add_argument("--modes", nargs="+", default=[m[0] for m in MODES], choices=[m[0] for m in MODES])
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--sweep",
        type=int,
        nargs="*",
        default=[1, 2, 4, 8, 16, 32, 64],
        help="coupling iterations of the static sweep (none: skip it)",
    )
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results.jsonl"))
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    command = command_line("benchmarks.bench_hybrid", argv)
    records = []
    for scene in args.scenes:
        labels = PHANTOMS[scene]()
        present = sorted(int(v) for v in np.unique(labels) if v > 0)
        for contrast in args.contrasts:
            # label 2 is the soft one in both phantoms (the bar's middle third, the second beam)
            mats = tuple(
                Material(f"l{lab}", lab, 8e8 / (contrast if lab == 2 else 1.0), 0.33, 1200.0) for lab in present
            )
            model = Model(
                voxel_hex_mesh(
                    labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {lab: i for i, lab in enumerate(present)}
                ),
                mats,
            )
            bc = BoundaryConditions(
                constraints=(Constraint(Selection(face="xmin")),),
                tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -args.traction)),),
                gravity=Gravity((0.0, 0.0, -9.81)),
            )
            rb = resolve(model.mesh, bc, model.lumped_mass())
            common = dict(
                device=args.device,
                elements=model.mesh.n_elements,
                dofs=3 * model.mesh.n_nodes,
                peak_memory_bytes=None,
                command=command,
            )
            base = {"scene": scene, "contrast": contrast, "steps": args.steps, "traction": args.traction}
            for row in iteration_sweep(model, rb, args.sweep, args.device) if args.sweep else ():
                err = row.pop("rel_l2_error")
                records.append(
                    record(
                        "hybrid_sweep",
                        **common,
                        steps_per_s=None,
                        iterations=None,
                        error=err,
                        error_measure="rel_l2_u_vs_monolithic",
                        **base,
                        **row,
                    )
                )
                print(json.dumps(records[-1]), flush=True)
            for label, corot, k, tol in (m for m in MODES if m[0] in args.modes and args.steps > 0):
                r = run_pair(
                    model,
                    rb,
                    args.steps,
                    corot,
                    args.device,
                    coupling="hybrid",
                    coupling_iterations=k,
                    coupling_tolerance=tol,
                )
                records.append(
                    record(
                        "hybrid",
                        **common,
                        steps_per_s=1.0 / float(np.median(r["t_sim"])),
                        iterations=None,
                        error=r["errors"][-1],
                        error_measure="rel_l2_u_vs_monolithic_last_step",
                        **base,
                        mode=label,
                        corotational=corot,
                        coupling_iterations=k,
                        coupling_tolerance=tol,
                        max_rel_l2_error=max(r["errors"]),
                        mean_time_ratio=float(np.mean(r["t_sim"]) / np.mean(r["t_ref"])),
                        median_time_ratio=float(np.median(r["t_sim"]) / np.median(r["t_ref"])),
                        cg_ratio=r["cg_ratio"],
                        monolithic_step_s=float(np.median(r["t_ref"])),
                        relearnt=r["relearnt"],
                        mean_coupling_iterations=float(np.mean(r["iterations"])) if r["iterations"] else None,
                        init_s=r["init"],
                    )
                )
                print(json.dumps(records[-1]), flush=True)
    append_records(args.out, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
