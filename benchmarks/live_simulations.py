"""How many Simulations are alive at each step of a scene's run, the collector off (a diagnostic; no record).

    python -m benchmarks.live_simulations steak_cut /tmp/out/live/steak_cut [cpu|cuda]

Runs the scene's preprocess, mesh and simulate stages with the cyclic collector off during the simulation, and
counts the Simulations still alive (a WeakSet) as each step starts. A cut replaces the run's Simulation; a count
above 1 means the one before outlived the cut (a reference cycle, or a reference kept past it).
"""

from __future__ import annotations

import gc
import shutil
import sys
import weakref
from pathlib import Path


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (2, 3):
        print(__doc__)
        return 2
    scene, out, device = (*argv, "cpu")[:3]
    run = Path(out) / "run"
    shutil.rmtree(run, ignore_errors=True)  # stages up to date would skip the run
    import simulate.simulation as simulation
    from pipeline.cli import main as hexcut

    alive: weakref.WeakSet = weakref.WeakSet()
    counts: list[int] = []
    init, step = simulation.Simulation.__init__, simulation.Simulation.step

    def tracked(self, *args, **kwargs):
        init(self, *args, **kwargs)
        alive.add(self)

    def counted(self):
        counts.append(len(alive))
        return step(self)

    simulation.Simulation.__init__, simulation.Simulation.step = tracked, counted
    try:
        for stage in ("preprocess", "mesh"):
            if rc := hexcut([stage, f"workflows/scenes/{scene}.yaml", "--out", str(run)]):
                return rc
        gc.collect()
        gc.disable()
        try:
            rc = hexcut(["simulate", f"workflows/scenes/{scene}.yaml", "--out", str(run), "--device", device,
                         "--no-progress"])
        finally:
            gc.enable()
    finally:
        simulation.Simulation.__init__, simulation.Simulation.step = init, step
    print(f"{scene}: rc {rc}, {len(counts)} steps, most Simulations alive at a step's start {max(counts, default=0)}, "
          f"steps with more than one {sum(c > 1 for c in counts)}")
    return rc


if __name__ == "__main__":
    sys.exit(main())
