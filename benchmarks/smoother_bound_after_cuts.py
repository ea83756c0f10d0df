"""How far below the spectrum's top the fine smoother's bound falls after cuts (CPU, host matrices).

    python -m benchmarks.smoother_bound_after_cuts --n 12

A cut run keeps its Chebyshev smoother's bound on lambda_max(D^-1 A) from the last one: 6 power iterations from
the vector before the cut, never below the bound before (simulate.simulation, _CUT_POWER_ITERATIONS). The
smoother covers [0.1, 1.1] x the bound (simulate.preconditioner.CHEBYSHEV_UPPER), so the bound may be up to
about 9% below the top before modes above the interval are amplified instead of damped. On a layered n^3 block
(benchmarks.bench_cut.layered_block: one-voxel stiff layers, contrast 1e3, held at xmin) this cuts three squares in
turn: through, partial, and a second partial one a voxel from it, leaving a one-element lamella. It then prints,
for each cut, the top (scipy eigsh on D^-1/2 A D^-1/2, point diagonal, the dynamic step's operator), the
warm-started bound, and 30 power iterations from a random vector. A diagnostic, no record written.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from scipy import sparse
from scipy.sparse import linalg as splinalg

from benchmarks.bench_cut import layered_block
from simulate import cutting
from simulate.boundary import BoundaryConditions, Constraint, Selection, resolve
from simulate.model import Model
from simulate.multigrid import assembled_operator, point_inverse_diagonal

H = 0.01
C_MASS, C_STIFF = 1.0, 1e-4  # a dynamic step's operator: c_mass M + c_stiff K
HELD = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))


def square(axis: int, at: float, lo=(-1.0, -1.0), hi=(1.0, 1.0)) -> np.ndarray:
    others = [d for d in range(3) if d != axis]

    def point(a, b):
        p = np.zeros(3)
        p[axis], p[others[0]], p[others[1]] = at, a, b
        return p

    a, b, c, d = point(lo[0], lo[1]), point(hi[0], lo[1]), point(hi[0], hi[1]), point(lo[0], hi[1])
    return np.array([[a, b, c], [a, c, d]])


def spectrum(model: Model, start: np.ndarray | None, iterations: int, seed: int = 0):
    """(top, power estimate, the vector it ended on (N, 3)) of D^-1 A on the free DoFs."""
    mesh = model.mesh
    free = np.asarray(resolve(mesh, HELD, model.lumped_mass()).free_mask, np.float64)
    A = assembled_operator(mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(), model.lumped_mass(),
                           free, None, C_MASS, C_STIFF)
    keep = free.reshape(-1) > 0
    A = A[keep][:, keep]
    d = point_inverse_diagonal(A)
    half = sparse.diags(np.sqrt(d))
    top = float(splinalg.eigsh(half @ A @ half, k=1, which="LA", return_eigenvectors=False)[0])
    x = np.random.default_rng(seed).standard_normal(A.shape[0]) if start is None else start.reshape(-1)[keep]
    lam = 0.0
    for _ in range(iterations):
        x = x / np.linalg.norm(x)
        y = d * (A @ x)
        lam = float(np.linalg.norm(y))
        x = y
    out = np.zeros(keep.size)
    out[keep] = x
    return top, lam, out.reshape(-1, 3)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=12, help="block edge in voxels")
    p.add_argument("--iterations", type=int, default=6, help="power iterations after a cut")
    a = p.parse_args(argv)
    n = a.n
    model = layered_block(n)
    top, bound, vector = spectrum(model, None, 30)
    print(f"uncut: top {top:.4f}, bound {bound:.4f} ({100 * (1 - bound / top):.1f}% under)")
    cuts = [square(0, (n // 2 + 0.5) * H), square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)),
            square(1, (n // 3 + 1.5) * H, lo=((n // 4) * H, -1.0))]
    for k, triangles in enumerate(cuts, 1):
        found = cutting.find_cut(model.mesh, triangles)
        cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
        model = cutting.cut_model(model, cloning)
        top, warm, vector = spectrum(model, vector[cloning.node_parent], a.iterations)
        bound = max(bound, warm)
        _, cold, _ = spectrum(model, None, 30)
        under, cold_under = 100 * (1 - bound / top), 100 * (1 - cold / top)
        print(f"cut {k} ({found.n_cut} faces): top {top:.4f}, bound {bound:.4f} ({under:.1f}% under), "
              f"30 from random {cold:.4f} ({cold_under:.1f}% under)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
