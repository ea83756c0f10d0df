"""Initialisation of the EFG overlap (material distances + MLS shape functions) against its size.

    python -m benchmarks.bench_overlap [--sizes 40 80 140] [--out benchmarks/results.jsonl]

Two materials (contrast 30) meet on a plane across an n x n x 8 voxel slab; the overlap is 2 element
rings on each side of it, (n + 1)^2 x 5 sampling points. Times the numba Dijkstra (bounded by each
point's support), the shape functions at every sampling point (the E map) and at the 8 Gauss points
of every overlap hexahedron with their gradients; the stiffness assembly is not included (build_overlap
with assemble=False). The first call compiles (numba cache), so each size is timed on a second call.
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
    args = ap.parse_args(argv)
    mats = (Material("soft", 1, 1e7, 0.3, 1000.0), Material("stiff", 2, 3e8, 0.3, 1000.0))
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


if __name__ == "__main__":
    raise SystemExit(main())
