"""Hybrid FEM/EFG coupling of the sub-domains within one time step (paper Section 4.2, Algorithm 1).

The step's linear system A y = b over the independent DoFs splits into the sub-domains' interior DoFs
I (block-diagonal: the domains do not touch) and the interface DoFs G shared by two or more domains.
Eliminating I leaves the interface problem S y_G = g, S = A_GG - A_GI A_II^-1 A_IG. It is solved by
preconditioned CG in which

* every application of S is **one domain-parallel solve** (Algorithm 1 steps 1 and 4): all domains at
  once, their interface values held, one PCG launch over the block-diagonal A_II;
* the preconditioner is the **material-aware EFG correction** (steps 2-3): the interface residual drives
  the overlap's EFG system, (c_M M_efg + c_K K_efg) delta = E^T r, delta = 0 on the overlap's outer
  boundary where the FE solution stands (eq. 6's role), and E delta on the interface is the correction.

``coupling_iterations`` bounds the CG iterations (each costs one more domain solve); the result tends
to the monolithic solution as they grow, and a linear field, which the monolithic solution reproduces,
is reproduced at convergence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from scipy.sparse import diags, kron
from scipy.sparse import eye as speye
from scipy.sparse.linalg import splu

from simulate.overlap import Overlap


@dataclass
class CouplingStats:
    iterations: int = 0  #: interface CG iterations of the last solve (domain solves = iterations + 1)
    domain_cg_iterations: int = 0  #: inner PCG iterations of all its domain solves
    residual: float = 0.0  #: ||r_G|| / ||b|| when it stopped


class HybridCoupling:
    def __init__(self, sim, overlap: Overlap, iterations: int, tolerance: float = 0.0,
                 preconditioner: str = "efg"):
        from simulate.simulation import _WarpedStiffnessOperator

        self.sim = sim
        self.overlap = overlap
        self.iterations = int(iterations)
        self.tolerance = float(tolerance)
        self.ids = overlap.nodes.astype(np.int64)
        independent = sim.independent.numpy().astype(np.float64)
        gamma = np.zeros((sim.n_nodes, 3))
        gamma[self.ids[overlap.interface]] = 1.0
        gamma *= independent
        self.gamma = gamma.reshape(-1) > 0  # (3N,) interface DoFs
        self.domain_mask = sim._vec3_array(independent * (1.0 - gamma))
        self.gamma_mask = sim._vec3_array(gamma)
        self._A_dom = _WarpedStiffnessOperator(sim, self.domain_mask)
        self.preconditioner = preconditioner
        # the overlap's EFG system over its free parameters (the outer boundary's stay zero)
        free = np.flatnonzero(np.repeat(~overlap.boundary, 3))
        S = sim.c_stiff * overlap.K + sim.c_mass * diags(np.repeat(overlap.M, 3))
        self.free_param = free
        self.lu = splu(S.tocsr()[free][:, free].tocsc())
        E3 = kron(overlap.E, speye(3), format="csr")
        local_gamma = self.gamma.reshape(-1, 3)[self.ids].reshape(-1)
        self.E3_free = E3[:, free].tocsr()  # FE values at overlap nodes from free parameters
        self.local_gamma = local_gamma
        zeros = np.zeros((sim.n_nodes, 3))
        self._z, self._rhs, self._Az, self._r, self._yd, self._p = (sim._vec3_array(zeros) for _ in range(6))
        self._zero_b = sim._vec3_array(zeros)
        self.stats = CouplingStats()

    # ------------------------------------------------------------------------------ pieces
    def _domain_solve(self, b: wp.array, x_gamma: wp.array, out: wp.array, inv_diag, tol, max_iter) -> int:
        """out = (A_II^-1 (b_I - A_IG x_G), x_G): every domain at once, interface values held."""
        s, k, dev = self.sim, self.sim.k, self.sim.device
        s._A(x_gamma, self._Az)
        wp.copy(self._rhs, b)
        wp.launch(k.lift_rhs, dim=s.n_nodes, device=dev, inputs=[self._rhs, self._Az, self.domain_mask])
        wp.launch(k.masked_copy, dim=s.n_nodes, device=dev, inputs=[out, self.domain_mask, self._yd])
        res = s._pcg.solve(self._A_dom, inv_diag, self._rhs, self._yd, tol, max_iter)
        wp.launch(k.add_lift, dim=s.n_nodes, device=dev, inputs=[self._yd, x_gamma, self.domain_mask, out])
        return res.iterations

    def _interface_residual(self, b: wp.array, y: wp.array) -> np.ndarray:
        """(b - A y) on the interface DoFs, as a (3N,) host vector (zero elsewhere)."""
        s, k = self.sim, self.sim.k
        s._A(y, self._r)
        wp.launch(k.residual_of, dim=s.n_nodes, device=s.device, inputs=[b, self._r, self.gamma_mask])
        return self._r.numpy().astype(np.float64).reshape(-1)

    def _precondition(self, r: np.ndarray) -> np.ndarray:
        if self.preconditioner == "none":
            return r.copy()
        r_local = r.reshape(-1, 3)[self.ids].reshape(-1) * self.local_gamma
        delta = self.lu.solve(self.E3_free.T @ r_local)
        z_local = (self.E3_free @ delta) * self.local_gamma
        z = np.zeros_like(r)
        z.reshape(-1, 3)[self.ids] = z_local.reshape(-1, 3)
        return z

    def _set(self, arr: wp.array, host: np.ndarray) -> None:
        arr.assign(host.reshape(-1, 3).astype(self.sim.np_dtype))

    # ------------------------------------------------------------------------------- solve
    def solve(self, b: wp.array, inv_diag: wp.array, y: wp.array, tol: float, max_iter: int):
        """Solve A y = b (b lifted and masked to the independent DoFs); y holds the warm start."""
        s, k = self.sim, self.sim.k
        b_norm = float(np.sqrt(wp.utils.array_inner(b, b))) or 1.0
        inner = 0
        # x_G from the warm start; y = domain solve around it (step 1)
        wp.launch(k.masked_copy, dim=s.n_nodes, device=s.device, inputs=[y, self.gamma_mask, self._z])
        inner += self._domain_solve(b, self._z, y, inv_diag, tol, max_iter)
        r = self._interface_residual(b, y)
        rel = float(np.linalg.norm(r)) / b_norm
        z = self._precondition(r)
        p = z.copy()
        rz = float(r @ z)
        it = 0
        while it < self.iterations and rel > self.tolerance and rz > 0.0:
            # S p: the domains' response to interface values p (zero load), steps 2-4 in one
            self._set(self._p, p)
            inner += self._domain_solve(self._zero_b, self._p, self._z, inv_diag, tol, max_iter)
            s._A(self._z, self._Az)
            Sp = self._Az.numpy().astype(np.float64).reshape(-1) * self.gamma
            pSp = float(p @ Sp)
            if pSp <= 0.0:
                break
            alpha = rz / pSp
            # y += alpha * (the whole response to p): interior and interface move together
            wp.launch(k.axpy_vec3, dim=s.n_nodes, device=s.device, inputs=[self._z, k.scalar(alpha), y])
            r = r - alpha * Sp
            rel = float(np.linalg.norm(r)) / b_norm
            z = self._precondition(r)
            rz_new = float(r @ z)
            p = z + (rz_new / rz) * p
            rz = rz_new
            it += 1
        self.stats = CouplingStats(iterations=it, domain_cg_iterations=inner, residual=rel)
        return inner, rel
