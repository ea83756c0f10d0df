"""What a step right after a cut spends beyond a step without one, unprofiled (a diagnostic; no record written).

    python3 -m benchmarks.step_after_cut_timing steak_cut /tmp/out/timing/steak_cut [cuda|cpu]

Runs the scene's preprocess, mesh and simulate stages with light wrappers, no profiler: per step its wall time,
CG iterations, the time spent recording graphs (simulate.captures.captured, the device synchronised around each)
and how many there were, the launches made one by one outside a capture and those recorded into one. The first
step a Simulation takes is the one right after a cut (its graphs are recorded then). Prints the medians of each
kind of step and writes ``steps.json``. benchmarks.step_after_cut_profile says where the Python time goes;
this says how much of the step it is, at full speed.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (2, 3):
        print(__doc__)
        return 2
    scene, out, device = (*argv, "cuda")[:3]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    import warp as wp

    import simulate.captures as captures
    import simulate.simulation as simulation
    from pipeline.cli import main as hexcut

    now = {"record_s": 0.0, "records": 0, "eager": 0, "recorded": 0}
    captured, launch, step = captures.captured, wp.launch, simulation.Simulation.step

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
            now[key] = 0 if key != "record_s" else 0.0
        started = time.perf_counter()
        stats = step(self)
        steps.append({"step": stats.step, "first": first, "wall_s": time.perf_counter() - started,
                      "cg_iterations": stats.cg_iterations, **now})
        return stats

    # the modules call captured() and wp.launch by these names at call time
    for module in [m for m in list(sys.modules.values()) if getattr(m, "captured", None) is captured]:
        module.captured = timed_capture
    captures.captured = timed_capture
    wp.launch = counted_launch
    simulation.Simulation.step = timed_step
    try:
        for stage in ("preprocess", "mesh", "simulate"):
            extra = ["--device", device, "--no-progress"] if stage == "simulate" else []
            rc = hexcut([stage, f"workflows/scenes/{scene}.yaml", "--out", str(out / "run")] + extra)
            if rc:
                return rc
    finally:
        wp.launch, simulation.Simulation.step = launch, step
    (out / "steps.json").write_text(json.dumps(steps, indent=1))
    for first, name in ((True, "right after a cut (a Simulation's first)"), (False, "the others")):
        mine = [s for s in steps[1:] if s["first"] == first]  # the run's first step compiles: left out
        if not mine:
            continue
        med = {k: statistics.median(s[k] for s in mine) for k in ("wall_s", "cg_iterations", "record_s",
                                                                   "records", "eager", "recorded")}
        print(f"{scene} {name}: {len(mine)} steps, median {1e3 * med['wall_s']:.1f} ms, "
              f"{med['cg_iterations']:.0f} CG, recording {1e3 * med['record_s']:.1f} ms in {med['records']:.0f} "
              f"graphs, {med['eager']:.0f} launches one by one, {med['recorded']:.0f} recorded")
    return 0


if __name__ == "__main__":
    sys.exit(main())
