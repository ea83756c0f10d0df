"""What a step right after a cut spends beyond a step without one, unprofiled (a diagnostic; no record written).

    python3 -m benchmarks.step_after_cut_timing steak_cut /tmp/out/timing/steak_cut [cuda|cpu]
        [--first-solve-eager] [--eager-cycles]

Runs the scene's preprocess, mesh and simulate stages with light wrappers, no profiler: per step its wall time,
CG iterations, the time spent recording graphs (simulate.captures.captured, the device synchronised around each)
and how many there were, the first replay of each graph (its upload; synchronised too), the time in
Simulation._preconditioner (a cycle made when a step first asks for it), the launches made one by one outside a
capture and those recorded into one. Two options change what is recorded, to compare:
``--first-solve-eager`` launches a PCG's first solve's iteration blocks one by one (recorded from its second
solve on; the code records them in the first, a Simulation's first step), ``--eager-cycles`` runs a
cycle that has no graph yet as it is (a Simulation's first step then records nothing). The first
step a Simulation takes is the one right after a cut (its graphs are recorded then). Prints the medians of each
kind of step and writes ``steps.json``. benchmarks.step_after_cut_profile says where the Python time goes;
this says how much of the step it is, at full speed.
"""

from __future__ import annotations

import json
import shutil
import statistics
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    first_eager, eager_cycles = "--first-solve-eager" in argv, "--eager-cycles" in argv  # an A/B of the recordings
    argv = [a for a in argv if a not in ("--first-solve-eager", "--eager-cycles")]
    if len(argv) not in (2, 3):
        print(__doc__)
        return 2
    scene, out, device = (*argv, "cuda")[:3]
    out = Path(out)
    shutil.rmtree(out / "run", ignore_errors=True)  # stages up to date would skip the run
    out.mkdir(parents=True, exist_ok=True)
    import warp as wp

    import simulate.captures as captures
    import simulate.simulation as simulation
    from pipeline.cli import main as hexcut

    now = {"record_s": 0.0, "records": 0, "eager": 0, "recorded": 0, "cycle_s": 0.0, "first_replay_s": 0.0,
           "first_replays": 0}
    captured, launch, step = captures.captured, wp.launch, simulation.Simulation.step
    replay, made = wp.capture_launch, simulation.Simulation._preconditioner
    replayed: set[int] = set()

    def timed_replay(graph, *args, **kwargs):  # a graph's first launch uploads it: timed, device synchronised
        if id(graph) in replayed:
            return replay(graph, *args, **kwargs)
        replayed.add(id(graph))
        wp.synchronize()
        started = time.perf_counter()
        try:
            return replay(graph, *args, **kwargs)
        finally:
            wp.synchronize()
            now["first_replay_s"] += time.perf_counter() - started
            now["first_replays"] += 1

    def timed_cycle(self, *args, **kwargs):  # the cycle of a precision, made when a step first asks for it
        started = time.perf_counter()
        try:
            return made(self, *args, **kwargs)
        finally:
            now["cycle_s"] += time.perf_counter() - started

    def timed_capture(dev, launches):
        wp.synchronize_device(dev)
        started = time.perf_counter()
        try:
            return captured(dev, launches)
        finally:
            wp.synchronize_device(dev)
            now["record_s"] += time.perf_counter() - started
            now["records"] += 1

    def counted_launch(*args, **kwargs):
        dev = kwargs.get("device")
        capturing = dev is not None and wp.get_device(dev).is_capturing
        now["recorded" if capturing else "eager"] += 1
        return launch(*args, **kwargs)

    seen: set[int] = set()
    steps: list[dict] = []

    def timed_step(self):
        first = id(self) not in seen
        seen.add(id(self))
        for key in now:
            now[key] = 0.0 if key.endswith("_s") else 0
        started = time.perf_counter()
        stats = step(self)
        steps.append({"step": stats.step, "first": first, "wall_s": time.perf_counter() - started,
                      "cg_iterations": stats.cg_iterations, **now})
        return stats

    # the modules call captured() and wp.launch by these names at call time
    for module in [m for m in list(sys.modules.values()) if getattr(m, "captured", None) is captured]:
        module.captured = timed_capture
    captures.captured = timed_capture
    import simulate.kernels.pcg as pcg
    import simulate.preconditioner as preconditioner

    advance, run_as_graph = pcg.PCG._advance, preconditioner.run_as_graph
    solves: dict[int, int] = {}  # per PCG object, the solves begun (a solve's first block has first=True)

    def first_solve_eager(self, apply, precond, x, count, first):
        if first:
            solves[id(self)] = solves.get(id(self), 0) + 1
        if solves.get(id(self)) == 1:  # this object's first solve: its blocks launched one by one
            self._iterations(apply, precond, x, count)
            return
        advance(self, apply, precond, x, count, first)

    def eager_cycle(dev, graphs, cycle, r, z):
        if not graphs and not dev.is_capturing:  # no graph recorded for this cycle yet: run it as it is
            cycle(r, z)
            return
        run_as_graph(dev, graphs, cycle, r, z)

    if first_eager:
        pcg.PCG._advance = first_solve_eager
    users = [m for m in list(sys.modules.values()) if getattr(m, "run_as_graph", None) is run_as_graph]
    if eager_cycles:  # every module that calls it by name (the cycles, the deflation's wrapper, AMG's)
        for module in users:
            module.run_as_graph = eager_cycle
    wp.launch, wp.capture_launch = counted_launch, timed_replay
    simulation.Simulation.step, simulation.Simulation._preconditioner = timed_step, timed_cycle
    try:
        for stage in ("preprocess", "mesh", "simulate"):
            extra = ["--device", device, "--no-progress"] if stage == "simulate" else []
            rc = hexcut([stage, f"workflows/scenes/{scene}.yaml", "--out", str(out / "run")] + extra)
            if rc:
                return rc
    finally:
        wp.launch, wp.capture_launch = launch, replay
        pcg.PCG._advance = advance
        for module in users:
            module.run_as_graph = run_as_graph
        simulation.Simulation.step, simulation.Simulation._preconditioner = step, made
    (out / "steps.json").write_text(json.dumps(steps, indent=1))
    for first, name in ((True, "right after a cut (a Simulation's first)"), (False, "the others")):
        mine = [s for s in steps[1:] if s["first"] == first]  # the run's first step compiles: left out
        if not mine:
            continue
        med = {k: statistics.median(s[k] for s in mine) for k in mine[0] if k not in ("step", "first")}
        print(f"{scene} {name}: {len(mine)} steps, median {1e3 * med['wall_s']:.1f} ms, "
              f"{med['cg_iterations']:.0f} CG, recording {1e3 * med['record_s']:.1f} ms in {med['records']:.0f} "
              f"graphs, first replays {1e3 * med['first_replay_s']:.1f} ms ({med['first_replays']:.0f}), "
              f"preconditioner asked for {1e3 * med['cycle_s']:.1f} ms, {med['eager']:.0f} launches one by one, "
              f"{med['recorded']:.0f} recorded")
    return 0


if __name__ == "__main__":
    sys.exit(main())
