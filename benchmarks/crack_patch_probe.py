"""A scene run with an exact solve on a patch around the crack added to the multigrid cycle (CPU, a probe).

    python -m benchmarks.crack_patch_probe workflows/scenes/steak_cut.yaml /tmp/cp/steak_cut 2 [additive|warped [OMEGA]]

RINGS: the patch is every node whose lattice point a cut has copied (the crack's two walls), grown by that many
rings of elements (0: no patch, the cycle alone). With B = S A_p^-1 S^T (S the patch's DoFs, A_p the fine
operator at rest, c_mass M + c_stiff K without the prescribed DoFs, on them, factorised on the host at each cut)
and V the run's V-cycle, each preconditioner application becomes symmetric multiplicative Schwarz,
M^-1 = B + (I - B A) V (I - A B) (A at rest; with ``warped`` the PCG's own rotated operator, and B damped by
OMEGA where given), or with ``additive`` z = V r + B r. The wrapper reads r and writes z through
NumPy, so only the iteration counts mean anything, not the time. Compare the runs'
``summary.total_cg_iterations`` in report.json. A probe, no record written: what it found is in
benchmarks/RESULTS.md, "A local solve at the crack".
"""

from __future__ import annotations

import sys

import numpy as np
from scipy import sparse
from scipy.linalg import cho_factor, cho_solve

import simulate.simulation as simulation
from simulate.kernels.pcg import JacobiPreconditioner
from simulate.multigrid import assembled_operator


def crack_nodes(node_grid_index: np.ndarray) -> np.ndarray:
    """The nodes whose lattice point has more than one copy (a cut's originals and clones)."""
    _, inverse, counts = np.unique(node_grid_index, axis=0, return_inverse=True, return_counts=True)
    return np.flatnonzero(counts[inverse.reshape(-1)] > 1)


def grown(nodes: np.ndarray, hexes: np.ndarray, rings: int) -> np.ndarray:
    """``nodes`` and every node within ``rings`` elements of them."""
    patch = np.zeros(int(hexes.max()) + 1, bool)
    patch[nodes] = True
    for _ in range(rings):
        touching = patch[hexes].any(axis=1)
        patch[np.unique(hexes[touching])] = True
    return np.flatnonzero(patch)


class PatchPlusCycle:
    """apply(r, z), on the host. ``additive``: z = V r + B r, B = S A_p^-1 S^T. Otherwise symmetric multiplicative:
    z1 = B r, z2 = z1 + V (r - A z1), z = z2 + B (r - A z2), i.e. M^-1 = B + (I - B A) V (I - A B), SPD for V and
    B SPD (A: the assembled operator at rest, the same in both corrections)."""

    def __init__(self, cycle, dofs: np.ndarray, factor, A: sparse.csr_matrix, additive: bool, operator=None):
        self.cycle, self.dofs, self.factor, self.A, self.additive = cycle, dofs, factor, A, additive
        self.operator = operator  #: the PCG's own operator (apply(x, out)) for the two A's, else A at rest

    def _product(self, v: np.ndarray, like) -> np.ndarray:
        if self.operator is None:
            return self.A @ v
        import warp as wp

        x = wp.array(v.reshape(-1, 3).astype(like.numpy().dtype), dtype=like.dtype, device=like.device)
        out = wp.zeros_like(x)
        self.operator.apply(x, out)
        return out.numpy().reshape(-1).astype(np.float64)

    def __getattr__(self, name):  # update_rotations and the rest: the cycle's
        return getattr(self.cycle, name)

    omega = 1.0  #: B = omega S A_p^-1 S^T

    def _patch(self, v: np.ndarray) -> np.ndarray:
        out = np.zeros_like(v)
        out[self.dofs] = self.omega * cho_solve(self.factor, v[self.dofs])
        return out

    def apply(self, r, z) -> None:
        import warp as wp

        dtype = r.numpy().dtype
        rv = r.numpy().reshape(-1).astype(np.float64)
        if self.additive:
            self.cycle.apply(r, z)
            z.assign((z.numpy().reshape(-1).astype(np.float64) + self._patch(rv)).reshape(-1, 3).astype(dtype))
            return
        z1 = self._patch(rv)
        t = wp.array((rv - self._product(z1, r)).reshape(-1, 3).astype(dtype), dtype=r.dtype, device=r.device)
        self.cycle.apply(t, z)
        z2 = z1 + z.numpy().reshape(-1).astype(np.float64)
        z.assign((z2 + self._patch(rv - self._product(z2, r))).reshape(-1, 3).astype(dtype))


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) not in (3, 4, 5):
        print(__doc__)
        return 2
    scene, out, rings = argv[0], argv[1], int(argv[2])
    additive = len(argv) > 3 and argv[3] == "additive"
    warped = len(argv) > 3 and argv[3] == "warped"  # the two A's the PCG's own (rotated) operator
    PatchPlusCycle.omega = float(argv[4]) if len(argv) > 4 else 1.0
    made = simulation.Simulation._preconditioner
    sizes: list[int] = []

    def preconditioner(self, rung, previous=None):
        cycle = made(self, rung, previous)
        if rings <= 0 or isinstance(cycle, (JacobiPreconditioner, PatchPlusCycle)):
            return cycle
        mesh = self.model.mesh
        cracked = crack_nodes(mesh.node_grid_index)
        if not cracked.size:
            return cycle
        nodes = grown(cracked, np.asarray(mesh.hexes, np.int64), rings)
        mask = self.independent.numpy().astype(np.float64)
        C = self.model.constraints.matrix(self.n_nodes) if self.n_hanging else None
        A = assembled_operator(mesh.hexes, mesh.material, mesh.scale, self.model.reference_stiffness(),
                               self.nodal_mass, mask, C, self.c_mass, self.c_stiff)
        dofs = (3 * nodes[:, None] + np.arange(3)).reshape(-1)
        dofs = dofs[mask.reshape(-1)[dofs] > 0]
        A_p = sparse.csr_matrix(A)[dofs][:, dofs].toarray()
        sizes.append(dofs.size)
        operator = (self._A if rung >= len(simulation.PRECISION_RUNGS) - 1 else self._inner) if warped else None
        wrapped = PatchPlusCycle(cycle, dofs, cho_factor(A_p), sparse.csr_matrix(A), additive, operator)
        self._cycles[rung] = wrapped
        return wrapped

    simulation.Simulation._preconditioner = preconditioner
    try:
        from pipeline.cli import main as hexcut

        rc = hexcut(["run", scene, "--out", out, "--no-progress", "--force"])
    finally:
        simulation.Simulation._preconditioner = made
    if sizes:
        print(f"crack_patch_probe: {len(sizes)} patches, {min(sizes)}-{max(sizes)} DoFs")
    return rc


if __name__ == "__main__":
    sys.exit(main())
