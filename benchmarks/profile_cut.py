"""Where one cut's update spends its time: cProfile of CuttingStepper.cut on bench_cut's body and blade (issue 14).

    python -m benchmarks.profile_cut --n 100 --faces 1000            # 1M elements, CPU
    python -m benchmarks.profile_cut --n 46 --faces 1000 --device cuda
    python -m benchmarks.profile_cut --n 100 --faces 1000 --no-profile       # the cut timed alone
    python -m benchmarks.profile_cut --n 100 --stats cut.pstats              # the profile kept for pstats
    python -m benchmarks.profile_cut --n 64 --body octree --device cuda      # refined on contact first

The simulation of the uncut block is made first, with its cycle as its first step makes it (not profiled), then
one cut is made and profiled: find, clone, the boundary resolved again, the state grown, the simulation of the cut
model with its hierarchy patched and its cycle spliced from the one before. ``--body octree`` (bench_cut's
halved octree): the blade crosses coarse elements, so the cut refines them first (refine) and the simulation is
made for the refined mesh, its hierarchy patched from the one before. Prints the update's parts
(TopologyEvent), the functions by cumulative time and the callees of the rebuild's main functions. Writes one
``cut_profile`` record with the parts.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from benchmarks.bench_cut import halved_octree, layered_block, square_blade
from benchmarks.records import append_records, command_line, record
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection
from simulate.cut_stepper import CuttingStepper
from simulate.settings import SolverSettings

HERE = Path(__file__).resolve().parent
CALLEES = ("continued_after_cut|continued_after_refinement|simulation.py:.*__init__|_carried_over|patch_hierarchy|"
           "patch_refined_hierarchy|refinement.py:.*refine|preconditioner.py:.*__init__")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=46, help="block edge n (n^3 elements)")
    p.add_argument("--faces", type=int, default=1000, help="faces the blade cuts (about)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--body", default="block", choices=("block", "octree"),
                   help="voxel grid, or an octree the cut refines on contact (bench_cut's bodies)")
    p.add_argument("--top", type=int, default=40, help="functions listed by cumulative time")
    p.add_argument("--no-cycle-before", action="store_true",
                   help="cut before the run's first cycle is made (as a cut before the first step: nothing to "
                        "splice the cycle after the cut from)")
    p.add_argument("--no-profile", action="store_true",
                   help="time the cut alone, without cProfile (whose overhead is in the profiled figure)")
    p.add_argument("--stats", type=Path, default=None,
                   help="also write the profile's pstats here (read with pstats.Stats(path): callers, callees)")
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    args = p.parse_args(argv)
    wp.config.quiet = True
    device = "cuda:0" if args.device == "cuda" else "cpu"
    model = layered_block(args.n) if args.body == "block" else halved_octree(args.n)
    held = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", corotational=True, dt=1e-3, steps=2, precision="float32",
                              preconditioner="multigrid")
    blade = square_blade(args.n, args.faces)
    run = CuttingStepper(model, held, settings, lambda t0, t1: blade, device=device)
    if not args.no_cycle_before:
        run.simulation.preconditioner()  # made as the first step makes it: the cut's cycle splices from it
    profile = None if args.no_profile else cProfile.Profile()
    start = time.perf_counter()
    if profile is not None:
        profile.enable()
    event = run.cut(0.0, settings.dt)
    if device != "cpu":
        wp.synchronize_device(device)
    if profile is not None:
        profile.disable()
    total_ms = 1e3 * (time.perf_counter() - start)
    print(f"{model.mesh.n_elements} elements, {event.faces_cut} faces cut, {event.nodes_cloned} clones: "
          f"{total_ms:.0f} ms ({'not ' if profile is None else ''}profiled): find {event.find_ms:.0f}, refine "
          f"{event.refine_ms:.0f} ({event.elements_refined} elements), clone "
          f"{event.clone_ms:.0f}, rebuild {event.rebuild_ms:.0f} (hierarchy {event.hierarchy_ms:.0f}, cycle "
          f"{event.preconditioner_ms:.0f})")
    if profile is not None:
        text = io.StringIO()
        stats = pstats.Stats(profile, stream=text).sort_stats("cumulative")
        stats.print_stats(args.top)
        stats.print_callees(CALLEES)
        if args.stats is not None:
            stats.dump_stats(args.stats)
        print(text.getvalue())
    append_records(args.out, [record(
        "cut_profile", device=device, elements=model.mesh.n_elements, dofs=3 * event.nodes, steps_per_s=None,
        iterations=None, error=None, error_measure=None, peak_memory_bytes=None,
        command=command_line("benchmarks.profile_cut", argv), n=args.n, faces_cut=event.faces_cut,
        nodes_cloned=event.nodes_cloned, update_ms=total_ms, find_ms=event.find_ms, clone_ms=event.clone_ms,
        rebuild_ms=event.rebuild_ms, hierarchy_ms=event.hierarchy_ms, preconditioner_ms=event.preconditioner_ms,
        profiled=profile is not None, nodes_before=int(np.asarray(model.mesh.n_nodes)),
        cycle_before=not args.no_cycle_before, body=args.body, refine_ms=event.refine_ms,
        elements_refined=event.elements_refined, elements_after=event.elements)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
