"""Speed against error of one implicit co-rotational step, for growing uniform voxel grids.

    python -m benchmarks.bench_step --device cuda            # 8^3 .. 100^3 (1M elements)
    python -m benchmarks.bench_step --device cpu             # up to what runs in about a minute

Scene: an n^3 heterogeneous steak-like block (bone 9e8, muscle 3e7, fat 3e7 Pa; nu 0.333), clamped at
zmin, gravity plus a ramped press on the top, dt = 1/60 s, Rayleigh (alpha 1, beta 1e-4), float32 at
the scene default PCG tolerance (float32: 1e-6 since the float64 defect correction; it was 1e-4);
``--precision`` and ``--tolerance`` choose others.
Per size: median step time and CG iterations over the timed steps, peak device memory, the error of
the float32 run against a float64 run at PCG tolerance 1e-10 after the same steps, and the
bandwidth floor of one CG iteration (the bytes it must move / measured device copy bandwidth).
Records are appended to benchmarks/results.jsonl, one JSON object per size, in the schema of
benchmarks/records.py (name ``bench_step``; the sweep's ``bench_tolerance``).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.records import append_records, command_line, record

HERE = Path(__file__).resolve().parent
os.environ.setdefault("WARP_CACHE_PATH", str(HERE.parent / ".warp-cache"))

import warp as wp  # noqa: E402

from pipeline.scene import DEFAULT_TOLERANCE  # noqa: E402
from simulate.boundary import BoundaryConditions, Constraint, Gravity, LoadCurve, Selection, Traction, resolve  # noqa: E402
from simulate.model import Material, Model  # noqa: E402
from simulate.settings import SolverSettings  # noqa: E402
from simulate.simulation import Simulation  # noqa: E402
from simulate.voxel_mesh import voxel_hex_mesh  # noqa: E402
from workflows.phantoms import steak  # noqa: E402

MATERIALS = (Material("bone", 1, 9e8, 0.333, 1900.0), Material("muscle", 2, 3e7, 0.333, 1060.0),
             Material("fat", 3, 3e7, 0.333, 920.0))
H = 0.002  # voxel edge [m]


def steak_block(n: int) -> Model:
    """n^3 elements: the steak cross-section extruded, with the void around it filled by fat."""
    labels = steak((n, n, n))
    labels[labels == 0] = 3
    mesh = voxel_hex_mesh(labels, np.full(3, H), np.zeros(3), np.eye(3), {1: 0, 2: 1, 3: 2})
    return Model(mesh=mesh, materials=MATERIALS)


def boundary(model: Model):
    top = (n_top := model.mesh.nodes[:, 2].max()) - 0.25 * H
    bc = BoundaryConditions(
        constraints=(Constraint(Selection(face="zmin")),),
        tractions=(Traction(Selection(box=((-1.0, -1.0, top), (1.0, 1.0, n_top + 1.0))), (0.0, 0.0, -5e4),
                            LoadCurve.ramp(0.05)),),
        gravity=Gravity((0.0, 0.0, -9.81)),
    )
    return resolve(model.mesh, bc, model.lumped_mass())


def settings(precision: str, tol: float, max_iterations: int, preconditioner: str = "multigrid") -> SolverSettings:
    return SolverSettings(analysis="dynamic", corotational=True, dt=1.0 / 60.0, steps=1000, rayleigh_alpha=1.0,
                          rayleigh_beta=1e-4, tolerance=tol, max_iterations=max_iterations, precision=precision,
                          preconditioner=preconditioner)


def copy_bandwidth(device) -> float:
    """Device-to-device copy bandwidth [B/s], counting bytes read plus bytes written (median of 10)."""
    n = (256 << 20) // 4 if device.is_cuda else (64 << 20) // 4
    a = wp.ones(n, dtype=wp.float32, device=device)
    b = wp.zeros(n, dtype=wp.float32, device=device)
    wp.copy(b, a)
    wp.synchronize_device(device)
    times = []
    for _ in range(10):
        t = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    return 2 * 4 * n / float(np.median(times))


def cg_iteration_bytes(n_nodes: int, n_elements: int, itemsize: int) -> int:
    """Fewest bytes one PCG iteration must move, each array touched once.

    Per element: 8 node ids (32 B), rotation (9 words), material id and scale (2 words).
    Per node (vec3 = 3 words): read p, mask, inverse diagonal, mass (1 word), x, r;
    write Ap, x, r, z, p. The reference stiffness table stays in cache.
    """
    per_element = 32 + 11 * itemsize
    per_node = (6 * 3 + 1 + 5 * 3) * itemsize
    return n_elements * per_element + n_nodes * per_node


def run_size(n: int, device: str, timed_steps: int, error_steps: int, precision: str = "float32",
             tolerance: float | None = None, command: str | None = None, preconditioner: str = "multigrid") -> dict:
    model = steak_block(n)
    rb = boundary(model)
    dev = wp.get_device(device)
    if dev.is_cuda:
        wp.synchronize_device(dev)
        base = wp.get_mempool_used_mem_current(dev)
    tol = DEFAULT_TOLERANCE[precision] if tolerance is None else tolerance
    t_setup = time.perf_counter()
    sim = Simulation(model, rb, settings(precision, tol, 10000, preconditioner), device=device)
    setup_s = time.perf_counter() - t_setup
    stats = [sim.step()]  # warm-up (kernel load)
    wp.synchronize_device(dev)
    for _ in range(timed_steps):
        stats.append(sim.step())
    timed = stats[1:]
    peak = (wp.get_mempool_used_mem_high(dev) - base) if dev.is_cuda else resource.getrusage(
        resource.RUSAGE_SELF).ru_maxrss * 1024
    step_s = float(np.median([s.wall_s for s in timed]))
    iters = float(np.median([s.cg_iterations for s in timed]))

    # error against a tightly converged float64 run over the first error_steps steps
    err = None
    if error_steps > 0:
        fast = Simulation(model, rb, settings(precision, tol, 10000, preconditioner), device=device)
        ref = Simulation(model, rb, settings("float64", 1e-10, 50000), device=device)
        for _ in range(error_steps):
            fast.step()
            ref.step()
        u, u_ref = fast.displacement(), ref.displacement()
        err = float(np.linalg.norm(u - u_ref) / np.linalg.norm(u_ref))
        del fast, ref

    bytes_iter = cg_iteration_bytes(model.mesh.n_nodes, model.mesh.n_elements, 4)
    bw = copy_bandwidth(dev)
    return record(
        "bench_step", device=device, elements=model.mesh.n_elements,
        dofs=3 * model.mesh.n_nodes, steps_per_s=1.0 / step_s, iterations=iters, error=err,
        error_measure="rel_l2_u_vs_float64_ref", peak_memory_bytes=int(peak), command=command,
        n=n, step_s_median=step_s, cg_iteration_s=step_s / max(iters, 1.0), error_steps=error_steps,
        bytes_per_element=peak / model.mesh.n_elements, cg_iteration_bytes=bytes_iter, copy_bandwidth_Bps=bw,
        cg_iteration_floor_s=bytes_iter / bw, precision=precision, tolerance=tol, timed_steps=timed_steps,
        preconditioner=preconditioner, setup_s=setup_s,
        levels=sim.hierarchy.level_nodes() if sim.hierarchy is not None else None,
        converged_steps=sum(bool(getattr(s, "converged", True)) for s in timed),
        solver_notes=list(getattr(sim, "notes", [])),
    )


def tolerance_sweep(n: int, device: str, tolerances, steps: int, command: str | None = None) -> list[dict]:
    """Speed against error at one size: the same `steps` steps at each PCG tolerance (float32),
    against a float64 run at 1e-10. Returns one record per tolerance."""
    model = steak_block(n)
    rb = boundary(model)
    ref = Simulation(model, rb, settings("float64", 1e-10, 50000), device=device)
    for _ in range(steps):
        ref.step()
    u_ref = ref.displacement()
    del ref
    out = []
    for tol in tolerances:
        sim = Simulation(model, rb, settings("float32", tol, 10000), device=device)
        st = [sim.step() for _ in range(steps)]
        err = float(np.linalg.norm(sim.displacement() - u_ref) / np.linalg.norm(u_ref))
        # the first step includes kernel loading: time the rest
        walls = [s.wall_s for s in st[1:]] or [st[0].wall_s]
        out.append(record(
            "bench_tolerance", device=device, elements=model.mesh.n_elements, dofs=3 * model.mesh.n_nodes,
            steps_per_s=1.0 / float(np.median(walls)),
            iterations=float(np.median([s.cg_iterations for s in st])), error=err,
            error_measure="rel_l2_u_vs_float64_ref", peak_memory_bytes=None, command=command, n=n, tolerance=tol,
            error_steps=steps, precision="float32"))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--sizes", type=int, nargs="*", default=None, help="grid sizes n (n^3 elements)")
    p.add_argument("--steps", type=int, default=5, help="timed steps per size")
    p.add_argument("--error-steps", type=int, default=3, help="steps compared with the float64 reference")
    p.add_argument("--budget-s", type=float, default=60.0, help="CPU: stop after a size that took longer")
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    p.add_argument("--sweep-n", type=int, default=None, help="also sweep PCG tolerances at this size")
    p.add_argument("--sweep-steps", type=int, default=4)
    p.add_argument("--precision", default="float32", choices=("float32", "float64"))
    p.add_argument("--tolerance", type=float, default=None, help="PCG tolerance (default: the scene default)")
    p.add_argument("--preconditioner", nargs="+", default=["multigrid"], choices=("jacobi", "multigrid", "amg"),
                   help="each given one is measured at every size")
    args = p.parse_args(argv)
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    if args.device == "cuda" and not wp.is_cuda_available():
        print("bench_step: no CUDA device here", file=sys.stderr)
        return 2
    device = "cuda:0" if args.device == "cuda" else "cpu"
    sizes = args.sizes or ([8, 16, 32, 50, 64, 80, 100] if args.device == "cuda" else [8, 12, 16, 20, 24, 32])
    command = command_line("benchmarks.bench_step", argv)
    print(f"{'n':>4} {'precond':>9} {'elements':>9} {'steps/s':>8} {'CG it':>6} {'it [ms]':>8} {'floor [ms]':>10} "
          f"{'rel err':>8} {'B/elem':>7} {'setup s':>7}")
    for n in sizes:
        t0 = time.perf_counter()
        for pre in args.preconditioner:
            rec = run_size(n, device, args.steps, args.error_steps, args.precision, args.tolerance, command, pre)
            append_records(args.out, [rec])
            err = f"{rec['error']:.1e}" if rec["error"] is not None else "-"
            print(f"{n:>4} {pre:>9} {rec['elements']:>9} {rec['steps_per_s']:>8.2f} {rec['iterations']:>6.0f} "
                  f"{1e3 * rec['cg_iteration_s']:>8.3f} {1e3 * rec['cg_iteration_floor_s']:>10.4f} {err:>8} "
                  f"{rec['bytes_per_element']:>7.0f} {rec['setup_s']:>7.2f}", flush=True)
        if device == "cpu" and time.perf_counter() - t0 > args.budget_s:
            break
    if args.sweep_n:
        print(f"\nspeed vs error at n = {args.sweep_n} ({args.sweep_steps} steps):")
        print(f"{'tol':>8} {'steps/s':>8} {'CG it':>6} {'rel err':>8}")
        for rec in tolerance_sweep(args.sweep_n, device, (1e-2, 1e-3, 1e-4, 1e-5, 1e-6), args.sweep_steps, command):
            append_records(args.out, [rec])
            print(f"{rec['tolerance']:>8.0e} {rec['steps_per_s']:>8.2f} {rec['iterations']:>6.0f} "
                  f"{rec['error']:>8.1e}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
