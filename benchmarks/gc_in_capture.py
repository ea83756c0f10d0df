"""A scene's preprocess, mesh and simulate stages on CUDA with Python's garbage collector run inside every CUDA
graph capture that leaves it on (GPU, a diagnostic; no record written).

    python3 -m benchmarks.gc_in_capture steak_cut /tmp/out/gc/steak_cut

What the collector may do at any moment, done where it would hurt: a collection inside a capture frees what
earlier solvers left in reference cycles. simulate.captures holds the collector off while recording, so with it the
forced collections find it off and skip. The test of simulate.captures' suspected cause of CUDA error
901: run at 1d291c4 on an H200, 104 captures each ran a collection (21,763 objects freed) and the run
finished; forced collections did not bring the error about (benchmarks/RESULTS.md, "CUDA error 901: the
collector not borne out"). Prints how many captures ran a collection and how many objects those freed.
"""

from __future__ import annotations

import gc
import sys


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__)
        return 2
    scene, out = argv
    import warp as wp

    counts = {"captures": 0, "collected in": 0, "objects": 0}
    enter = wp.ScopedCapture.__enter__

    def entered(self):
        capture = enter(self)
        counts["captures"] += 1
        if gc.isenabled():
            counts["collected in"] += 1
            counts["objects"] += gc.collect()
        return capture

    wp.ScopedCapture.__enter__ = entered
    from pipeline.cli import main as hexcut

    rc = 0
    for stage in ("preprocess", "mesh", "simulate"):
        extra = ["--device", "cuda", "--no-progress"] if stage == "simulate" else []
        rc = hexcut([stage, f"workflows/scenes/{scene}.yaml", "--out", out] + extra)
        if rc:
            break
    print(f"gc_in_capture {scene}: rc {rc}; captures {counts['captures']}, a collection inside "
          f"{counts['collected in']} of them, {counts['objects']} objects freed")
    return rc


if __name__ == "__main__":
    sys.exit(main())
