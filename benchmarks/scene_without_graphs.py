"""A scene's preprocess, mesh and simulate stages on CUDA with the CUDA graphs as the solver captures them, or
with none (GPU, a diagnostic; no record written).

    python3 -m benchmarks.scene_without_graphs graphs steak_cut /tmp/out/graphs/steak_cut
    python3 -m benchmarks.scene_without_graphs none steak_cut /tmp/out/none/steak_cut

``none`` launches every multigrid cycle and deflation apply directly (simulate.preconditioner.run_as_graph) and
every block of PCG iterations too (simulate.kernels.pcg.PCG._advance). Then ``python3 -m
benchmarks.scene_summary OUT/results.h5`` gives the steps/s. What it found is in benchmarks/RESULTS.md, "What a
step right after a cut pays on the GPU".
"""

from __future__ import annotations

import sys

MODES = ("graphs", "none")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 3 or argv[0] not in MODES:
        print(__doc__)
        return 2
    mode, scene, out = argv
    if mode == "none":
        import simulate.deflation as deflation
        import simulate.kernels.pcg as pcg
        import simulate.preconditioner as preconditioner

        def direct(device, graphs, cycle, r, z):
            cycle(r, z)

        preconditioner.run_as_graph = direct
        deflation.run_as_graph = direct
        pcg.PCG._advance = lambda self, apply, precond, x, count, first: self._iterations(apply, precond, x, count)
    from pipeline.cli import main as hexcut

    for stage in ("preprocess", "mesh", "simulate"):
        extra = ["--device", "cuda", "--no-progress"] if stage == "simulate" else []
        rc = hexcut([stage, f"workflows/scenes/{scene}.yaml", "--out", out] + extra)
        if rc:
            return rc
    return 0


if __name__ == "__main__":
    sys.exit(main())
