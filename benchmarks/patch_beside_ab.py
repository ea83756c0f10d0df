"""Does the hierarchy's patch gain from running beside the device's set-up (simulate.background.Beside), or lose
to the GIL it shares with it? One blade step on bench_cut's body, the patch on its thread (as the code runs) and
run in line instead, alternately, in one process (issue 14):

    python -m benchmarks.patch_beside_ab --device cuda --body octree --n 80 --faces 1000 --repeats 3
    python -m benchmarks.patch_beside_ab --device cuda --scene steak_cut --repeats 3 [--scene-out DIR]

Prints and records (``cut_update``, field ``patch``: beside / in_line) the update's parts. ``--scene``: the
scene's run instead (its preprocess, mesh and simulate stages, the simulate stage run anew each time), printing
the medians of its cuts' parts from results.h5 (no record: benchmarks.scene_summary makes those); its rounds
add ``beside_5ms``, the patch beside with the switch interval at CPython's 5 ms (simulate.background).
"""

from __future__ import annotations

import argparse
import sys
import time

import warp as wp

import simulate.simulation as simulation
from benchmarks.bench_cut import HERE, measure, step_medians
from benchmarks.records import append_records, command_line, record
from simulate.background import Beside


class InLine:
    """Beside's interface, the work done at once on the caller's thread."""

    def __init__(self, fn, *args):
        started = time.perf_counter()
        self._result = fn(*args)
        self.seconds = time.perf_counter() - started

    def result(self):
        return self._result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--body", default="octree", choices=("block", "octree"))
    p.add_argument("--n", type=int, default=40)
    p.add_argument("--faces", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(HERE / "results.jsonl"))
    p.add_argument("--scene", help="a scene of workflows/scenes with blades, run whole instead of bench_cut's body")
    p.add_argument("--scene-out", default="/tmp/hexcut_patch_beside_ab", help="where --scene's runs go")
    args = p.parse_args(argv)
    wp.config.quiet = True
    device = "cuda:0" if args.device == "cuda" else "cpu"
    if args.scene:
        return _scene_ab(args.scene, args.scene_out, args.device, args.repeats)
    print(f"{'patch':>8} {'update ms':>10} {'refine':>8} {'rebuild':>8} {'hierarchy':>10}")
    for _ in range(args.repeats):
        for mode, runner in (("beside", Beside), ("in_line", InLine)):
            simulation.Beside = runner  # the simulation's set-up only (the stepper's faces stay beside)
            model, ev, _, after, _ = measure(args.n, args.faces, 1, device, "float32", body=args.body)
            t_after, cg_after = step_medians(after)
            update = ev.find_ms + ev.refine_ms + ev.clone_ms + ev.rebuild_ms
            print(f"{mode:>8} {update:>10.1f} {ev.refine_ms:>8.1f} {ev.rebuild_ms:>8.1f} {ev.hierarchy_ms:>10.1f}",
                  flush=True)
            append_records(args.out, [record(
                "cut_update", device=device, elements=model.mesh.n_elements, dofs=3 * ev.nodes, steps_per_s=1 / t_after,
                iterations=cg_after, error=None, error_measure=None, peak_memory_bytes=None,
                command=command_line("benchmarks.patch_beside_ab", argv), n=args.n, faces_cut=ev.faces_cut,
                nodes_cloned=ev.nodes_cloned, update_ms=update, find_ms=ev.find_ms, refine_ms=ev.refine_ms,
                clone_ms=ev.clone_ms, rebuild_ms=ev.rebuild_ms, hierarchy_ms=ev.hierarchy_ms,
                preconditioner_ms=ev.preconditioner_ms, body=args.body, patch=mode,
                elements_refined=ev.elements_refined, elements_after=ev.elements)])
    simulation.Beside = Beside
    return 0


def _scene_ab(scene: str, out: str, device: str, repeats: int) -> int:
    """The scene's run with the patch beside and in line, alternately: its cuts' medians per part (ms)."""
    import h5py
    import numpy as np

    from pipeline.cli import main as hexcut

    import simulate.background as background

    own_interval = background.SWITCH_INTERVAL_S
    try:
        for _ in range(repeats):
            # beside_5ms: the patch beside with the interpreter's switch interval left at CPython's 5 ms
            for mode, runner in (("beside", Beside), ("beside_5ms", Beside), ("in_line", InLine)):
                simulation.Beside = runner
                background.SWITCH_INTERVAL_S = 0.005 if mode == "beside_5ms" else own_interval
                for stage in ("preprocess", "mesh", "simulate"):
                    extra = ["--device", device, "--no-progress", "--force"] if stage == "simulate" else []
                    if rc := hexcut([stage, f"workflows/scenes/{scene}.yaml", "--out", out] + extra):
                        return rc
                with h5py.File(f"{out}/results.h5", "r") as f:
                    ev = f["topology_events"]
                    parts = {k[:-3]: float(np.median(ev[k][()])) for k in sorted(ev) if k.endswith("_ms")}
                    step_ms = 1e3 * float(np.median(f["series/wall_s"][()]))
                print(f"{scene} {mode:>10}: step median {step_ms:.1f} ms, cut parts (median ms) "
                      + ", ".join(f"{k} {v:.1f}" for k, v in parts.items()), flush=True)
    finally:
        simulation.Beside = Beside
        background.SWITCH_INTERVAL_S = own_interval
    return 0


if __name__ == "__main__":
    sys.exit(main())
