"""The dense inverse of the multigrid's coarsest operator, made at every cut (simulate.multigrid.dense_spd_inverse).

    python -m benchmarks.bench_coarsest_inverse                 # the coarsest levels of 10k and 97k blocks

The operators are the coarsest levels of bench_cut's layered blocks (contrast 1e3, dynamic step operator),
built by simulate.multigrid.build_hierarchy. Each way of inverting is timed ``--repeat`` times (median) in one
process, one after the other: LAPACK's Cholesky inverse (potrf + potri), NumPy's L^-T L^-1 from its Cholesky
factor (what hexcut uses: simulate.multigrid.dense_spd_inverse says why), NumPy's LU inverse.
Error: max |S S^-1 - I| over the live DoFs.
Records: name ``coarsest_inverse``, fields ``method``, ``n_dofs``, ``median_ms``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.linalg import lapack

from benchmarks.bench_cut import layered_block
from benchmarks.records import append_records, command_line, record
from simulate import multigrid as mg
from simulate.boundary import BoundaryConditions, Constraint, Selection, resolve

HERE = Path(__file__).resolve().parent


def lapack_cholesky_inverse(S: np.ndarray) -> np.ndarray:
    factor, info = lapack.dpotrf(np.asfortranarray(S), lower=1, clean=1)
    inv, info = lapack.dpotri(factor, lower=1)
    return np.tril(inv) + np.tril(inv, -1).T  # potri fills the lower triangle only


METHODS = {"lapack_potri": lapack_cholesky_inverse, "numpy_cholesky_inv": mg.dense_spd_inverse,
           "numpy_inv": np.linalg.inv}


def coarsest_operator(n: int) -> np.ndarray:
    model = layered_block(n)
    mesh = model.mesh
    mass = model.lumped_mass()
    held = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    free = np.asarray(resolve(mesh, held, mass).free_mask, np.float64)
    h = mg.build_hierarchy(mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(),
                           mass, free, None, 1.0, 1e-6)
    S = h.operators[-1].toarray()
    live = np.flatnonzero(np.diag(S) > 0)
    return S[np.ix_(live, live)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[22, 46], help="block edge n (n^3 elements)")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    args = p.parse_args(argv)
    command = command_line("benchmarks.bench_coarsest_inverse", argv)
    print(f"{'n':>4} {'DoFs':>6} {'method':>20} {'median ms':>10} {'max |S S^-1 - I|':>18}")
    for n in args.sizes:
        S = coarsest_operator(n)
        for method, invert in METHODS.items():
            times = []
            for _ in range(args.repeat):
                start = time.perf_counter()
                inv = invert(S)
                times.append(time.perf_counter() - start)
            error = float(np.abs(S @ inv - np.eye(S.shape[0])).max())
            median = statistics.median(times)
            append_records(args.out, [record("coarsest_inverse", device="cpu", elements=n ** 3, dofs=S.shape[0],
                                             steps_per_s=1.0 / median, iterations=None, error=error,
                                             error_measure="max_abs_S_inv_minus_I", peak_memory_bytes=None,
                                             command=command, method=method, n_dofs=S.shape[0],
                                             median_ms=1e3 * median)])
            print(f"{n:>4} {S.shape[0]:>6} {method:>20} {1e3 * median:>10.1f} {error:>18.2e}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
