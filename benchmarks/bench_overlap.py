"""Initialisation of the EFG overlap (material distances + MLS shape functions) against its size.

    python -m benchmarks.bench_overlap [--sizes 40 80 140] [--out benchmarks/results.jsonl]
    python -m benchmarks.bench_overlap --cut [--sizes 24 40]      (a cut's local update against a rebuild)

Two materials (contrast 30) meet on a plane across an n x n x 8 voxel slab; the overlap is 2 element
rings on each side of it, (n + 1)^2 x 5 sampling points. Times the numba Dijkstra (bounded by each
point's support), the shape functions at every sampling point (the E map) and at the 8 Gauss points
of every overlap hexahedron with their gradients; the stiffness assembly is not included (build_overlap
with assemble=False). The first call compiles (numba cache), so each size is timed on a second call.

``--cut``: a slit 4 voxels long (plane x = n/2 voxels, y < 4 voxels, the whole height) through the
interface near the slab's edge; the overlap of the cut model made by simulate.overlap.updated_after_cut
from the uncut one against build_overlap anew (stiffness and mass assembled in both), median of 3 each,
and their largest difference in K relative to max |K| (records ``overlap_cut_update``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.records import append_records, command_line, record


def main(argv=None) -> int:
    from simulate.model import Material, Model
    from simulate import meshless
    from simulate.overlap import build_overlap
    from simulate.voxel_mesh import voxel_hex_mesh

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[40, 80, 140])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results.jsonl"))
    ap.add_argument("--cut", action="store_true", help="time a cut's local overlap update against a rebuild")
    args = ap.parse_args(argv)
    mats = (Material("soft", 1, 1e7, 0.3, 1000.0), Material("stiff", 2, 3e8, 0.3, 1000.0))
    if args.cut:
        return _cut_update(args, argv, mats)
    records = []
    for n in args.sizes:
        labels = np.ones((n, n, 8), np.int32)
        labels[:, :, 4:] = 2
        model = Model(voxel_hex_mesh(labels, np.full(3, 0.002), np.zeros(3), np.eye(3), {1: 0, 2: 1}), mats)
        build_overlap(model, 2, assemble=False) if n == args.sizes[0] else None  # compile once
        t = time.perf_counter()
        ov = build_overlap(model, 2, assemble=False)
        wall = time.perf_counter() - t
        rec = record(
            "overlap_init",
            device="cpu",
            elements=int(len(ov.elements)),
            dofs=None,
            steps_per_s=None,
            iterations=None,
            error=None,
            peak_memory_bytes=None,
            command=command_line("benchmarks.bench_overlap", argv),
            n=n,
            sampling_points=ov.n,
            supports_per_gauss_point=round(ov.supports_per_point, 1),
            wall_s=round(wall, 3),
            distances_s=round(ov.seconds["distances"], 3),
            shape_functions_s=round(ov.seconds["shape_functions"], 3),
            threads=meshless._threads(),
        )
        print(json.dumps(rec), flush=True)
        records.append(rec)
    append_records(args.out, records)
    return 0


def _cut_update(args, argv, mats) -> int:
    from simulate import cutting
    from simulate import meshless
    from simulate.model import Model
    from simulate.overlap import build_overlap, updated_after_cut
    from simulate.voxel_mesh import voxel_hex_mesh

    h = 0.002
    records = []
    for n in args.sizes:
        labels = np.ones((n, n, 8), np.int32)
        labels[:, :, 4:] = 2
        model = Model(voxel_hex_mesh(labels, np.full(3, h), np.zeros(3), np.eye(3), {1: 0, 2: 1}), mats)
        x, y1 = (n // 2 + 0.3) * h, 3.5 * h  # voxel centres at i h
        a, b, c, d = [x, -1.0, -1.0], [x, y1, -1.0], [x, y1, 1.0], [x, -1.0, 1.0]
        found = cutting.find_cut(model.mesh, np.array([[a, b, c], [a, c, d]]))
        cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
        cut = cutting.cut_model(model, cloning)
        before = build_overlap(model, 2, for_cuts=True)
        local_s, anew_s = [], []
        for _ in range(3):
            t = time.perf_counter()
            local = updated_after_cut(before, cut, cloning.node_parent, 2)
            local_s.append(time.perf_counter() - t)
            t = time.perf_counter()
            anew = build_overlap(cut, 2)
            anew_s.append(time.perf_counter() - t)
        error = float(abs(local.K - anew.K).max() / abs(anew.K).max())
        rec = record(
            "overlap_cut_update",
            device="cpu",
            elements=int(len(anew.elements)),
            dofs=3 * anew.n,
            steps_per_s=None,
            iterations=None,
            error=error,
            error_measure="max_abs_K_update_minus_rebuild_over_max_abs_K",
            peak_memory_bytes=None,
            command=command_line("benchmarks.bench_overlap", argv),
            n=n,
            sampling_points=anew.n,
            faces_cut=int(found.n_cut),
            nodes_cloned=int(cloning.n_clones),
            update_s=round(float(np.median(local_s)), 3),
            rebuild_s=round(float(np.median(anew_s)), 3),
            points_redone=local.seconds["points_redone"],
            elements_redone=local.seconds["elements_redone"],
            rows_redone=local.seconds["rows_redone"],
            threads=meshless._threads(),
        )
        print(json.dumps(rec), flush=True)
        records.append(rec)
    append_records(args.out, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
