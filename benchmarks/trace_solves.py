"""How fast each float32 solve of a scene's run converges: iterations per decade of residual, by step ranges.

    python -m benchmarks.trace_solves workflows/scenes/steak_cut.yaml --out /tmp/trace --ranges 9-20 35-40

Runs the scene through the pipeline (``pipeline run --force``) with a wrapper around
``simulate.kernels.pcg.PCG.solve_reliable`` that records the float64 relative residual at every reliable
update, then prints per solve its iterations and residuals, and per step range the iterations, the decades
of residual they bought (log10 of the first true residual over the last) and the starting residuals.
Separates a preconditioner that converges slowly (many iterations per decade) from a warm start that stopped
helping (a first residual near 1). Float32 scenes only (float64 solves take another path); a diagnostic,
no record written.

``--remake-each-step`` (a scene with blades): before every step from the third, the simulation is made anew
over the same model (``Simulation.continued_after_cut`` with the identity map), as a cut's update would with
nothing cut: a control for whether the update itself spoils the warm start.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field

import numpy as np


@dataclass
class SolveTrace:
    iterations: int = 0
    residuals: list[float] = field(default_factory=list)  #: relative, at the start and after each update


def traced_run(scene: str, out: str, remake_each_step: bool = False) -> list[SolveTrace]:
    """One trace per solve_reliable call of the run, in order (a step that climbs to float64 has fewer)."""
    import simulate.cut_stepper as cut_stepper
    import simulate.kernels.pcg as pcg
    from pipeline.cli import main
    from simulate.boundary import resolve
    from simulate.simulation import Simulation

    traces: list[SolveTrace] = []
    original = pcg.PCG.solve_reliable

    def solve_reliable(self, apply, preconditioner, residual, y, r_high, b_norm, *args, **kwargs):
        trace = SolveTrace()

        def recorded(y_, out_):
            residual(y_, out_)
            trace.residuals.append(float(np.linalg.norm(out_.numpy())) / b_norm)

        result = original(self, apply, preconditioner, recorded, y, r_high, b_norm, *args, **kwargs)
        trace.iterations = result.iterations
        traces.append(trace)
        return result

    step = cut_stepper.CuttingStepper.step

    def remade_step(self):
        if self.simulation.step_index >= 2:
            boundary = resolve(self.model.mesh, self.conditions, self.model.lumped_mass())
            self.simulation = Simulation.continued_after_cut(self.simulation, self.model, boundary,
                                                             np.arange(self.model.mesh.n_nodes))
        return step(self)

    pcg.PCG.solve_reliable = solve_reliable
    if remake_each_step:
        cut_stepper.CuttingStepper.step = remade_step
    try:
        code = main(["run", scene, "--out", out, "--force"])
    finally:
        pcg.PCG.solve_reliable = original
        cut_stepper.CuttingStepper.step = step
    if code:
        raise SystemExit(code)
    return traces


def summary(traces: list[SolveTrace], first: int, last: int) -> str:
    chosen = traces[first - 1:last]
    iterations = sum(t.iterations for t in chosen)
    decades = sum(math.log10(t.residuals[0] / t.residuals[-1]) for t in chosen if t.residuals[-1] > 0)
    starts = [t.residuals[0] for t in chosen]
    rate = iterations / decades if decades > 0 else float("nan")
    return (f"solves {first}-{last}: {iterations} iterations, {decades:.1f} decades, {rate:.2f} per decade, "
            f"starting residual {min(starts):.1e}..{max(starts):.1e}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene")
    p.add_argument("--out", required=True, help="the run's directory (made anew)")
    p.add_argument("--ranges", nargs="*", default=[], help="solve ranges FIRST-LAST, 1-based (one solve a step "
                                                          "where no step climbs to float64)")
    p.add_argument("--remake-each-step", action="store_true", help="make the simulation anew before every step "
                                                                   "(a scene with blades; see above)")
    a = p.parse_args(argv)
    traces = traced_run(a.scene, a.out, a.remake_each_step)
    for i, t in enumerate(traces, 1):
        print(f"solve {i}: {t.iterations} iterations, residuals " + " ".join(f"{r:.1e}" for r in t.residuals))
    for text in a.ranges:
        first, _, last = text.partition("-")
        print(summary(traces, int(first), int(last or first)))
    print(f"{len(traces)} solves, {sum(t.iterations for t in traces)} iterations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
