"""Where a multigrid PCG iteration spends its time, on one device (the bench_step scene).

    python -m benchmarks.profile_multigrid --device cuda --n 100

Times (median of 20, synchronised) the fine operator product, one V-cycle launched from Python, the
same V-cycle replayed as a captured CUDA graph, and each level's parts; prints whether the PCG's
iteration blocks were captured. Writes one record per run through benchmarks.records.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from benchmarks.bench_step import boundary, settings, steak_block
from benchmarks.records import append_records, command_line, record
from simulate.simulation import Simulation

HERE = Path(__file__).resolve().parent


def _median_time(fn, device, repeats: int = 20) -> float:
    fn()
    wp.synchronize_device(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def profile(n: int, device: str, precision: str = "float32") -> dict:
    model = steak_block(n)
    sim = Simulation(model, boundary(model), settings(precision, 1e-6, 10000, "multigrid"), device=device)
    steps = [sim.step() for _ in range(3)]
    dev = sim.device
    cycle = sim.preconditioner()
    cycle = getattr(cycle, "inner", cycle)  # the multigrid cycle inside a deflation, where there is one
    fine = cycle.levels[0]
    rng = np.random.default_rng(0)
    vec3 = fine.b.dtype
    r = wp.array(rng.standard_normal((fine.n, 3)).astype(cycle.np_dtype), dtype=vec3, device=dev)
    z = wp.zeros_like(r)
    out = {"fine_product_s": _median_time(lambda: fine.operator.apply(r, z), dev),
           "cycle_launched_s": _median_time(lambda: cycle.apply(r, z), dev)}
    if dev.is_cuda:
        with wp.ScopedCapture(device=dev, force_module_load=False) as capture:
            cycle.apply(r, z)
        out["cycle_graph_s"] = _median_time(lambda: wp.capture_launch(capture.graph), dev)
    for i, level in enumerate(cycle.levels[1:], start=1):
        out[f"level{i}_product_s"] = _median_time(lambda lv=level: lv.operator.apply(lv.x, lv.r), dev)
    rec = record(
        "profile_multigrid", device=device, elements=model.mesh.n_elements, dofs=3 * model.mesh.n_nodes,
        steps_per_s=1.0 / float(np.median([s.wall_s for s in steps[1:]])),
        iterations=float(np.median([s.cg_iterations for s in steps])), error=None, error_measure=None,
        peak_memory_bytes=None, command=command_line("benchmarks.profile_multigrid", None), n=n,
        precision=precision, levels=sim.hierarchy.level_nodes(), capture_failures=sim.capture_failures, **out)
    return rec


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--n", type=int, nargs="+", default=[16])
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    args = p.parse_args(argv)
    wp.config.quiet = True
    device = "cuda:0" if args.device == "cuda" else "cpu"
    for n in args.n:
        rec = profile(n, device)
        append_records(args.out, [rec])
        print(f"n={n} elements={rec['elements']} levels={rec['levels']} steps/s={rec['steps_per_s']:.2f} "
              f"CG it={rec['iterations']:.0f}")
        print(f"  capture failures: {rec['capture_failures'][:2] or 'none'}")
        for k, v in rec.items():
            if k.endswith("_s") and k != "steps_per_s":
                print(f"  {k:22s} {1e3 * v:9.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
