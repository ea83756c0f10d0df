"""The host parts of a cut's topology update alone, at bodies too large to step on this CPU (issue 14).

    python -m benchmarks.bench_cut_parts                     # blocks of 97k and 1M elements
    python -m benchmarks.bench_cut_parts --sizes 46 --faces 100 1000

The body and blade are benchmarks.bench_cut's (an n^3 layered block, a square blade between two voxel columns
cutting about ``faces`` faces); the body is displaced by a small random field, as a running simulation's is.
Each part is timed alone, the median of ``--repeats`` runs, on the same inputs:
- find: simulate.cutting.find_cut (the faces the sweep separates, from the current shared faces);
- clone: clone_nodes and cut_model (the clones and the cut model);
- faces: shared_faces_after_cut (the next sweep's shared faces), given the cloned nodes where it takes them;
- incidence: the products' node incidence of the cut mesh (NodeIncidence.after_cut from the uncut one's, or made
  anew where the code has no after_cut, as before it);
- resolve: the boundary (bench_cut's: held at x-min, gravity) resolved on the cut mesh, the outer surface kept;
- hierarchy: simulate.hierarchy_patch.patch_hierarchy, the multigrid hierarchy of the cut model patched from the
  uncut one's (a dynamic step's operator, dt 1e-3, bench_cut's Galerkin hierarchy, unsmoothed).
These parts run on the host whatever the device; bench_cut measures them inside a whole update with the steps
around it, where at 1M elements the 20 products of the smoother's bound and the steps take the CPU minutes.

Records: name ``cut_parts``, with find_ms, clone_ms, faces_ms, incidence_ms, resolve_ms, hierarchy_ms, faces_cut and
nodes_cloned.
"""

from __future__ import annotations

import argparse
import inspect
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from benchmarks.bench_cut import layered_block, square_blade
from benchmarks.records import append_records, command_line, record
from simulate import cutting
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, resolve
from simulate.hierarchy_patch import patch_hierarchy
from simulate.kernels.elastic import NodeIncidence
from simulate.multigrid import build_hierarchy

HERE = Path(__file__).resolve().parent
DT = 1e-3
HELD = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))


def _median_ms(run, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = run()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), out


def measure(n: int, faces: int, repeats: int):
    model = layered_block(n)
    mesh = model.mesh
    u = np.random.default_rng(0).standard_normal((mesh.n_nodes, 3)) * 1e-5  # a tenth of a percent of a voxel
    shared = cutting.shared_faces(mesh.hexes)
    blade = square_blade(n, faces)
    find_ms, found = _median_ms(lambda: cutting.find_cut(mesh, blade, u, faces=shared), repeats)

    def clone():
        cloning = cutting.clone_nodes(mesh.hexes, mesh.n_nodes, found)
        return cloning, cutting.cut_model(model, cloning)

    clone_ms, (cloning, cut) = _median_ms(clone, repeats)
    cloned = cloning.node_parent[cloning.n_old:]
    given = inspect.signature(cutting.shared_faces_after_cut).parameters  # a worktree of before may take fewer
    extra = (cloned, cut.mesh.n_nodes) if "n_nodes" in given else (cloned,) if "cloned" in given else ()
    faces_ms, _ = _median_ms(lambda: cutting.shared_faces_after_cut(shared, cut.mesh.hexes, *extra), repeats)
    before = NodeIncidence(mesh.hexes, mesh.n_nodes, "cpu")
    incidence_ms, _ = _median_ms(
        lambda: NodeIncidence.after_cut(before, cut.mesh.hexes, cloning.node_parent)
        if hasattr(NodeIncidence, "after_cut") else NodeIncidence(cut.mesh.hexes, cut.mesh.n_nodes, "cpu"), repeats)
    boundary = resolve(mesh, HELD, model.lumped_mass())
    mass = cut.lumped_mass()
    resolve_ms, cut_boundary = _median_ms(lambda: resolve(cut.mesh, HELD, mass, surface=boundary.surface), repeats)

    def arguments(m, b):  # as Simulation gives them (no hanging nodes here; dynamic: M + dt^2 K)
        return (m.mesh.node_grid_index, m.mesh.hexes, m.mesh.material, m.mesh.scale, m.reference_stiffness(),
                m.lumped_mass(), np.asarray(b.free_mask, np.float64), None, 1.0, DT * DT)

    uncut = build_hierarchy(*arguments(model, boundary))
    patched = arguments(cut, cut_boundary)
    hierarchy_ms, _ = _median_ms(lambda: patch_hierarchy(uncut, cloning.node_parent, *patched), repeats)
    return (mesh, found.n_cut, cloning.n_clones, find_ms, clone_ms, faces_ms, incidence_ms, resolve_ms,
            hierarchy_ms)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[46, 100], help="block edge n (n^3 elements)")
    p.add_argument("--faces", type=int, nargs="+", default=[100, 1000], help="faces the blade cuts (about)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    args = p.parse_args(argv)
    wp.config.quiet = True
    command = command_line("benchmarks.bench_cut_parts", argv)
    print(f"{'n':>4} {'elements':>9} {'faces':>6} {'clones':>7} {'find ms':>8} {'clone ms':>9} {'faces ms':>9} "
          f"{'incidence ms':>12} {'resolve ms':>10} {'hierarchy ms':>12}")
    for n in args.sizes:
        for faces in args.faces:
            mesh, n_cut, clones, find_ms, clone_ms, faces_ms, incidence_ms, resolve_ms, hierarchy_ms = measure(
                n, faces, args.repeats)
            append_records(args.out, [record(
                "cut_parts", device="cpu", elements=mesh.n_elements, dofs=3 * mesh.n_nodes, steps_per_s=None,
                iterations=None, error=None, error_measure=None, peak_memory_bytes=None, command=command, n=n,
                faces_cut=n_cut, nodes_cloned=clones, find_ms=find_ms, clone_ms=clone_ms, faces_ms=faces_ms,
                incidence_ms=incidence_ms, resolve_ms=resolve_ms, hierarchy_ms=hierarchy_ms, repeats=args.repeats)])
            print(f"{n:>4} {mesh.n_elements:>9} {n_cut:>6} {clones:>7} {find_ms:>8.1f} {clone_ms:>9.1f} "
                  f"{faces_ms:>9.1f} {incidence_ms:>12.1f} {resolve_ms:>10.1f} {hierarchy_ms:>12.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
