"""One blade step's topology and solver-state update against the faces it cuts and the body's size (issue 14).

    python -m benchmarks.bench_cut                          # CPU: blocks of 10k and 100k elements
    python -m benchmarks.bench_cut --device cuda --sizes 46 100
    python -m benchmarks.bench_cut --body octree --sizes 32 64    # refined on contact (simulate.refinement)

Body: an n x n x n voxel block (1 cm voxels, two materials in layers, contrast 1e3), held at x-min, dynamic,
co-rotational, float32, multigrid. The blade is a square in the plane x = n/2 (between two voxel columns)
whose side is chosen so that it cuts about ``faces`` faces; it is swept in one step, before the step.
The update is split as the issue asks (find / refine / clone / rebuild), where rebuild is everything
Simulation.continued_after_cut does: the boundary resolved again, the operators and deflation made anew, the
multigrid hierarchy patched (hierarchy_ms: the patch's own time, on a thread beside the rest), the smoother's
bound and the device cycle made (preconditioner_ms), and the remap (remap_ms: the device state grown from the
parent maps, the fields carried over). Refinement is zero on the voxel
grid (``--body block``). ``--body octree`` meshes the
block as an octree (two materials in halves along z, leaves up to 8 voxels, nothing kept fine for the blade):
the blade crosses coarse elements, which the cut refines first (refine_ms; the simulation is then made anew
for the refined mesh, inside rebuild_ms, its hierarchy patched from the one before: refined_hierarchy_patch.
patch_refined_hierarchy).
Then the steps after the cut are timed against the steps before it (medians of ``--steps``,
after one untimed warm-up step); the first step after the cut is among them (it makes its cycle anew).

``--twin`` also steps each scene uncut, in turn with the cut one (so that both see the same load on a shared
machine), and times its steps at the numbers of the steps after the cut: a dynamic run's CG iterations change
with time (17 at the first steps of the 68k octree, 14 by the sixth), so the steps before the cut are not the
same problem as the steps after it.

Records: name ``cut_update``, with update_ms and its parts, faces_cut, nodes_cloned, step_ratio (median step
time after the cut / before it), cg_before and cg_after (median CG iterations; ``iterations`` is cg_after), and
with ``--twin`` step_s_uncut, step_ratio_uncut (after the cut / the uncut twin at the same steps) and cg_uncut.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np
import warp as wp

from benchmarks.records import append_records, command_line, record
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection
from simulate.cut_stepper import CuttingStepper
from simulate.model import Material, Model
from simulate.settings import SolverSettings
from simulate.voxel_mesh import voxel_hex_mesh

HERE = Path(__file__).resolve().parent
H = 0.01


def layered_block(n: int) -> Model:
    labels = np.ones((n, n, n), np.int32)
    labels[:, :, ::4] = 2
    mesh = voxel_hex_mesh(labels, np.full(3, H), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    return Model(mesh, (Material("soft", 1, 1e5, 0.4, 1000.0), Material("stiff", 2, 1e8, 0.3, 1500.0)))


def square_blade(n: int, faces: int) -> np.ndarray:
    """Two triangles in the plane between voxel columns n//2 - 1 and n//2, centred, cutting ~``faces`` faces."""
    side = min(int(round(np.sqrt(faces))), n)
    x0 = (n // 2 - 0.5) * H
    lo = (n - side) / 2 * H - 0.5 * H
    hi = lo + side * H
    a, b, c, d = [x0, lo, lo], [x0, hi, lo], [x0, hi, hi], [x0, lo, hi]
    return np.array([[a, b, c], [a, c, d]], np.float64)


def halved_octree(n: int) -> Model:
    from simulate.octree import octree_hex_mesh

    labels = np.ones((n, n, n), np.int32)
    labels[:, :, n // 2:] = 2
    om = octree_hex_mesh(labels - 1, labels, np.full(3, H), np.zeros(3), np.eye(3), max_level=3)
    return Model(om.mesh, (Material("soft", 1, 1e5, 0.4, 1000.0), Material("stiff", 2, 1e8, 0.3, 1500.0)),
                 constraints=om.constraints)


def measure(n: int, faces: int, steps: int, device: str, precision: str, patch: bool = True,
            smoothing: str = "off", body: str = "block", twin: bool = False):
    """(model, the cut's event, steps before, steps after, twin's steps): each step's (wall s, CG iterations) of
    the steps timed before the cut and after it; ``twin``: the same scene uncut, stepped in turn with the cut one
    (which goes first alternates), its steps at the numbers of the steps after the cut (None: no twin). In turn,
    so that both see the same load on a shared machine: run one after the other, the same uncut scene's median
    step on the CPU changed by 1.3x."""
    model = layered_block(n) if body == "block" else halved_octree(n)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", corotational=True, dt=1e-3, steps=2 * steps + 2,
                              precision=precision, preconditioner="multigrid", multigrid_smoothing=smoothing)
    blade = square_blade(n, faces)
    cut_at = steps + 1  # one untimed warm-up step, steps timed, the cut, steps timed
    run = CuttingStepper(model, bc, settings, lambda t0, t1: blade if abs(t0 - cut_at * 1e-3) < 1e-9 else
                         np.zeros((0, 3, 3)), device=device, patch=patch)
    uncut = CuttingStepper(model, bc, settings, lambda t0, t1: np.zeros((0, 3, 3)), device=device,
                           patch=patch) if twin else None
    before, after, twin_after = [], [], []
    for i in range(2 * steps + 2):
        order = (run, uncut) if i % 2 == 0 else (uncut, run)
        status = {id(r): r.step() for r in order if r is not None}
        for r, st in status.items():
            if not st.converged:
                raise RuntimeError(f"n = {n}, step {st.step}{'' if r == id(run) else ' (uncut)'}: {st.failure}")
        st = status[id(run)]
        if 1 <= i <= steps:
            before.append((st.wall_s, st.cg_iterations))
        elif i > cut_at:
            after.append((st.wall_s, st.cg_iterations))
            if twin:
                st = status[id(uncut)]
                twin_after.append((st.wall_s, st.cg_iterations))
    return model, run.events[0], before, after, (twin_after if twin else None)

def step_medians(steps: list[tuple[float, int]]) -> tuple[float, float]:
    """(median wall s, median CG iterations) of measure's steps."""
    return statistics.median(s[0] for s in steps), statistics.median(s[1] for s in steps)

def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--sizes", type=int, nargs="+", default=[22, 46], help="block edge n (n^3 elements)")
    p.add_argument("--faces", type=int, nargs="+", default=[100, 400], help="faces the blade cuts (about)")
    p.add_argument("--steps", type=int, default=3, help="steps timed before and after the cut")
    p.add_argument("--precision", default="float32", choices=("float32", "float64"))
    p.add_argument("--hierarchy", nargs="+", default=["patched"], choices=("patched", "whole"),
                   help="patch the multigrid hierarchy at the cut, or build it anew (both: compared in one run)")
    p.add_argument("--smoothing", nargs="+", default=["off"], choices=("off", "on"),
                   help="multigrid prolongation smoothing (solver.multigrid_smoothing); several: each in turn")
    p.add_argument("--body", default="block", choices=("block", "octree"),
                   help="voxel grid (no refinement), or an octree the cut refines on contact")
    p.add_argument("--twin", action="store_true",
                   help="also step each scene uncut, in turn with the cut one, and time its steps at the numbers of "
                        "the steps after the cut (step_ratio_uncut: a dynamic run's iterations change with time, so "
                        "the steps before the cut are not the same problem)")
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    args = p.parse_args(argv)
    wp.config.quiet = True
    device = "cuda:0" if args.device == "cuda" else "cpu"
    command = command_line("benchmarks.bench_cut", argv)
    print(f"{'n':>4} {'elements':>9} {'faces':>6} {'clones':>7} {'smoothed':>8} {'hierarchy':>9} {'find ms':>8} "
          f"{'refined':>8} {'refine ms':>9} {'clone ms':>9} "
          f"{'rebuild ms':>11} {'of it: mg':>10} {'cycle':>7} {'remap':>7} {'update ms':>10} {'step s':>8} "
          f"{'after/before':>12} "
          f"{'CG b/a':>7} {'after/uncut':>11}")
    for n, faces, smoothing, how in ((n, f, s, h) for n in args.sizes for f in args.faces for s in args.smoothing
                                     for h in args.hierarchy):
        if faces > n * n:
            continue
        model, ev, before, after, twin_after = measure(n, faces, args.steps, device, args.precision,
                                                       how == "patched", smoothing, args.body, args.twin)
        (t_before, cg_before), (t_after, cg_after) = step_medians(before), step_medians(after)
        twin = {}
        if twin_after is not None:
            t_uncut, cg_uncut = step_medians(twin_after)
            twin = dict(step_s_uncut=t_uncut, step_ratio_uncut=t_after / t_uncut, cg_uncut=cg_uncut)
        update = ev.find_ms + ev.refine_ms + ev.clone_ms + ev.rebuild_ms
        rec = record("cut_update", device=device, elements=model.mesh.n_elements, dofs=3 * ev.nodes,
                     steps_per_s=1.0 / t_after, iterations=cg_after, error=None, error_measure=None,
                     peak_memory_bytes=None, command=command, n=n, faces_cut=ev.faces_cut,
                     nodes_cloned=ev.nodes_cloned, update_ms=update, find_ms=ev.find_ms, refine_ms=ev.refine_ms,
                     clone_ms=ev.clone_ms, rebuild_ms=ev.rebuild_ms, hierarchy_ms=ev.hierarchy_ms,
                     preconditioner_ms=ev.preconditioner_ms, remap_ms=ev.remap_ms, step_s_before=t_before,
                     step_s_after=t_after,
                     step_ratio=t_after / t_before, cg_before=cg_before, cg_after=cg_after,
                     precision=args.precision, hierarchy=how, smoothing=smoothing, body=args.body,
                     elements_refined=ev.elements_refined, elements_after=ev.elements, **twin)
        append_records(args.out, [rec])
        print(f"{n:>4} {model.mesh.n_elements:>9} {ev.faces_cut:>6} {ev.nodes_cloned:>7} {smoothing:>8} {how:>9} "
              f"{ev.find_ms:>8.1f} {ev.elements_refined:>8} {ev.refine_ms:>9.1f} "
              f"{ev.clone_ms:>9.1f} {ev.rebuild_ms:>11.1f} {ev.hierarchy_ms:>10.1f} {ev.preconditioner_ms:>7.1f} "
              f"{ev.remap_ms:>7.1f} {update:>10.1f} {t_after:>8.3f} {t_after / t_before:>12.2f} "
              f"{cg_before:>3.0f}/{cg_after:<3.0f} "
              f"{twin.get('step_ratio_uncut', float('nan')):>11.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
