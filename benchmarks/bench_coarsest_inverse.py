"""The dense inverse of the multigrid's coarsest operator, made at every cut (simulate.multigrid.dense_spd_inverse).

    python -m benchmarks.bench_coarsest_inverse                 # the coarsest levels of 10k and 97k blocks
    python -m benchmarks.bench_coarsest_inverse --after-cut 100 1000   # and updated after a cut of ~F faces

The operators are the coarsest levels of bench_cut's layered blocks (contrast 1e3, dynamic step operator),
built by simulate.multigrid.build_hierarchy. Each way of inverting is timed ``--repeat`` times (median) in one
process, one after the other: LAPACK's Cholesky inverse (potrf + potri), NumPy's L^-T L^-1 from its Cholesky
factor (what hexcut uses: simulate.multigrid.dense_spd_inverse says why), NumPy's LU inverse.
Error: max |S S^-1 - I| over the live DoFs.
``--after-cut F``: bench_cut's blade (a square between two voxel columns, ~F faces) cuts the block, the hierarchy
is patched (simulate.hierarchy_patch), and the cut's coarsest operator is inverted anew (``numpy_cholesky_inv``)
and updated from the inverse before the cut (``updated_after_cut``: simulate.multigrid.updated_spd_inverse, what a
cut does), with the rows it changed (``changed_dofs``).
Records: name ``coarsest_inverse``, fields ``method``, ``n_dofs``, ``median_ms`` (and ``faces_cut``,
``changed_dofs`` after a cut).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.linalg import lapack

from benchmarks.bench_cut import layered_block, square_blade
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


def _hierarchy(model):
    mesh = model.mesh
    mass = model.lumped_mass()
    held = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    free = np.asarray(resolve(mesh, held, mass).free_mask, np.float64)
    arguments = (mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(), mass, free,
                 None, 1.0, 1e-6)
    return arguments, mg.build_hierarchy(*arguments)


def coarsest_operator(n: int) -> np.ndarray:
    _, h = _hierarchy(layered_block(n))
    S = h.operators[-1].toarray()
    live = np.flatnonzero(np.diag(S) > 0)
    return S[np.ix_(live, live)]


def after_cut(n: int, faces: int):
    """(S_old, its inverse, S, faces cut): the coarsest operators of the block before and after bench_cut's cut."""
    from simulate import cutting
    from simulate.hierarchy_patch import patch_hierarchy
    from simulate.row_patched import whole

    model = layered_block(n)
    _, h = _hierarchy(model)
    found = cutting.find_cut(model.mesh, square_blade(n, faces))
    cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
    cut = cutting.cut_model(model, cloning)
    mesh, mass = cut.mesh, cut.lumped_mass()
    held = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    free = np.asarray(resolve(mesh, held, mass).free_mask, np.float64)
    patched = patch_hierarchy(h, cloning.node_parent, mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale,
                              cut.reference_stiffness(), mass, free, None, 1.0, 1e-6)
    if patched is None or len(patched.operators) != len(h.operators):
        raise RuntimeError(f"n = {n}, {faces} faces: the cut changes the coarsest level; pick a smaller cut")
    return h.operators[-1], h.coarsest_inverse, whole(patched.operators[-1]), found.n_cut  # (a cut's: RowPatched)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[22, 46], help="block edge n (n^3 elements)")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--after-cut", type=int, nargs="*", default=[], metavar="FACES",
                   help="also the coarsest inverse after a cut of about this many faces, anew and updated")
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
        for faces in args.after_cut:
            S_old, inverse_old, S_cut, faces_cut = after_cut(n, faces)
            live = np.flatnonzero(S_cut.diagonal() > 0)
            dense = S_cut.toarray()
            methods = {"numpy_cholesky_inv": (mg.dense_spd_inverse, (dense,)),
                       "updated_after_cut": (mg.updated_spd_inverse, (S_old, inverse_old, S_cut))}
            for method, (invert, inputs) in methods.items():
                times = []
                for _ in range(args.repeat):
                    start = time.perf_counter()
                    inv = invert(*inputs)
                    times.append(time.perf_counter() - start)
                if inv is None:
                    print(f"{n:>4} {live.size:>6} {method:>20}: refused (another level, or too many rows changed)")
                    continue
                error = float(np.abs(dense[np.ix_(live, live)] @ inv[np.ix_(live, live)] - np.eye(live.size)).max())
                median = statistics.median(times)
                append_records(args.out, [record(
                    "coarsest_inverse", device="cpu", elements=n ** 3, dofs=live.size, steps_per_s=1.0 / median,
                    iterations=None, error=error, error_measure="max_abs_S_inv_minus_I", peak_memory_bytes=None,
                    command=command, method=method, n_dofs=live.size, median_ms=1e3 * median, faces_cut=faces_cut,
                    changed_dofs=changed_dofs(S_old, S_cut))])
                print(f"{n:>4} {live.size:>6} {method:>20} {1e3 * median:>10.1f} {error:>18.2e}  after a cut of "
                      f"{faces_cut} faces ({changed_dofs(S_old, S_cut)} DoFs changed)", flush=True)
    return 0


def changed_dofs(S_old, S) -> int:
    """The coarsest DoFs whose rows the update makes anew (simulate.multigrid.changed_rows)."""
    return int(mg.changed_rows(S_old, S).sum())


if __name__ == "__main__":
    sys.exit(main())
