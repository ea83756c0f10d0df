"""The refined hierarchy's patch timed alone, on the arguments of one cut that refines on contact (issue 14).

    python -m benchmarks.refined_patch_alone --n 80 --faces 1000                 # CPU
    python -m benchmarks.refined_patch_alone --n 80 --faces 1000 --device cuda   # the GPU machine's host

One cut of bench_cut's halved octree (benchmarks.profile_cut, not profiled) is made, the arguments its simulation
hands simulate.refined_hierarchy_patch.patch_refined_hierarchy are kept, and the patch is timed again ``--repeat``
times on its own (in a cut it runs on a thread beside the device's set-up). Shows how much the host weighs: the
same patch took 1.45-1.64 s on an H200 machine's host and ~0.7 s on the 2-core CPU machine (benchmarks/RESULTS.md,
"Level 1 of a refinement's patch summed with P read locally"). A diagnostic, no record written.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import simulate.simulation as simulation
from benchmarks import profile_cut


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=80, help="bench_cut's halved octree of edge n")
    p.add_argument("--faces", type=int, default=1000, help="faces the blade cuts (about)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args(argv)
    captured = []
    patch = simulation.patch_refined_hierarchy

    def keeping(*a, **k):
        captured.append((a, k))
        return patch(*a, **k)

    simulation.patch_refined_hierarchy = keeping
    try:
        with tempfile.TemporaryDirectory() as tmp:  # profile_cut's record is not this diagnostic's
            profile_cut.main(["--n", str(args.n), "--faces", str(args.faces), "--no-profile", "--body", "octree",
                              "--device", args.device, "--out", str(Path(tmp) / "records.jsonl")])
    finally:
        simulation.patch_refined_hierarchy = patch
    if not captured:
        print("the cut refined nothing (or its hierarchy was built anew): no patch to time")
        return 1
    a, k = captured[0]
    seconds = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        patch(*a, **k)
        seconds.append(time.perf_counter() - start)
    print("refined patch alone, s:", " ".join(f"{s:.3f}" for s in seconds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
