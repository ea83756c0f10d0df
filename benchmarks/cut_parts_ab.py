"""A cut's host parts, this tree against an older one, alternately in one process on the same inputs (CPU).

    git archive cbce069 simulate | (mkdir -p /tmp/base && tar -x -C /tmp/base)
    python -m benchmarks.cut_parts_ab --base /tmp/base --n 100 --faces 1000

On a machine whose idle memory is paged out (this project's CPU runs DAMON: RESULTS.md, "Rows read as words"),
two trees timed in separate processes differ by more than the change measured. Here the older tree's
``simulate/cutting.py`` is loaded beside this one's, and each part runs old, new, old, new, ... on one body and one
blade. The parts are find_cut, clone_nodes and shared_faces_after_cut, as bench_cut_parts times them. The outputs
of both are compared first, array for array. The older module imports the rest of ``simulate`` from this tree, so
only the cutting module's own code differs. One ``cut_parts_ab`` record: the medians per part and tree.
"""

from __future__ import annotations

import argparse
import importlib.util
import inspect
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_cut import layered_block, square_blade
from benchmarks.records import append_records, command_line, record
from simulate import cutting

HERE = Path(__file__).resolve().parent
FIELDS = {"find": ("faces", "cut", "coarse_crossed"),
          "clone": ("hexes", "node_parent", "nodes", "groups_before", "groups_after"),
          "faces": ("elements", "corners", "nodes", "overshared")}


def _module(path: Path):
    spec = importlib.util.spec_from_file_location("base_cutting", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["base_cutting"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _same(a, b, fields) -> bool:
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        if f == "faces":
            if not _same(x, y, FIELDS["faces"]):
                return False
        elif not np.array_equal(x, y):
            return False
    return True


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", type=Path, required=True, help="the older tree (holding simulate/cutting.py)")
    p.add_argument("--n", type=int, default=100, help="block edge n (n^3 elements)")
    p.add_argument("--faces", type=int, default=1000, help="faces the blade cuts (about)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    args = p.parse_args(argv)
    base = _module(args.base / "simulate" / "cutting.py")
    model = layered_block(args.n)
    mesh = model.mesh
    u = np.random.default_rng(0).standard_normal((mesh.n_nodes, 3)) * 1e-5
    shared = cutting.shared_faces(mesh.hexes)
    centres = cutting.element_centres(mesh, u)  # as a simulation hands them over (made on its device)
    blade = square_blade(args.n, args.faces)
    found = cutting.find_cut(mesh, blade, u, faces=shared, centres=centres)
    cloning = cutting.clone_nodes(mesh.hexes, mesh.n_nodes, found)
    cut = cutting.cut_model(model, cloning)
    cloned = cloning.node_parent[cloning.n_old:]

    def faces_call(module):
        given = inspect.signature(module.shared_faces_after_cut).parameters
        extra = (cut.mesh.n_nodes,) if "n_nodes" in given else ()
        return lambda: module.shared_faces_after_cut(shared, cut.mesh.hexes, cloned, *extra)

    parts = {
        "find": {m: (lambda m=m: m.find_cut(mesh, blade, u, faces=shared, centres=centres)) for m in (base, cutting)},
        "clone": {m: (lambda m=m: m.clone_nodes(mesh.hexes, mesh.n_nodes, found)) for m in (base, cutting)},
        "faces": {m: faces_call(m) for m in (base, cutting)},
    }
    medians = {}
    print(f"{mesh.n_elements} elements, {found.n_cut} faces cut, {cloning.n_clones} clones; ms (median of "
          f"{args.repeats}, alternating)")
    for part, calls in parts.items():
        if not _same(calls[base](), calls[cutting](), FIELDS[part]):
            print(f"{part}: the two trees' outputs differ", file=sys.stderr)
            return 1
        times = {base: [], cutting: []}
        for _ in range(args.repeats):
            for m in (base, cutting):
                start = time.perf_counter()
                calls[m]()
                times[m].append(1e3 * (time.perf_counter() - start))
        medians[part] = (statistics.median(times[base]), statistics.median(times[cutting]))
        print(f"{part:>6}: base {medians[part][0]:7.1f}   this tree {medians[part][1]:7.1f}   "
              f"ratio {medians[part][0] / medians[part][1]:.2f}   (same outputs)")
    append_records(args.out, [record(
        "cut_parts_ab", device="cpu", elements=mesh.n_elements, dofs=3 * mesh.n_nodes, steps_per_s=None,
        iterations=None, error=None, error_measure=None, peak_memory_bytes=None,
        command=command_line("benchmarks.cut_parts_ab", argv), n=args.n, faces_cut=found.n_cut,
        nodes_cloned=cloning.n_clones, base=str(args.base), repeats=args.repeats,
        **{f"{part}_ms_base": v[0] for part, v in medians.items()},
        **{f"{part}_ms": v[1] for part, v in medians.items()})])
    return 0


if __name__ == "__main__":
    sys.exit(main())
