"""Hybrid FEM/EFG coupling of the sub-domains within one time step (paper Section 4.2, Algorithm 1).

The step's linear system A y = b over the independent DoFs splits into the sub-domains' interior DoFs
I (block-diagonal: the domains do not touch) and the interface DoFs G shared by two or more domains.
Holding the interface at x_G, one **domain-parallel solve** (all domains in one PCG launch over the
block-diagonal A_II) gives the interiors; what is left is the interface residual
r_G = (b - A y)_G = g - S x_G, with S = A_GG - A_GI A_II^-1 A_IG the interface Schur complement.

Algorithm 1 as implemented: (1) one domain-parallel solve around the predicted interface values
(the warm start: the last increment); then per coupling iteration

2. the interface residual drives the overlap's **material-aware EFG system**,
   (c_M M_efg + c_K K_efg) delta = E^T r_G, delta = 0 on the overlap's outer boundary where the FE
   solution stands (eq. 6's role); E delta on the interface is the correction d;
3. d moves the interface, which the domains feel as the corrective force -A_IG d;
4. the domains' response z to d (one more domain-parallel solve, zero load), and y += alpha z with
   the energy-optimal alpha: the final solution of this iteration. ``correction_field`` is what the
   iterations changed in the step's increment (written as ``efg_correction``).

A local correction cannot move a floating sub-domain by itself (benchmarks/NOTES.md), so the
correction is two-level: each pair (d, S d = (A z)_G) is kept in a **memory** (as measured, at unit
energy) carried across iterations and time steps, and a correction is the Galerkin solve in the
remembered directions (with their measured Gram matrix) plus the EFG correction of what is left, made
S-orthogonal to them (deflation). Within a step this is a Krylov method with full memory (GCR);
across steps the memory keeps what the interface learned, so in small strain one coupling iteration
per step (two domain solves, as in the paper) follows the monolithic solution. The memory is kept in
each interface node's co-rotated frame (exact for rigid rotation); when its predicted response misses
the measured one (bending changes S), it is dropped and learnt again with the warm-up's budget.
The first solve, with nothing remembered, iterates until converged (at most ``warmup``).

The result tends to the monolithic solution as the iterations grow, and a linear field, which the
monolithic solution reproduces, is reproduced at convergence (tests/test_hybrid.py).
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import warp as wp
from scipy.sparse import coo_matrix as sparse_matrix
from scipy.sparse import diags, kron
from scipy.sparse import eye as speye
from scipy.sparse.linalg import splu

from simulate.index_ranges import distinct
from simulate.overlap import Overlap


@dataclass
class CouplingStats:
    iterations: int = 0  #: coupling iterations of the last solve (domain solves = iterations + 1)
    domain_cg_iterations: int = 0  #: inner PCG iterations of all its domain solves
    residual: float = 0.0  #: ||r_G|| / ||b|| when it stopped
    initial_residual: float = 0.0  #: ||r_G|| / ||b|| after the first domain solve
    memory: int = 0  #: remembered interface directions
    forgotten: int = 0  #: 1 when the memory was found stale and learnt again in this solve
    domain_reason: str = "converged"  #: the first domain solve of the step that did not converge says why
    #: the interface residual reached its target (coupling_tolerance x its first, or the loads' floor); False:
    #: it stopped at coupling_iterations (or on a direction without energy) above it
    reached: bool = True


class HybridCoupling:
    def __init__(self, sim, overlap: Overlap, iterations: int, tolerance: float = 0.0,
                 preconditioner: str = "efg", memory: int = 100, warmup: int = 60):
        if preconditioner not in ("efg", "none"):
            raise ValueError(f"preconditioner must be 'efg' or 'none', not {preconditioner!r}")
        self.sim = weakref.proxy(sim)  # the simulation owns this coupling: no reference cycle between them
        self.overlap = overlap
        self.iterations = int(iterations)
        self.tolerance = float(tolerance)
        self.memory_size = int(memory)
        self.warmup = int(warmup)
        self.drift_limit = 0.3  #: relative mismatch of the memory's predicted response that makes it stale
        self.preconditioner = preconditioner
        self.ids = overlap.nodes.astype(np.int64)
        independent = sim.independent.numpy().astype(np.float64)
        gamma = np.zeros((sim.n_nodes, 3))
        gamma[self.ids[overlap.interface]] = 1.0
        gamma *= independent
        self.gamma_dofs = np.flatnonzero(gamma.reshape(-1) > 0)  # interface DoFs in the (3N,) layout
        self.domain_mask = sim.vec3_array(independent * (1.0 - gamma))
        self.gamma_mask = sim.vec3_array(gamma)
        self._A_dom = sim.operator(self.domain_mask)
        #: the domain solves' preconditioner: a geometric V-cycle over the domain mask where the run uses multigrid
        #: (the interface held: the coarse levels see each domain clamped along it), else Jacobi
        self._dom_inv = self._dom_cycle = None
        if sim.settings.preconditioner == "multigrid":
            from simulate.kernels.pcg import JacobiPreconditioner
            from simulate.multigrid import build_hierarchy
            from simulate.preconditioner import MultigridPreconditioner

            mesh, model = sim.model.mesh, sim.model
            C = model.constraints.matrix(sim.n_nodes) if model.constraints.count else None
            hierarchy = build_hierarchy(mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale,
                                        model.reference_stiffness(), sim.nodal_mass, independent * (1.0 - gamma), C,
                                        sim.c_mass, sim.c_stiff)
            self._dom_inv = sim.vec3_array(np.ones((sim.n_nodes, 3)))
            sim.ops.jacobi_inverse(self.domain_mask, self._dom_inv)
            self._dom_cycle = MultigridPreconditioner(hierarchy, self._A_dom, JacobiPreconditioner(self._dom_inv),
                                                      wp.float64, sim.device)
        # the overlap's EFG system over its free parameters (the outer boundary's stay zero)
        free = np.flatnonzero(np.repeat(~overlap.boundary, 3))
        S = sim.c_stiff * overlap.K + sim.c_mass * diags(np.repeat(overlap.M, 3))
        # S is symmetric: a symmetric fill-reducing ordering. On the Armadillo's whole-body overlap (33,300 DoFs,
        # 33M nonzeros) it factorised in 233 s against 471 s with SuperLU's default COLAMD, with 4% less fill on
        # the bar's (benchmarks/RESULTS.md, "The hybrid coupling on the Armadillo")
        self.lu = splu(S.tocsr()[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A")
        E3 = kron(overlap.E, speye(3), format="csr")
        self.E3_free = E3[:, free].tocsr()  # FE values at the overlap nodes from its free parameters
        # interface DoF j <-> row of the overlap's (3n,) local layout
        local_of_global = np.full(sim.n_nodes * 3, -1, np.int64)
        local_of_global[(self.ids[:, None] * 3 + np.arange(3)).reshape(-1)] = np.arange(3 * len(self.ids))
        self.gamma_local = local_of_global[self.gamma_dofs]
        n_g = len(self.gamma_dofs)
        # interface nodes and the elements around them: the memory is kept in their co-rotated frame
        nodes = distinct(self.gamma_dofs // 3)
        node_row = np.full(sim.n_nodes, -1, np.int64)
        node_row[nodes] = np.arange(len(nodes))
        self._slot = node_row[self.gamma_dofs // 3] * 3 + self.gamma_dofs % 3  # gamma DoF -> (node, axis)
        hexes = sim.model.mesh.hexes
        touch = np.isin(hexes, nodes)
        e, corner = np.nonzero(touch)
        self._around = sparse_matrix((np.ones(len(e)), (node_row[hexes[e, corner]], e)),
                                     shape=(len(nodes), len(hexes))).tocsr()
        self._around_elements = distinct(e)
        self._around = self._around[:, self._around_elements]
        self._n_gnodes = len(nodes)
        self.W = np.zeros((n_g, 0))  # remembered directions, as measured, unit energy: diag(W^T S W) = 1
        self.SW = np.zeros((n_g, 0))  # and their measured responses S W
        self._ginv = None  # (W^T S W)^+, recomputed when the memory changes
        self._Q = None  # (n, 3, 3) interface node rotations of the current solve (co-rotational)
        zeros = np.zeros((sim.n_nodes, 3))
        self._rhs, self._Az, self._r, self._yd, self._xg, self._y1, self._z, self._zero_b, self._corr = (
            sim.vec3_array(zeros) for _ in range(9))
        self.stats = CouplingStats()
        self._domain_reason = "converged"

    # ------------------------------------------------------------------------------ pieces
    def _domain_solve(self, b: wp.array, x_gamma: wp.array, out: wp.array, inv_diag, tol, max_iter) -> int:
        """out = (A_II^-1 (b_I - A_IG x_G), x_G): every domain in one PCG launch, the interface held;
        out's interior is the warm start."""
        s, k, dev = self.sim, self.sim.k, self.sim.device
        s.step_operator(x_gamma, self._Az)
        wp.copy(self._rhs, b)
        wp.launch(k.lift_rhs, dim=s.n_nodes, device=dev, inputs=[self._rhs, self._Az, self.domain_mask])
        wp.launch(k.masked_copy, dim=s.n_nodes, device=dev, inputs=[out, self.domain_mask, self._yd])
        res = s.pcg64.solve(self._A_dom, self._dom_cycle if self._dom_cycle is not None else inv_diag, self._rhs,
                            self._yd, tol, max_iter)
        wp.launch(k.add_lift, dim=s.n_nodes, device=dev, inputs=[self._yd, x_gamma, self.domain_mask, out])
        if not res.converged and self._domain_reason == "converged":
            self._domain_reason = res.reason
        return res.iterations

    def _response(self, z: wp.array) -> np.ndarray:
        """S d from the domains' response z to interface values d under zero load: (A z)_G."""
        s = self.sim
        s.step_operator(z, self._r)
        return self._r.numpy().astype(np.float64).reshape(-1)[self.gamma_dofs]

    def _scatter(self, d: np.ndarray) -> np.ndarray:
        x = np.zeros(self.sim.n_nodes * 3)
        x[self.gamma_dofs] = d
        return x.reshape(-1, 3).astype(self.sim.np_dtype)

    def _interface_residual(self, b: wp.array, y: wp.array) -> np.ndarray:
        """(b - A y) on the interface DoFs, (n_G,) float64."""
        s, k = self.sim, self.sim.k
        s.step_operator(y, self._r)
        wp.launch(k.residual_of, dim=s.n_nodes, device=s.device, inputs=[b, self._r, self.gamma_mask])
        return self._r.numpy().astype(np.float64).reshape(-1)[self.gamma_dofs]

    def _efg(self, r: np.ndarray) -> np.ndarray:
        """The material-aware EFG correction of an interface residual (steps 2-3). Under co-rotation
        the overlap's (unrotated) EFG system is applied in each interface node's co-rotated frame,
        as the warped FE stiffness is: Q E(Q^T r)."""
        if self.preconditioner == "none":
            return r.copy()
        Q = self._Q
        if Q is not None:
            r = self._rotate(Q, r[:, None], transpose=True)[:, 0]
        r_local = np.zeros(self.E3_free.shape[0])
        r_local[self.gamma_local] = r
        delta = self.lu.solve(self.E3_free.T @ r_local)
        d = (self.E3_free @ delta)[self.gamma_local]
        return d if Q is None else self._rotate(Q, d[:, None])[:, 0]

    def _gram_inverse(self) -> np.ndarray:
        """(W^T S W)^+ of the memory as measured, symmetrised (the pairs are not orthogonalised; the
        pseudo-inverse drops combinations of nearly dependent ones)."""
        if self._ginv is None:
            G = self.W.T @ self.SW
            lam, V = np.linalg.eigh(0.5 * (G + G.T))
            keep = lam > 1e-8 * (lam.max() if lam.size else 0.0)
            self._ginv = (V[:, keep] / lam[keep]) @ V[:, keep].T
        return self._ginv

    def _correction(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Two-level correction d: Galerkin in the remembered directions, EFG for the rest (deflated).
        Also returns what the memory predicts for W^T S d, (S W)^T d."""
        Gi = self._gram_inverse()
        c = Gi @ (self.W.T @ r)
        fine = self._efg(r - self.SW @ c)
        fine -= self.W @ (Gi @ (self.SW.T @ fine))
        d = self.W @ c + fine
        return d, self.SW.T @ d

    def _node_rotations(self) -> np.ndarray:
        """(n, 3, 3) rotation of each interface node: the polar factor of its elements' mean rotation."""
        R = self.sim.R.numpy().astype(np.float64).reshape(-1, 9)[self._around_elements]
        mean = (self._around @ R).reshape(-1, 3, 3)
        u, _, vt = np.linalg.svd(mean)
        q = u @ vt
        flip = np.linalg.det(q) < 0
        if flip.any():
            u[flip, :, -1] *= -1
            q = u @ vt
        return q

    def _rotate(self, Q: np.ndarray, V: np.ndarray, transpose: bool = False) -> np.ndarray:
        """Rotate columns of interface vectors V (n_G, m) node by node: Q v (or Q^T v)."""
        if V.shape[1] == 0:
            return V
        full = np.zeros((self._n_gnodes * 3, V.shape[1]))
        full[self._slot] = V
        full = full.reshape(self._n_gnodes, 3, -1)
        out = np.einsum("nji,njm->nim" if transpose else "nij,njm->nim", Q, full)
        return out.reshape(-1, V.shape[1])[self._slot]

    def _remember(self, d: np.ndarray, Sd: np.ndarray) -> None:
        """Add a measured pair (d, S d), scaled to unit energy, unless the memory already spans it (its
        energy outside the memory's span, from the Gram matrix, under 1e-3 of its energy: it would add
        only round-off). The pair is kept as measured, not orthogonalised against the memory: subtracting
        remembered pairs would add their measurement errors to it, and over hundreds of steps those
        errors compound (a bar at rest relearnt its memory every step that way)."""
        energy = float(d @ Sd)
        if not energy > 0.0:
            return
        proj = self.SW.T @ d
        new = energy - float(proj @ (self._gram_inverse() @ proj))
        if not new > 1e-3 * energy:
            return
        scale = 1.0 / np.sqrt(energy)
        keep = max(self.memory_size - 1, 0)
        self.W = np.column_stack([self.W[:, -keep:] if keep else self.W[:, :0], d * scale])
        self.SW = np.column_stack([self.SW[:, -keep:] if keep else self.SW[:, :0], Sd * scale])
        self._ginv = None

    def memory_state(self) -> dict[str, np.ndarray]:
        """What the coupling carries from step to step (for a checkpoint): the remembered pairs, and the
        last response solve (the warm start of the next one)."""
        return {"W": self.W.copy(), "SW": self.SW.copy(), "z": self._z.numpy().astype(np.float64)}

    def restore_memory(self, state: dict[str, np.ndarray]) -> None:
        """Take back a checkpoint's memory_state, so a resumed run continues as the uninterrupted one."""
        W, SW = np.asarray(state["W"], np.float64), np.asarray(state["SW"], np.float64)
        if W.shape != SW.shape or W.shape[0] != len(self.gamma_dofs):
            raise ValueError(f"coupling memory of shape {W.shape} does not fit {len(self.gamma_dofs)} interface DoFs")
        self.W, self.SW, self._ginv = W, SW, None
        if "z" in state:
            self._z.assign(np.ascontiguousarray(state["z"], dtype=self.sim.np_dtype))

    def forget(self) -> None:
        """Drop the memory (after a change of the operator that is not slow, e.g. new DoFs)."""
        self.W = self.W[:, :0]
        self.SW = self.SW[:, :0]
        self._ginv = None

    # ------------------------------------------------------------------------------- solve
    def solve(self, b: wp.array, inv_diag: wp.array, y: wp.array, tol: float, max_iter: int):
        """Solve A y = b (b lifted and masked to the independent DoFs); y holds the warm start."""
        s, k = self.sim, self.sim.k
        b_norm = float(np.sqrt(wp.utils.array_inner(b, b))) or 1.0
        self._domain_reason = "converged"
        Q = self._Q = self._node_rotations() if s.settings.corotational else None
        if self._dom_cycle is not None:  # the step's rotations: the diagonal and the cycle's coarse frames
            s.ops.jacobi_inverse(self.domain_mask, self._dom_inv)
            if s.settings.corotational:
                self._dom_cycle.update_rotations(s.R)
        if Q is not None:  # the remembered pairs, from their co-rotated frame into today's
            self.W, self.SW = self._rotate(Q, self.W), self._rotate(Q, self.SW)
        # step 1: domain solve around the predicted interface values (the warm start)
        wp.launch(k.masked_copy, dim=s.n_nodes, device=s.device, inputs=[y, self.gamma_mask, self._xg])
        inner = self._domain_solve(b, self._xg, y, inv_diag, tol, max_iter)
        wp.copy(self._y1, y)
        r = self._interface_residual(b, y)
        rel = first = float(np.linalg.norm(r)) / b_norm
        it, forgotten = 0, 0
        # with nothing remembered yet, iterate until converged (at most `warmup`): the memory starts good
        cap = self.iterations if self.W.shape[1] else max(self.iterations, self.warmup)
        # an interface already balanced to 1e-6 of the loads (a tighter coupling tolerance if asked,
        # never below the PCG's) needs nothing: at rest a relative target chases round-off and teaches
        # the memory noise (a 5,000-step run of the beams diverged that way). The loads in b's units:
        # the step's impulse dt f_ext (dynamic; f_ext static) plus the prescribed motion's A g.
        f_ext = float(np.sqrt(wp.utils.array_inner(s.f_ext, s.f_ext)))
        lift = s.prescribed_load
        loads = (s.settings.dt * f_ext if s.dynamic else f_ext) + float(np.sqrt(wp.utils.array_inner(lift, lift)))
        floor = max(tol, min(1e-6, self.tolerance)) * loads / b_norm
        # the memory's pairs must be exact: the responses are solved tighter than the step (float64)
        tight = min(tol, 1e-12) if s.np_dtype == np.float64 else tol
        target = max(self.tolerance * first, floor)
        while it < cap and rel > target:
            d, promised = self._correction(r)  # steps 2-3: the material-aware correction
            # step 4: the domains' response to the corrected interface, all domains in one solve
            self._xg.assign(self._scatter(d))
            inner += self._domain_solve(self._zero_b, self._xg, self._z, inv_diag, tight, max_iter)
            Sd = self._response(self._z)
            dSd = float(d @ Sd)
            if not dSd > 0.0:
                break
            # the memory predicts its own part of the response, W^T S d = (S W)^T d; far from it at the
            # first correction, S has moved on since (the rotations): learn it again, with the warm-up's
            # budget
            if it == 0 and promised.size:
                drift = np.linalg.norm(self.W.T @ Sd - promised) / np.sqrt(dSd)  # in energy units
                if drift > self.drift_limit:
                    self.forget()
                    forgotten = 1
                    cap = max(cap, 1 + self.warmup)
            self._remember(d, Sd)
            alpha = float(d @ r) / dSd  # the energy-optimal step along d
            wp.launch(k.axpy_vec3, dim=s.n_nodes, device=s.device, inputs=[self._z, k.scalar(alpha), y])
            r = r - alpha * Sd
            rel = float(np.linalg.norm(r)) / b_norm
            it += 1
        if Q is not None:
            self.W, self.SW = self._rotate(Q, self.W, True), self._rotate(Q, self.SW, True)
        wp.copy(self._corr, y)
        wp.launch(k.axpy_vec3, dim=s.n_nodes, device=s.device, inputs=[self._y1, k.scalar(-1.0), self._corr])
        self.stats = CouplingStats(iterations=it, domain_cg_iterations=inner, residual=rel,
                                   initial_residual=first, memory=self.W.shape[1], forgotten=forgotten,
                                   domain_reason=self._domain_reason,
                                   reached=bool(rel <= target))
        return inner, rel

    def correction_field(self) -> np.ndarray:
        """(N, 3) what the coupling changed in the last solve's increment: final minus the step-1 domain
        solve (zero away from the interfaces' reach; the EFG correction spread by the domains)."""
        return self._corr.numpy().astype(np.float64)
