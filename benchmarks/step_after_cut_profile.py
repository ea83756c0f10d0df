"""Where a step right after a cut spends its time on the GPU (a diagnostic; no record written).

    python3 -m benchmarks.step_after_cut_profile steak_cut /tmp/out/profile/steak_cut [cuda|cpu]

Runs the scene's preprocess, mesh and simulate stages on CUDA with Simulation.step profiled (cProfile), the
first step a Simulation takes (the one right after a cut: its graphs are recorded then) in one profile and
every other step in another. Writes ``first.txt`` and ``later.txt`` (the top functions by own and by
cumulative time, per step) and ``steps.json`` (each step's wall time, CG iterations and which profile had it).
cProfile adds its own cost to every Python call, so the times are for where it goes, not for how long a step
takes (benchmarks.scene_summary gives that, unprofiled).
"""

from __future__ import annotations

import cProfile
import io
import json
import pstats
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
    import simulate.simulation as simulation
    from pipeline.cli import main as hexcut

    profiles = {"first": cProfile.Profile(), "later": cProfile.Profile()}
    counts = {"first": 0, "later": 0}
    stepped: set[int] = set()
    steps: list[dict] = []
    step = simulation.Simulation.step

    def profiled(self):
        which = "later" if id(self) in stepped else "first"
        stepped.add(id(self))
        counts[which] += 1
        start = time.perf_counter()
        profiles[which].enable()
        try:
            stats = step(self)
        finally:
            profiles[which].disable()
        steps.append({"step": stats.step, "profile": which, "wall_s": time.perf_counter() - start,
                      "cg_iterations": stats.cg_iterations})
        return stats

    simulation.Simulation.step = profiled
    for stage in ("preprocess", "mesh", "simulate"):
        extra = ["--device", device, "--no-progress"] if stage == "simulate" else []
        rc = hexcut([stage, f"workflows/scenes/{scene}.yaml", "--out", str(out / "run")] + extra)
        if rc:
            return rc
    for which, profile in profiles.items():
        text = io.StringIO()
        text.write(f"# {scene}: {counts[which]} steps in this profile\n")
        for key in ("tottime", "cumulative"):
            stats = pstats.Stats(profile, stream=text)
            stats.sort_stats(key).print_stats(45)
        (out / f"{which}.txt").write_text(text.getvalue())
    (out / "steps.json").write_text(json.dumps(steps, indent=1))
    for which in profiles:
        mine = [s for s in steps if s["profile"] == which]
        if mine:
            wall = sum(s["wall_s"] for s in mine)
            cg = sum(s["cg_iterations"] for s in mine)
            print(f"{scene} {which}: {len(mine)} steps, {1e3 * wall / len(mine):.1f} ms a step, "
                  f"{1e3 * wall / max(cg, 1):.2f} ms a CG iteration (profiled)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
