"""Long-run stability of the hybrid coupling: the two-beam scene (workflows/scenes/beams.yaml, Figure
10) for 5,000 steps at dt = 1/60 s, checking for NaN and for energy growth.

    python -m benchmarks.bench_stability [--steps 5000] [--scene workflows/scenes/beams.yaml]

Energy: H = kinetic + elastic - work of the external forces. The loads are conservative (a traction
ramped in, then held) and backward Euler with Rayleigh damping only dissipates, so H must not rise;
"growth" is the largest rise of H over its running minimum, relative to the largest |work|. Also
reports the final displacement against the monolithic run of the same scene, the time per step and
the coupling iterations, and draws benchmarks/stability_energy.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.records import append_records, command_line, record


def simulate(model, boundary, settings, steps):
    from tqdm import tqdm

    from simulate.simulation import Simulation

    sim = Simulation(model, boundary, settings, device="cpu")
    energy, walls, coupling, cg = [], [], [], []
    for _ in tqdm(range(steps), desc=settings.coupling, unit="step", mininterval=5.0):
        st = sim.step()
        energy.append((st.kinetic_energy, st.elastic_energy, st.external_work))
        walls.append(st.wall_s)
        coupling.append(st.coupling_iterations)
        cg.append(st.cg_iterations)
        if not (np.isfinite(st.kinetic_energy) and np.isfinite(st.elastic_energy)):
            break
    return sim, np.array(energy), np.array(walls), np.array(coupling), np.array(cg)


def growth(energy: np.ndarray) -> float:
    h = energy[:, 0] + energy[:, 1] - energy[:, 2]
    rise = h - np.minimum.accumulate(h)
    return float(rise.max() / max(np.abs(energy[:, 2]).max(), 1e-300))


def main(argv=None) -> int:
    from pipeline.api import mesh_stage, preprocess_stage
    from pipeline.scene import load_scene
    from simulate.boundary import resolve
    from simulate.model import read_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", type=Path, default=Path("workflows/scenes/beams.yaml"))
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results.jsonl"))
    ap.add_argument("--png", type=Path, default=Path("benchmarks/stability_energy.png"))
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    scene = load_scene(args.scene)
    with tempfile.TemporaryDirectory() as tmp:
        preprocess_stage(scene, Path(tmp), log=lambda *_: None)
        model = read_model(mesh_stage(scene, Path(tmp), log=lambda *_: None))
    boundary = resolve(model.mesh, scene.boundary, model.lumped_mass())
    runs = {}
    for mode in ("hybrid", "monolithic"):
        settings = dataclasses.replace(scene.solver, coupling=mode, steps=args.steps)
        t = time.perf_counter()
        sim, energy, walls, coupling, cg = simulate(model, boundary, settings, args.steps)
        runs[mode] = dict(
            u=sim.displacement(), energy=energy, walls=walls, coupling=coupling, cg=cg, total=time.perf_counter() - t
        )
    h, m = runs["hybrid"], runs["monolithic"]
    hybrid_step_s = float(np.median(h["walls"]))
    rec = record(
        "stability",
        device="cpu",
        elements=model.mesh.n_elements,
        dofs=3 * model.mesh.n_nodes,
        steps_per_s=1.0 / hybrid_step_s,
        iterations=None,
        error=float(np.linalg.norm(h["u"] - m["u"]) / np.linalg.norm(m["u"])),
        error_measure="rel_l2_u_vs_monolithic_final_step",
        peak_memory_bytes=None,
        command=command_line("benchmarks.bench_stability", argv),
        scene=scene.name,
        steps_asked=args.steps,
        steps_done=int(len(h["walls"])),
        dt=scene.solver.dt,
        corotational=scene.solver.corotational,
        precision=scene.solver.precision,
        finite=bool(np.isfinite(h["energy"]).all()),
        energy_growth=growth(h["energy"]),
        energy_growth_monolithic=growth(m["energy"]),
        hybrid_total_s=h["total"],
        monolithic_total_s=m["total"],
        hybrid_median_step_s=hybrid_step_s,
        monolithic_median_step_s=float(np.median(m["walls"])),
        coupling_iterations_total=int(h["coupling"].sum()),
        steps_with_coupling_iterations=int(np.count_nonzero(h["coupling"])),
    )
    print(json.dumps(rec), flush=True)
    append_records(args.out, [rec])
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return 0
    fig, axes = plt.subplots(3, 1, figsize=(7, 7.5), sharex=True)
    t = np.arange(1, len(h["walls"]) + 1) * scene.solver.dt
    for mode, run in runs.items():
        e = run["energy"]
        n = len(e)
        axes[0].semilogy(t[:n], np.maximum(e[:, 0], 1e-300), label=f"{mode}: kinetic")
        H = e[:, 0] + e[:, 1] - e[:, 2]
        rise = (H - np.minimum.accumulate(H)) / max(np.abs(e[:, 2]).max(), 1e-300)
        axes[1].semilogy(t[:n], np.maximum(rise, 1e-18), label=f"{mode}: rise of H over its running minimum")
        axes[2].semilogy(t[:n], np.maximum(run["walls"], 1e-6), label=f"{mode} step [s]", lw=0.6)
    axes[0].set_ylabel("J")
    axes[1].set_ylabel("/ max |work|")
    axes[2].set_ylabel("s")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.legend(fontsize=8)
    axes[0].set_title(
        f"{scene.name}: {len(h['walls'])} steps at dt = {scene.solver.dt:.4g} s\n"
        "H = kinetic + elastic - work; a rise of 1e-18 is none",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(args.png, dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
