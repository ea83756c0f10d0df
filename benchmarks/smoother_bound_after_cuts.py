"""How far below the spectrum's top the fine smoother's bound falls after cuts (CPU).

    python -m benchmarks.smoother_bound_after_cuts --n 12

The fine Chebyshev smoother covers [0.1, 1.1] x its bound on lambda_max(D^-1 A)
(simulate.preconditioner.CHEBYSHEV_UPPER), so the bound may be up to about 9% below the top before modes above
the interval are amplified instead of damped. A cut run keeps the bound from before a cut, raised by a Lanczos
estimate started at the cut's nodes (simulate.simulation, simulate.preconditioner.lanczos_estimate). On a layered
n^3 block (benchmarks.bench_cut.layered_block: one-voxel stiff layers, contrast 1e3, held at xmin, dynamic,
float64 multigrid) this cuts three squares in turn: through, partial, and a second partial one a voxel from it,
leaving a one-element lamella. For the uncut body and after each cut it prints the top (scipy eigsh of
A x = lambda D x with the smoother's D, the step's rest operator on the free DoFs), the bound the simulation
keeps, the bound a simulation made anew for the cut body would take (Lanczos from random), and the time of the
cut run's estimate. A diagnostic, no record written.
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
from simulate.multigrid import assembled_operator
from simulate.settings import BLOCK_SMOOTHING_NU, SolverSettings
from simulate.simulation import Simulation

H = 0.01
HELD = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
SETTINGS = SolverSettings(analysis="dynamic", corotational=True, dt=1e-3, steps=1, precision="float64",
                          preconditioner="multigrid")


def square(axis: int, at: float, lo=(-1.0, -1.0), hi=(1.0, 1.0)) -> np.ndarray:
    others = [d for d in range(3) if d != axis]

    def point(a, b):
        p = np.zeros(3)
        p[axis], p[others[0]], p[others[1]] = at, a, b
        return p

    a, b, c, d = point(lo[0], lo[1]), point(hi[0], lo[1]), point(hi[0], hi[1]), point(lo[0], hi[1])
    return np.array([[a, b, c], [a, c, d]])


def spectrum_top(model: Model, sim: Simulation) -> float:
    """lambda_max(D^-1 A) on the free DoFs, D the fine smoother's diagonal (3x3 node blocks where a material's
    nu reaches BLOCK_SMOOTHING_NU, else the point diagonal), A = c_mass M + c_stiff K at rest."""
    mesh = model.mesh
    free = np.asarray(resolve(mesh, HELD, model.lumped_mass()).free_mask, np.float64)
    A = assembled_operator(mesh.hexes, mesh.material, mesh.scale, model.reference_stiffness(), model.lumped_mass(),
                           free, None, sim.c_mass, sim.c_stiff)
    keep = free.reshape(-1) > 0
    A = A[keep][:, keep].tocsr()
    blocks = max(model.materials[i].nu for i in np.unique(mesh.material)) >= BLOCK_SMOOTHING_NU
    node = np.arange(A.shape[0]) // 3
    same = node[A.tocoo().row] == node[A.tocoo().col] if blocks else A.tocoo().row == A.tocoo().col
    coo = A.tocoo()
    D = sparse.csr_matrix((coo.data[same], (coo.row[same], coo.col[same])), shape=A.shape)
    return float(splinalg.eigsh(A, k=1, M=D, which="LA", return_eigenvectors=False, tol=1e-8)[0])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=12, help="block edge in voxels")
    a = p.parse_args(argv)
    n = a.n
    model = layered_block(n)
    sim = Simulation(model, resolve(model.mesh, HELD, model.lumped_mass()), SETTINGS, device="cpu")
    top = spectrum_top(model, sim)
    bound = sim.fine_smoother_bound
    print(f"uncut: top {top:.4f}, bound {bound:.4f} ({100 * (1 - bound / top):.2f}% under), "
          f"{sim.setup_ms['smoother_bound']:.0f} ms")
    cuts = [square(0, (n // 2 + 0.5) * H), square(1, (n // 3 + 0.5) * H, hi=(1.0, (n // 2) * H)),
            square(1, (n // 3 + 1.5) * H, lo=((n // 4) * H, -1.0))]
    for k, triangles in enumerate(cuts, 1):
        found = cutting.find_cut(model.mesh, triangles)
        cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
        model = cutting.cut_model(model, cloning)
        boundary = resolve(model.mesh, HELD, model.lumped_mass())
        sim = Simulation.continued_after_cut(sim, model, boundary, cloning.node_parent)
        fresh = Simulation(model, boundary, SETTINGS, device="cpu")
        top, bound, anew = spectrum_top(model, sim), sim.fine_smoother_bound, fresh.fine_smoother_bound
        print(f"cut {k} ({found.n_cut} faces): top {top:.4f}, kept bound {bound:.4f} "
              f"({100 * (1 - bound / top):.2f}% under, {sim.setup_ms['smoother_bound']:.0f} ms), "
              f"made anew {anew:.4f} ({100 * (1 - anew / top):.2f}% under)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
