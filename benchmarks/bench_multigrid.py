"""Multigrid against Jacobi: PCG iterations as the mesh grows and as the stiffness contrast grows.

    python -m benchmarks.bench_multigrid                      # CPU: sizes 8..32, contrasts 1..1e6
    python -m benchmarks.bench_multigrid --device cuda --sizes 8 16 32 64 100

Problem: a static, small-strain cantilever 2n x n x n voxels (1 cm), clamped at x-min, loaded by gravity,
with a one-voxel stiff layer through its middle (z = n/2) of E_layer = contrast x 1e4 Pa (the rest 1e4 Pa,
nu 0.3): the hard case of the issue (a thin stiff layer among soft tissue). One linear solve to a
relative residual of 1e-8 in float64 per (size, contrast, preconditioner); iterations, the solve's
wall time, and the displacement's relative difference from the multigrid solution.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from benchmarks.records import append_records, command_line, record
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, resolve
from simulate.model import Material, Model
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.voxel_mesh import voxel_hex_mesh

HERE = Path(__file__).resolve().parent


def layered_beam(n: int, contrast: float) -> Model:
    labels = np.ones((2 * n, n, n), np.int32)
    labels[:, :, n // 2] = 2
    mesh = voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    mats = (Material("soft", 1, 1e4, 0.3, 1000.0), Material("layer", 2, 1e4 * contrast, 0.3, 1000.0))
    return Model(mesh=mesh, materials=mats)


def solve(model: Model, preconditioner: str, device: str, tol: float = 1e-8, smoothing: str = "auto",
          coarse: str = "galerkin"):
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    s = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=tol, max_iterations=50000,
                       precision="float64", preconditioner=preconditioner, multigrid_smoothing=smoothing,
                       multigrid_coarse=coarse)
    t = time.perf_counter()
    sim = Simulation(model, rb, s, device=device)
    setup = time.perf_counter() - t
    st = sim.step()
    return sim, st, setup


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--sizes", type=int, nargs="+", default=[8, 12, 16, 24, 32])
    p.add_argument("--contrasts", type=float, nargs="+", default=[1.0, 1e2, 1e4, 1e6])
    p.add_argument("--contrast-n", type=int, default=12, help="size of the contrast sweep")
    p.add_argument("--size-contrast", type=float, default=1e4, help="contrast of the size sweep")
    p.add_argument("--preconditioner", nargs="+", default=["jacobi", "multigrid"])
    p.add_argument("--multigrid-smoothing", default="auto", choices=("auto", "on", "off"))
    p.add_argument("--coarse", nargs="+", default=["galerkin"], choices=("galerkin", "rediscretised"),
                   help="the multigrid's coarse operators (each one a column; rediscretised runs unsmoothed)")
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    args = p.parse_args(argv)
    wp.config.quiet = True
    device = "cuda:0" if args.device == "cuda" else "cpu"
    command = command_line("benchmarks.bench_multigrid", argv)
    variants = [(pre, c) for pre in args.preconditioner for c in (args.coarse if pre == "multigrid" else ["-"])]
    names = [pre if c in ("-", "galerkin") else f"{pre}-{c[:5]}" for pre, c in variants]
    cases = [(n, args.size_contrast, "size") for n in args.sizes]
    cases += [(args.contrast_n, c, "contrast") for c in args.contrasts]
    print(f"{'sweep':>8} {'n':>4} {'contrast':>8} {'elements':>9} " + " ".join(
        f"{name + ' it':>14} {name + ' s':>12}" for name in names) + "  rel diff")
    for n, contrast, sweep in cases:
        model = layered_beam(n, contrast)
        results = {}
        for name, (pre, coarse) in zip(names, variants, strict=True):
            smoothing = "off" if coarse == "rediscretised" else args.multigrid_smoothing
            sim, st, setup = solve(model, pre, device, smoothing=smoothing,
                                   coarse=coarse if coarse != "-" else "galerkin")
            results[name] = (sim.displacement(), st, setup, sim, coarse, smoothing)
        ref = results[names[-1]][0]
        row, worst = [], 0.0
        for name, (u, st, setup, sim, coarse, smoothing) in results.items():
            pre = name.split("-")[0]
            diff = float(np.linalg.norm(u - ref) / np.linalg.norm(ref))
            worst = max(worst, diff)
            rec = record("bench_multigrid", device=device, elements=model.mesh.n_elements,
                         dofs=3 * model.mesh.n_nodes, steps_per_s=1.0 / st.wall_s, iterations=st.cg_iterations,
                         error=diff, error_measure=f"rel_l2_u_vs_{names[-1]}",
                         peak_memory_bytes=None, command=command, sweep=sweep, n=n, contrast=contrast,
                         preconditioner=pre, multigrid_smoothing=smoothing, multigrid_coarse=coarse,
                         converged=st.converged,
                         solve_s=st.wall_s, setup_s=setup,
                         levels=sim.hierarchy.level_nodes() if sim.hierarchy is not None else None)
            append_records(args.out, [rec])
            row.append(f"{st.cg_iterations:>14} {st.wall_s:>12.3f}")
        print(f"{sweep:>8} {n:>4} {contrast:>8.0e} {model.mesh.n_elements:>9} " + " ".join(row) + f"  {worst:.1e}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
