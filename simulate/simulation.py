"""Time stepping of the co-rotational hex FEM on a Warp device.

Dynamic analysis, backward Euler linearised once per step about the current rotations (R fixed within
the step), Rayleigh damping C = alpha M + beta K_R, solved for the velocity increment dv:

    [(1 + alpha dt) M + (beta dt + dt^2) K_R] dv = dt (f_ext(t+dt) - f_int(u) - alpha M v - (beta + dt) K_R v)
    v <- v + dv,  u <- u + dt v

Static analysis solves K_R du = f_ext - f_int(u) per load increment (a fixed-point on R when
co-rotational; exact in one solve when linear).

Prescribed DoFs are eliminated by lifting: with g the prescribed increment, the solver works on
P (A) P y = P (b - A g) over the free DoFs (P the free mask) and the increment is y + g. The
operator is matrix-free (simulate.kernels.elastic) and solved by the Jacobi PCG of
simulate.kernels.pcg, warm-started from the previous increment. All state is per node or per
element, so cutting can add DoFs by growing these arrays.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from simulate.boundary import ResolvedBoundary
from simulate.kernels.elastic import elastic_kernels, element_forces, element_rotations
from simulate.kernels.pcg import JacobiPCG
from simulate.model import Model
from simulate.settings import SolverSettings


@dataclass(frozen=True)
class StepStats:
    step: int
    time: float
    wall_s: float
    cg_iterations: int  #: summed over the solves of the step
    residual: float  #: relative PCG residual of the last solve
    nonlinear_iterations: int
    kinetic_energy: float
    elastic_energy: float
    external_work: float  #: cumulative work of the external forces (not of prescribed motion)
    coupling_iterations: int = 0  #: hybrid: coupling iterations of the step's last solve
    coupling_residual: float = 0.0  #: hybrid: interface residual ||r_G|| / ||b|| when they stopped


def pick_device(requested: str) -> str:
    if requested == "cpu":
        return "cpu"
    if requested == "cuda":
        if not wp.is_cuda_available():
            raise RuntimeError("solver.device is 'cuda' but no CUDA device is available")
        return "cuda:0"
    return "cuda:0" if wp.is_cuda_available() else "cpu"


class _WarpedStiffnessOperator:
    """out = P (c_mass M + c_stiff K_R) P x + (I - P) x, P the free mask (ones: the raw operator).

    With hanging nodes the stiffness part is C^T K_R C (C the constraint interpolation): the masked
    x is expanded onto the hanging nodes, multiplied element by element, and the hanging rows of the
    product are gathered back onto their masters (M is the row-sum lumped C^T M C)."""

    def __init__(self, sim: Simulation, mask: wp.array):
        self._sim = sim
        self._mask = mask

    def __call__(self, x: wp.array, out: wp.array) -> None:
        s, k = self._sim, self._sim.k
        s._scatter.zero_()
        if s.n_hanging:
            wp.launch(k.masked_copy, dim=s.n_nodes, device=s.device, inputs=[x, self._mask, s._expanded])
            s.expand(s._expanded)
            wp.launch(k.stiffness_apply, dim=s.n_elements, device=s.device,
                      inputs=[s._expanded, s.ones, s.hexes, s.material, s.scale, s.K_table, s.R, s._scatter])
            s.gather(s._scatter)
        else:
            wp.launch(k.stiffness_apply, dim=s.n_elements, device=s.device,
                      inputs=[x, self._mask, s.hexes, s.material, s.scale, s.K_table, s.R, s._scatter])
        wp.launch(k.operator_finalize, dim=s.n_nodes, device=s.device,
                  inputs=[x, x, s._scatter, s.mass, self._mask, k.scalar(s.c_mass), k.scalar(s.c_stiff),
                          k.scalar(1.0), k.scalar(0.0), out])


class Simulation:
    """``Simulation(model, boundary, settings).step()`` advances one step and returns its StepStats."""

    def __init__(self, model: Model, boundary: ResolvedBoundary, settings: SolverSettings, device: str | None = None):
        self.settings = settings
        self.device = wp.get_device(device or pick_device(settings.device))
        scalar = wp.float32 if settings.precision == "float32" else wp.float64
        self.np_dtype = np.float32 if scalar == wp.float32 else np.float64
        self.k = k = elastic_kernels(scalar)
        mesh = model.mesh
        self.model = model
        self.boundary = boundary
        self.n_nodes, self.n_elements = mesh.n_nodes, mesh.n_elements
        self.dynamic = settings.analysis == "dynamic"

        vec = self._vec3_array
        dev = self.device
        self.X = vec(mesh.nodes)
        self.hexes = wp.array(mesh.hexes.astype(np.int32), dtype=wp.int32, device=dev)
        self.material = wp.array(mesh.material.astype(np.int32), dtype=wp.int32, device=dev)
        self.scale = wp.array(mesh.scale.astype(self.np_dtype), dtype=scalar, device=dev)
        self.K_table = wp.array(model.reference_stiffness().astype(self.np_dtype), dtype=k.mat33, device=dev)
        self.G_ref = vec(model.reference_center_gradients())
        self.nodal_mass = model.lumped_mass()
        c = model.constraints
        self.n_hanging = c.count
        free_mask = np.asarray(boundary.free_mask, dtype=np.float64).copy()
        if self.n_hanging:
            # hanging nodes follow their masters: never prescribed, never solved for; their mass and
            # loads go to the masters (row-sum lumped C^T M C, C^T f)
            free_mask[c.node] = 1.0
            self.nodal_mass = c.matrix(self.n_nodes).T @ self.nodal_mass
            self.c_node = wp.array(c.node.astype(np.int32), dtype=wp.int32, device=dev)
            self.c_row_ptr = wp.array(c.row_ptr.astype(np.int32), dtype=wp.int32, device=dev)
            self.c_master = wp.array(c.master.astype(np.int32), dtype=wp.int32, device=dev)
            self.c_weight = wp.array(c.weight.astype(self.np_dtype), dtype=scalar, device=dev)
        independent = free_mask.copy()
        independent[c.node] = 0.0
        self.mass = wp.array(self.nodal_mass.astype(self.np_dtype), dtype=scalar, device=dev)
        self.free = vec(free_mask)  #: 0 on prescribed DoFs
        self.independent = vec(independent)  #: 0 on prescribed and hanging DoFs: what PCG solves for
        self.ones = vec(np.ones((self.n_nodes, 3)))

        n_p = max(len(boundary.force_curves), 1)
        n_q = max(len(boundary.target_curves), 1)
        self._force_patterns = self._patterns(boundary.force_patterns, n_p)
        self._target_patterns = self._patterns(boundary.target_patterns, n_q)

        # state and work arrays (element-centric: everything is per node or per element)
        self.u = vec(np.zeros((self.n_nodes, 3)))
        self.v = vec(np.zeros((self.n_nodes, 3)))
        self.R = wp.array(np.tile(np.eye(3, dtype=self.np_dtype), (self.n_elements, 1, 1)), dtype=k.mat33, device=dev)
        zeros = [vec(np.zeros((self.n_nodes, 3))) for _ in range(12)]
        (self.f_int, self.kv, self.f_ext, self._f_ext_old, self._target, self._b, self._g, self._Ag,
         self._y, self._du, self._scatter, self._diag) = zeros
        self._dx = vec(np.zeros((self.n_nodes, 3)))  # the step's increment, P y + g
        self._expanded = vec(np.zeros((self.n_nodes, 3)))
        self._inv_diag = vec(np.ones((self.n_nodes, 3)))
        self._elem_energy = wp.zeros(self.n_elements, dtype=scalar, device=dev)
        self._node_kinetic = wp.zeros(self.n_nodes, dtype=scalar, device=dev)
        self._node_work = wp.zeros(self.n_nodes, dtype=scalar, device=dev)

        self.c_mass, self.c_stiff = self._coefficients()
        self._A = _WarpedStiffnessOperator(self, self.independent)
        self._A_raw = _WarpedStiffnessOperator(self, self.ones)
        self._pcg = JacobiPCG(self.n_nodes, scalar, dev, check_every=8 if self.device.is_cuda else 1)
        self.coupling = self._build_coupling()
        self.step_index = 0
        self.time = 0.0
        self.external_work = 0.0
        self._force_weights = wp.zeros(n_p, dtype=scalar, device=dev)
        self._target_weights = wp.zeros(n_q, dtype=scalar, device=dev)
        self._set_external(0.0, self.f_ext)
        self._refresh()

    # ----------------------------------------------------------------- helpers
    def _build_coupling(self):
        """The hybrid FEM/EFG coupling, when asked for and two sub-domains meet somewhere."""
        s = self.settings
        if s.coupling != "hybrid":
            return None
        from simulate.hybrid import HybridCoupling
        from simulate.overlap import build_overlap, interface_nodes

        interface = interface_nodes(self.model)
        if not interface.any():
            return None  # homogeneous, or pieces that do not touch: no interface, no meshless layer
        self.overlap = build_overlap(self.model, s.overlap_layers, interface=interface)
        return HybridCoupling(self, self.overlap, s.coupling_iterations, s.coupling_tolerance,
                              memory=s.coupling_memory, warmup=s.coupling_warmup)

    def expand(self, x: wp.array) -> None:
        """x[hanging] <- interpolation of x at their masters (no-op without hanging nodes)."""
        if self.n_hanging:
            wp.launch(self.k.constraint_expand, dim=self.n_hanging, device=self.device,
                      inputs=[x, self.c_node, self.c_row_ptr, self.c_master, self.c_weight])

    def gather(self, f: wp.array) -> None:
        """f <- C^T f: hanging nodes' forces to their masters (no-op without hanging nodes)."""
        if self.n_hanging:
            wp.launch(self.k.constraint_gather, dim=self.n_hanging, device=self.device,
                      inputs=[f, self.c_node, self.c_row_ptr, self.c_master, self.c_weight])

    def _vec3_array(self, a: np.ndarray) -> wp.array:
        return wp.array(np.ascontiguousarray(a, dtype=self.np_dtype), dtype=self.k.vec3, device=self.device)

    def _patterns(self, patterns: np.ndarray, count: int) -> wp.array:
        p = patterns if len(patterns) else np.zeros((1, self.n_nodes, 3))
        return wp.array(np.ascontiguousarray(p[:count], dtype=self.np_dtype), dtype=self.k.vec3, device=self.device)

    def _coefficients(self) -> tuple[float, float]:
        s = self.settings
        if self.dynamic:
            return 1.0 + s.rayleigh_alpha * s.dt, s.rayleigh_beta * s.dt + s.dt * s.dt
        return 0.0, 1.0

    def _combine(self, patterns: wp.array, w: wp.array, curves, t: float, out: wp.array) -> None:
        """out = sum_p curve_p(t) * patterns[p] (one small host-to-device copy of the weights w)."""
        weights = np.array([c(t) for c in curves] or [0.0], dtype=self.np_dtype)
        w.assign(weights)
        wp.launch(self.k.combine_patterns, dim=self.n_nodes, device=self.device,
                  inputs=[patterns, w, len(weights), out])

    def _set_external(self, t: float, out: wp.array) -> None:
        self._combine(self._force_patterns, self._force_weights, self.boundary.force_curves, t, out)

    def _refresh(self) -> None:
        """Rotations, internal forces, K_R v and element energies for the current state."""
        if self.settings.corotational:
            element_rotations(self.X, self.u, self.hexes, self.scale, self.G_ref, self.R,
                              tol=1e-6 if self.np_dtype == np.float32 else 1e-12)
        element_forces(self.X, self.u, self.v, self.hexes, self.material, self.scale, self.K_table, self.R,
                       self.f_int, self.kv, self._elem_energy)

    def _solve(self, t_new: float) -> tuple[int, float]:
        """Assemble the right-hand side for time t_new, lift the prescribed DoFs, solve; increment in self._dx."""
        k, dev, s = self.k, self.device, self.settings
        if self.dynamic:
            wp.launch(k.dynamic_rhs, dim=self.n_nodes, device=dev,
                      inputs=[self.f_ext, self.f_int, self.kv, self.v, self.mass, k.scalar(s.dt),
                              k.scalar(s.rayleigh_alpha), k.scalar(s.rayleigh_beta), self._b])
        else:
            wp.launch(k.static_rhs, dim=self.n_nodes, device=dev, inputs=[self.f_ext, self.f_int, self._b])
        self.gather(self._b)
        self._combine(self._target_patterns, self._target_weights, self.boundary.target_curves, t_new, self._target)
        wp.launch(k.constraint_increment, dim=self.n_nodes, device=dev,
                  inputs=[self._target, self.u, self.v, self.free, k.scalar(1.0 / s.dt), int(self.dynamic), self._g])
        self._A_raw(self._g, self._Ag)
        wp.launch(k.lift_rhs, dim=self.n_nodes, device=dev, inputs=[self._b, self._Ag, self.independent])
        self._diag.zero_()
        wp.launch(k.stiffness_diagonal, dim=self.n_elements, device=dev,
                  inputs=[self.hexes, self.material, self.scale, self.K_table, self.R, self._diag])
        wp.launch(k.jacobi_inverse, dim=self.n_nodes, device=dev,
                  inputs=[self._diag, self.mass, self.independent, k.scalar(self.c_mass), k.scalar(self.c_stiff),
                          self._inv_diag])
        if self.coupling is not None:
            iterations, residual = self.coupling.solve(self._b, self._inv_diag, self._y, s.tolerance,
                                                       s.max_iterations)
            wp.launch(k.add_lift, dim=self.n_nodes, device=dev, inputs=[self._y, self._g, self.independent,
                                                                        self._dx])
            self.expand(self._dx)
            return iterations, residual
        result = self._pcg.solve(self._A, self._inv_diag, self._b, self._y, s.tolerance, s.max_iterations)
        wp.launch(k.add_lift, dim=self.n_nodes, device=dev, inputs=[self._y, self._g, self.independent, self._dx])
        self.expand(self._dx)
        return result.iterations, result.relative_residual

    # ----------------------------------------------------------------- API
    def step(self) -> StepStats:
        start = time.perf_counter()
        k, dev, s = self.k, self.device, self.settings
        t_new = (self.step_index + 1) * s.dt
        self._f_ext_old.assign(self.f_ext)
        self._set_external(t_new, self.f_ext)
        cg_total, nonlinear, rel = 0, 0, 0.0
        if self.dynamic:
            iters, rel = self._solve(t_new)
            cg_total, nonlinear = iters, 1
            wp.launch(k.advance_dynamic, dim=self.n_nodes, device=dev,
                      inputs=[self._dx, k.scalar(s.dt), self.u, self.v, self._du])
            self._refresh()
        else:
            self._du.zero_()
            u_norm_prev = None
            for nonlinear in range(1, s.nonlinear_iterations + 1):  # noqa: B007 (the count is reported)
                iters, rel = self._solve(t_new)
                cg_total += iters
                wp.launch(k.advance_static, dim=self.n_nodes, device=dev, inputs=[self._dx, self.u, self._du])
                self._refresh()
                if not s.corotational:
                    break  # linear: one solve is exact
                inc = float(np.sqrt(wp.utils.array_inner(self._dx, self._dx)))
                u_norm = float(np.sqrt(wp.utils.array_inner(self.u, self.u)))
                if inc <= s.nonlinear_tolerance * max(u_norm, 1e-300) or (u_norm_prev == u_norm):
                    break
                u_norm_prev = u_norm
            self._y.zero_()
        wp.launch(k.node_energies, dim=self.n_nodes, device=dev,
                  inputs=[self.mass, self.v, self._f_ext_old, self.f_ext, self._du, self._node_kinetic,
                          self._node_work])
        kinetic = float(wp.utils.array_sum(self._node_kinetic))
        elastic = float(wp.utils.array_sum(self._elem_energy))
        self.external_work += float(wp.utils.array_sum(self._node_work))
        self.step_index += 1
        self.time = t_new
        wp.synchronize_device(dev)
        return StepStats(
            step=self.step_index, time=t_new, wall_s=time.perf_counter() - start, cg_iterations=cg_total,
            residual=rel, nonlinear_iterations=nonlinear, kinetic_energy=kinetic, elastic_energy=elastic,
            external_work=self.external_work,
            coupling_iterations=self.coupling.stats.iterations if self.coupling is not None else 0,
            coupling_residual=self.coupling.stats.residual if self.coupling is not None else 0.0,
        )

    def displacement(self) -> np.ndarray:
        return self.u.numpy().astype(np.float64)

    def velocity(self) -> np.ndarray:
        return self.v.numpy().astype(np.float64)

    def solver_guess(self) -> np.ndarray:
        """The PCG warm start of the next step (the last velocity or displacement increment)."""
        return self._y.numpy().astype(np.float64)

    def rotations(self) -> np.ndarray:
        return self.R.numpy().astype(np.float64)

    def restore(self, step: int, time: float, external_work: float, u: np.ndarray, v: np.ndarray,
                guess: np.ndarray | None = None) -> None:
        """Continue from a checkpoint taken after ``step`` steps (``guess``: the PCG warm start)."""
        self.step_index, self.time, self.external_work = int(step), float(time), float(external_work)
        if guess is not None:
            self._y.assign(np.ascontiguousarray(guess, dtype=self.np_dtype))
        self._set_external(self.time, self.f_ext)
        self.set_state(u, v)

    def set_state(self, u: np.ndarray | None = None, v: np.ndarray | None = None) -> None:
        """Replace displacement and/or velocity (initial conditions, restarts) and refresh forces."""
        if u is not None:
            self.u.assign(np.ascontiguousarray(u, dtype=self.np_dtype))
        if v is not None:
            self.v.assign(np.ascontiguousarray(v, dtype=self.np_dtype))
        self.expand(self.u)
        self.expand(self.v)
        self._refresh()
