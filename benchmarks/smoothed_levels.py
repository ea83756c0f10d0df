"""A scene run with the geometric multigrid's prolongations smoothed on some levels only (CPU, a diagnostic).

    python -m benchmarks.smoothed_levels workflows/scenes/steak_cut.yaml /tmp/sm/steak_cut_fine fine
    python -m benchmarks.smoothed_levels workflows/scenes/steak.yaml /tmp/sm/steak_fine fine

MODE: ``fine`` smooths the fine transfer only (P_s = (I - omega D^-1 A) P from the fine level to level 1, the
coarse levels trilinear), ``coarse`` the transfers below level 1 only, ``all`` every one (the scene key
``solver.multigrid_smoothing: on``), ``off`` none (the default). It runs ``hexcut run`` with
simulate.multigrid's build_hierarchy and galerkin_levels wrapped to that effect; a cut's patch keeps each
level's smoothing (simulate.hierarchy_patch). Compare the runs' total CG iterations in their report.json
(``summary.total_cg_iterations``). A diagnostic, no record written: what it found is in benchmarks/RESULTS.md,
"Where a crack's iterations come from".
"""

from __future__ import annotations

import sys

import simulate.multigrid as multigrid
import simulate.simulation as simulation

MODES = ("fine", "coarse", "all", "off")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3 or argv[2] not in MODES:
        print(__doc__)
        return 2
    scene, out, mode = argv
    levels, build = multigrid.galerkin_levels, multigrid.build_hierarchy

    def galerkin_levels(level, A, coarsest_nodes, max_levels, smoothing_weights=None):
        if mode == "coarse" and smoothing_weights is None:
            smoothing_weights = ()  # omega by power iteration on every coarse level
        if mode == "fine":
            smoothing_weights = None
        return levels(level, A, coarsest_nodes, max_levels, smoothing_weights)

    def build_hierarchy(*args, smooth=False, **kwargs):
        return build(*args, smooth=mode in ("all", "fine"), **kwargs)

    multigrid.galerkin_levels = galerkin_levels
    simulation.build_hierarchy = build_hierarchy
    try:
        from pipeline.cli import main as hexcut

        return hexcut(["run", scene, "--out", out, "--no-progress", "--force"])
    finally:
        multigrid.galerkin_levels, simulation.build_hierarchy = levels, build


if __name__ == "__main__":
    sys.exit(main())
