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
from functools import partial

import numpy as np
import warp as wp

from simulate.amg import AmgHierarchy, AmgPreconditioner, build_amg_hierarchy
from simulate.deflation import (DeflatedPreconditioner, StiffComponents, TurnedModes, build_deflation,
                                stiff_components)
from simulate.anderson import AndersonMixing
from simulate.background import Beside
from simulate.boundary import NodalPatterns, ResolvedBoundary
from simulate.kernels.elastic import (NodeIncidence, combine_patterns, elastic_kernels, element_centres,
                                     element_forces, element_rotations)
from simulate.kernels.precision import rotations_to_single
from simulate.kernels.pcg import (CONVERGED, ITERATION_CAP, NON_FINITE, PCG, STAGNATION, JacobiPreconditioner,
                                  inner_product)
from simulate.model import Model
from simulate.refinement import Refinement
from simulate.multigrid import Hierarchy, build_hierarchy
from simulate.operator import ElementData, MixedPrecisionOperator, SinglePrecisionOperator, WarpedStiffnessOperator
from simulate.hierarchy_patch import patch_hierarchy, with_crack_smoothing
from simulate.refined_hierarchy_patch import patch_refined_hierarchy
from simulate.preconditioner import BlockDiagonalPreconditioner, MultigridPreconditioner, lanczos_estimate
from simulate.state import DeviceState, StateArray
from simulate.settings import BLOCK_SMOOTHING_NU, SMOOTHING_AUTO_CONTRAST, SMOOTHING_AUTO_ELEMENTS, SolverSettings

#: why a static load step failed, besides a linear solve's simulate.kernels.pcg.REASONS
NONLINEAR_CAP = "nonlinear_cap"  #: the co-rotational fixed point did not settle in nonlinear_iterations
NONLINEAR_DIVERGED = "nonlinear_diverged"  #: its increments grew three times in a row
ENERGY_GROWTH = "energy_growth"  #: the elastic energy exceeds twice the work done on the body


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
    converged: bool = True  #: every solve of the step reached its tolerance (and the static fixed point)
    failure: str = ""  #: why not, when not converged: simulate.kernels.pcg.REASONS or a nonlinear reason
    prescribed_work: float = 0.0  #: cumulative work of the reactions on prescribed motion [J]
    refinements: int = 0  #: outer float64 residual evaluations of the step's solves (defect correction)
    #: hybrid: the coupling of the step's last solve reached its target (False: it stopped at
    #: coupling_iterations above coupling_tolerance; the step still converged, to that approximation)
    coupling_reached: bool = True


@dataclass(frozen=True)
class SolveResult:
    """One linear solve of a step (all its refinements)."""

    iterations: int  #: inner PCG iterations, summed
    residual: float  #: ||P (b - A y)|| / ||b||, evaluated in float64 on the final y
    reason: str  #: simulate.kernels.pcg.REASONS
    refinements: int = 0  #: outer (defect-correction) iterations: float64 residual, lower-precision correction

    @property
    def converged(self) -> bool:
        return self.reason == CONVERGED


#: what Warp's native library prints on stderr at initialisation when it finds no CUDA driver
CUDA_DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"


def init_warp() -> str:
    """Initialise Warp (once; again is a no-op) and return the CUDA-driver warning it gave, if any.

    Warp's native library probes for a CUDA driver at ``wp.init()`` whatever device a run uses, and without
    one prints ``Warp CUDA warning: Could not find or load the NVIDIA CUDA driver ...`` straight to file
    descriptor 2, which no ``wp.config`` setting silences (warp-lang 1.19). So the initialisation runs with fd 2
    caught: everything else Warp printed is passed on, and the warning goes to the caller, which says it only
    where it matters (a run that asked for cuda), not on every CPU run."""
    import os
    import sys
    import tempfile

    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable fd 2: nothing to keep clean
        wp.init()
        return ""
    with tempfile.TemporaryFile() as caught:
        try:
            os.dup2(caught.fileno(), 2)
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode("utf-8", errors="replace")
    lines = text.splitlines(keepends=True)
    warning = " ".join(line.strip() for line in lines if CUDA_DRIVER_WARNING in line)
    rest = "".join(line for line in lines if CUDA_DRIVER_WARNING not in line)
    if rest:
        sys.stderr.write(rest)
        sys.stderr.flush()
    return warning


def pick_device(requested: str) -> str:
    """The Warp device for ``solver.device`` (auto, cpu, cuda), Warp initialised for it."""
    driver_warning = init_warp()
    if requested == "cpu":
        return "cpu"
    if requested == "cuda":
        if not wp.is_cuda_available():
            why = " (Warp could not find or load the NVIDIA CUDA driver)" if driver_warning else ""
            raise RuntimeError(f"solver.device is 'cuda' but no CUDA device is available{why}")
        return "cuda:0"
    return "cuda:0" if wp.is_cuda_available() else "cpu"




#: the operators float32 iterations run on, cheapest first (simulate.operator), then float64 PCG
PRECISION_RUNGS = ("float32", "mixed", "float64")

#: float64 PCG restarts from the true residual when its recursive one converged ahead of it
_RESTARTS = 3


#: Simulation's per-node float64 vectors (simulate.state), by the state's names; those a clone inherits
_NODE_ARRAYS = ("u", "v", "f_int", "kv", "f_ext", "f_ext_old", "target", "b", "g", "Ag", "y", "du", "r", "dy",
                "reaction", "reaction_old", "u_start", "snap_u", "snap_v", "snap_y", "dx")
_INHERITED = {"u", "v", "y", "u_start", "snap_u", "snap_v", "snap_y"}


def step_coefficients(settings: SolverSettings) -> tuple[float, float]:
    """(c_mass, c_stiff) of a step's operator c_mass M + c_stiff K: backward Euler with Rayleigh damping in a
    dynamic run (the step's unknown scaled by dt^2), K alone in a static one."""
    s = settings
    if s.analysis == "dynamic":
        return 1.0 + s.rayleigh_alpha * s.dt, s.rayleigh_beta * s.dt + s.dt * s.dt
    return 0.0, 1.0


def host_product(operator, vec3, device, x: np.ndarray) -> np.ndarray:
    """``operator``'s A x on host arrays (N, 3) of float64 (the deflation's probes). Bound with
    functools.partial it holds the operator alone, not the Simulation that owns the deflation: no reference cycle
    leaves a cut's old Simulation, its device arrays and graphs, to the collector."""
    out = wp.array(np.zeros_like(x, dtype=np.float64), dtype=vec3, device=device)
    operator.apply(wp.array(np.ascontiguousarray(x, dtype=np.float64), dtype=vec3, device=device), out)
    return out.numpy()


class Simulation:
    """``Simulation(model, boundary, settings).step()`` advances one step and returns its StepStats.

    The state (u, v, rotations, forces, right-hand sides, residuals) is float64 whatever
    ``settings.precision``. ``precision: float32`` runs the PCG iterations on float32 vectors and
    accumulates their corrections into the float64 solution with reliable updates (the residual
    recomputed in float64), so its answer is float64's to the solver tolerance. The float32 iterations
    climb a ladder of operators, each rung only once the cheaper one stopped paying in this run
    (``notes`` says when): PRECISION_RUNGS[0] the product in float32 (the stiffness table rounded), [1]
    in float64 on float32 vectors and rotations (static runs start here), then float64 PCG."""

    # the state's arrays (simulate.state): always the current ones, also after the state grew
    X, u, v, f_int, kv, f_ext = (StateArray(n) for n in ("X", "u", "v", "f_int", "kv", "f_ext"))
    _f_ext_old, _target, _b, _g, _Ag, _y, _du, _r, _dy = (StateArray(n) for n in (
        "f_ext_old", "target", "b", "g", "Ag", "y", "du", "r", "dy"))
    _reaction, _reaction_old, _u_start, _snap_u, _snap_v, _snap_y, _dx = (StateArray(n) for n in (
        "reaction", "reaction_old", "u_start", "snap_u", "snap_v", "snap_y", "dx"))
    _inv_diag, _node_kinetic, _node_work, _elem_energy = (StateArray(n) for n in (
        "inv_diag", "node_kinetic", "node_work", "elem_energy"))
    #: the fine diagonals' float32 copy and the node-block inverses, where the run has them (else None)
    _inv_diag32, _blocks64, _blocks32 = (StateArray(n, optional=True) for n in ("inv_diag32", "blocks64", "blocks32"))

    def __init__(self, model: Model, boundary: ResolvedBoundary, settings: SolverSettings, device: str | None = None,
                 *, cut_from: tuple[Simulation, np.ndarray] | None = None, state: DeviceState | None = None,
                 refined_from: tuple[Simulation, np.ndarray] | None = None):
        """``cut_from``: (the simulation of the model before a cut, the cut's node parent map): the multigrid
        hierarchy, the smoother's spectrum bound and a hybrid run's meshless overlap are patched from that one's
        (see :meth:`continued_after_cut`). ``refined_from``: (the simulation before a refinement, the old element
        each element lies in): the multigrid hierarchy is patched from that one's
        (:meth:`continued_after_refinement`). ``state``: the device state of a run before, grown
        to this model's counts (DeviceState.grown), taken over as it stands: the caller then sets the time and
        refreshes the forces (:meth:`_carried_over`)."""
        self.settings = settings
        self.device = dev = wp.get_device(device or pick_device(settings.device))
        self.np_dtype = np.float64  #: the state's precision (hybrid coupling and checkpoints use it)
        self.k = elastic_kernels(wp.float64)
        mesh = model.mesh
        self.model = model
        self.boundary = boundary
        self.n_nodes, self.n_elements = mesh.n_nodes, mesh.n_elements
        self.dynamic = settings.analysis == "dynamic"
        self.notes: list[str] = []  #: what the run noticed about itself (precision fallback)
        #: what parts of the set-up took [ms]: hierarchy, smoother_bound, preconditioner (after a cut)
        self.setup_ms: dict[str, float] = {}

        vec = self.vec3_array
        self._jacobis: dict = {}  #: Jacobi preconditioners over the state's diagonals (dropped when it grows)
        #: the per-node and per-element arrays that outlive a step (simulate.state; read as attributes below)
        if state is not None and (state.device != dev or (state.n_nodes, state.n_elements) != (
                self.n_nodes, self.n_elements)):
            raise ValueError(f"state: {state.n_nodes} nodes and {state.n_elements} elements on {state.device}, for "
                             f"a model of {self.n_nodes} and {self.n_elements} on {dev}")
        self.state = state if state is not None else DeviceState(dev, self.n_nodes, self.n_elements)
        self.state.ensure("X", "node", self.k.vec3, mesh.nodes, on_growth="inherit")
        self.hexes = wp.array(np.ascontiguousarray(mesh.hexes, np.int32), dtype=wp.int32, device=dev)
        self.material = wp.array(np.ascontiguousarray(mesh.material, np.int32), dtype=wp.int32, device=dev)
        self.G_ref = vec(model.reference_center_gradients())
        nodal_mass = model.lumped_mass()
        c = model.constraints
        self.n_hanging = c.count
        free_mask = np.asarray(boundary.free_mask, dtype=np.float64).copy()
        if self.n_hanging:
            # hanging nodes follow their masters: never prescribed, never solved for; their mass and
            # loads go to the masters (row-sum lumped C^T M C, C^T f)
            free_mask[c.node] = 1.0
            nodal_mass = c.matrix(self.n_nodes).T @ nodal_mass
        self.nodal_mass = nodal_mass
        independent = free_mask.copy()
        independent[c.node] = 0.0
        self.c_mass, self.c_stiff = self._coefficients()
        K_ref = model.reference_stiffness()
        hierarchy_arguments = (mesh.node_grid_index, mesh.hexes, mesh.material, mesh.scale, K_ref, nodal_mass,
                               independent, c.matrix(self.n_nodes) if self.n_hanging else None, self.c_mass,
                               self.c_stiff) if settings.preconditioner == "multigrid" else None
        # after a cut the hierarchy is patched on a thread beside the device's set-up below (the patch is host
        # work on the rest state alone; at 1M elements ~0.5 s on an H200 host, the set-up ~0.2 s), joined after it
        patching = Beside(partial(patch_hierarchy, crack_rings=settings.crack_smoothing), cut_from[0].hierarchy,
                          cut_from[1], *hierarchy_arguments) if (
            settings.preconditioner == "multigrid" and cut_from is not None
            and isinstance(cut_from[0].hierarchy, Hierarchy)) else None
        if settings.preconditioner == "multigrid" and refined_from is not None and isinstance(
                refined_from[0].hierarchy, Hierarchy):
            before, element_parent = refined_from
            patching = Beside(patch_refined_hierarchy, before.hierarchy, element_parent,
                              before.model.constraints.matrix(before.n_nodes) if before.n_hanging else None,
                              *hierarchy_arguments)
        # after a cut (same elements, clones appended) the node incidence moves the clones' corners, no sort anew
        incidence = None if cut_from is None or cut_from[0].n_elements != self.n_elements else \
            NodeIncidence.after_cut(cut_from[0].ops.incidence, mesh.hexes, cut_from[1], device_hexes=self.hexes)
        self.ops = ElementData(wp.float64, dev, self.hexes, self.material, mesh.scale, K_ref, nodal_mass, c,
                               self.c_mass, self.c_stiff, incidence=incidence, deterministic=settings.reproducible)
        self.R = self.ops.R  #: element rotations (float64), shared with the float64 operator
        self.scale, self.K_table, self.mass = self.ops.scale, self.ops.K_table, self.ops.mass
        self.free = vec(free_mask)  #: 0 on prescribed DoFs
        self.independent = vec(independent)  #: 0 on prescribed and hanging DoFs: what PCG solves for
        self.prescribed = vec(1.0 - free_mask)  #: 1 on prescribed DoFs (their reactions do work)

        n_p = max(len(boundary.force_curves), 1)
        n_q = max(len(boundary.target_curves), 1)
        self._force_patterns = self._patterns(boundary.force_patterns, n_p)
        self._target_patterns = self._patterns(boundary.target_patterns, n_q)

        # state and work arrays (element-centric: everything is per node or per element), owned by the state
        for name in _NODE_ARRAYS:
            self.state.ensure(name, "node", self.k.vec3, on_growth="inherit" if name in _INHERITED else "zero")
        self.state.ensure("inv_diag", "node", self.k.vec3, on_growth="inherit", fill=1.0)
        self.state.ensure("node_kinetic", "node", wp.float64)
        self.state.ensure("node_work", "node", wp.float64)
        self.state.ensure("elem_energy", "element", wp.float64)
        self._snap = None  #: (step, time, external work, prescribed work) before the last step
        self._scalars = wp.zeros(4, dtype=wp.float64, device=dev)

        self._A = WarpedStiffnessOperator(self.ops, self.independent)
        self._A_raw = WarpedStiffnessOperator(self.ops, self.ops.ones)
        #: the multigrid hierarchy (rest state, host); its device cycles are made per precision when first used
        self.hierarchy: Hierarchy | AmgHierarchy | None = None  #: "amg": pyamg's (simulate.amg)
        present = model.materials_present()
        #: a geometric hierarchy (simulate.multigrid): built below, or patched beside the set-up after a cut
        geometric = settings.preconditioner == "multigrid"
        if geometric:
            moduli = np.array([model.materials[i].E for i in present])
            contrast = float(moduli.max() / moduli.min()) if moduli.size else 1.0
            smooth = settings.multigrid_smoothing == "on" or (
                settings.multigrid_smoothing == "auto" and settings.multigrid_coarse == "galerkin"
                and contrast >= SMOOTHING_AUTO_CONTRAST
                and self.n_elements <= SMOOTHING_AUTO_ELEMENTS)

            def built() -> Hierarchy:
                h = build_hierarchy(*hierarchy_arguments, smooth=smooth, coarse=settings.multigrid_coarse,
                                    lame=model.lame(), K_lame=model.reference_lame_stiffness())
                # a model cut before (its clones): the fine transfer smoothed around the crack, as a patch leaves it
                return with_crack_smoothing(h, *hierarchy_arguments, settings.crack_smoothing)

            if patching is None:
                started = time.perf_counter()
                self.hierarchy = built()
                self.setup_ms["hierarchy"] = 1e3 * (time.perf_counter() - started)
        elif settings.preconditioner == "amg":
            started = time.perf_counter()
            self.hierarchy = build_amg_hierarchy(
                mesh.nodes, mesh.hexes, mesh.material, mesh.scale, K_ref, nodal_mass, independent,
                c.matrix(self.n_nodes) if self.n_hanging else None, self.c_mass, self.c_stiff)
            self.setup_ms["hierarchy"] = 1e3 * (time.perf_counter() - started)
        probe = partial(host_product, self._A, self.k.vec3, dev)  # A x on the host, with the current rotations
        #: the rigid motions of small stiff clusters, deflated around the preconditioner (simulate.deflation)
        self.deflation = None
        #: the stiff materials' components the deflation's clusters come from (a cut updates them where it cut)
        self.stiff_components: StiffComponents | None = None
        if settings.deflation == "auto":
            moduli = np.array([m.E for m in model.materials])
            before = cut_from[0].stiff_components if cut_from is not None and cut_from[0].n_elements == \
                self.n_elements else None
            self.stiff_components = before.after_cut(mesh.hexes, cut_from[1]) if before is not None else \
                stiff_components(mesh.hexes, mesh.material, moduli, self.n_nodes)
            try:
                self.deflation = build_deflation(
                    mesh.nodes, mesh.hexes, mesh.material, moduli, independent,
                    c.matrix(self.n_nodes) if self.n_hanging else None, probe,
                    components=self.stiff_components)
            except ValueError as e:  # too many clusters for a dense E^-1: go on without, and say so
                self.notes.append(str(e))
        #: the deflation's modes as the rotations leave them, probed once per state for every precision's cycle
        self._turned = TurnedModes(self.deflation, probe, dev) if (
            self.deflation is not None and settings.corotational) else None
        self._cycles: dict = {}
        self._fine_lambda = None
        #: the fine 3x3 block-Jacobi inverse of the geometric cycle's smoother (float64; float32 copy), per step
        if geometric or self.hierarchy is not None:
            # the fine smoother's spectrum bound, from the rest state: every cycle of the run (made when a rung is
            # first used, also after a resume) is then the same cycle, and a resumed run the uninterrupted one
            self.ops.jacobi_inverse(self.independent, self._inv_diag)
            smoother_diagonal = self._jacobi64
            nu_max = max((model.materials[i].nu for i in present), default=0.0)
            if geometric and nu_max >= BLOCK_SMOOTHING_NU:  # smooth with the node blocks
                self.state.ensure("blocks64", "node", wp.mat33d)
                self.ops.block_jacobi_inverse(self.independent, self._blocks64)
                smoother_diagonal = BlockDiagonalPreconditioner(self._blocks64)
            started = time.perf_counter()
            before = cut_from[0] if cut_from is not None else None
            if before is not None and before.hierarchy is not None:
                # after a cut: the bound before it, raised by the modes the cut adds (Lanczos started at the cut's
                # nodes finds them first); never lowered: a bound below the top would let the smoother amplify
                # what it should damp
                parent = cut_from[1]
                near_cut = np.zeros(self.n_nodes, bool)
                near_cut[before.n_nodes:] = True
                near_cut[parent[before.n_nodes:]] = True
                lam = lanczos_estimate(self._A, smoother_diagonal, self.n_nodes, self.k.vec3, dev, support=near_cut)
                self._fine_lambda = max(lam, before.fine_smoother_bound)
            else:
                self._fine_lambda = lanczos_estimate(self._A, smoother_diagonal, self.n_nodes, self.k.vec3, dev)
            self.setup_ms["smoother_bound"] = 1e3 * (time.perf_counter() - started)
        if patching is not None:  # joined: the hierarchy patched beside the set-up, or built anew where it could not be
            self.hierarchy = patching.result()
            started = time.perf_counter()
            if self.hierarchy is None:
                self.hierarchy = built()
            self.setup_ms["hierarchy"] = 1e3 * (patching.seconds + time.perf_counter() - started)
        # a multigrid iteration costs ~5 products: look at the residual more often than Jacobi's
        check_every = (2 if self.hierarchy is not None else 8) if dev.is_cuda else 1
        self._check_every = check_every
        self._pcg64 = None  # made when a solve first stands on the float64 rung (120 B per node)
        self.float32_iterations = settings.precision == "float32"  #: PCG iterations on float32 vectors
        #: the rung of PRECISION_RUNGS the solves stand on (only climbs); float64 runs stand on the last.
        #: Static runs start on the mixed rung: without the mass term their operator is the ill-conditioned
        #: one, and on the 40x4x4 cantilevers the float32 rung took 1.6-2.4x the mixed rung's iterations.
        self.precision_rung = (0 if self.dynamic else 1) if self.float32_iterations else len(PRECISION_RUNGS) - 1
        self._independent_np = independent
        self._inner_ops: dict = {}
        if self.float32_iterations:
            self._pcg32 = PCG(self.n_nodes, wp.float32, dev, check_every=check_every)
            if self._blocks64 is not None:
                self.state.ensure("blocks32", "node", wp.mat33f)
            self.state.ensure("inv_diag32", "node", wp.vec3f)
        self.coupling = self._build_coupling(cut_from)
        if self.coupling is not None:  # the coupling's interface memory needs float64 responses
            self.precision_rung = len(PRECISION_RUNGS) - 1
        #: the state grew to other counts than the discretisation's (a cut's remap awaits its new operators)
        self._grown_past_discretisation = False
        self.state.on_growth(self._after_growth)
        self.step_index = 0
        self.time = 0.0
        self.external_work = 0.0
        self.prescribed_work = 0.0
        self._force_weights = wp.zeros(n_p, dtype=wp.float64, device=dev)
        self._target_weights = wp.zeros(n_q, dtype=wp.float64, device=dev)
        if state is None:  # a state taken over is refreshed at its own time by the caller
            self._set_external(0.0, self.f_ext)
            self._refresh()

    @classmethod
    def continued_after_cut(cls, previous: Simulation, model: Model, boundary: ResolvedBoundary,
                            node_parent: np.ndarray, patch: bool = True) -> Simulation:
        """The run of ``previous`` going on over the cut ``model`` (simulate.cutting: nodes cloned, appended,
        ``node_parent`` naming where each came from), ``boundary`` resolved on it.

        Every node takes its parent's displacement, velocity and warm start; step, time and work carry over.
        The operators, deflation and PCG buffers are made for the new topology; the multigrid hierarchy is patched
        locally from ``previous``'s (simulate.hierarchy_patch; built anew where it cannot be), and the smoother's
        spectrum bound is found from the vector before the cut. Both depend only on the rest state and the cut,
        so a resumed run that replays its cuts in order makes the same ones. ``patch=False`` builds the hierarchy
        and the bound anew instead (benchmarks.bench_cut compares the two)."""
        node_parent = np.asarray(node_parent, np.int64)
        if node_parent.size != model.mesh.n_nodes:  # (the identity over the old nodes: DeviceState.grown checks it)
            raise ValueError("node_parent: one entry per node of the cut model, the identity over the old nodes")
        started = time.perf_counter()
        state = previous.state.grown(node_parent, np.arange(previous.n_elements))
        grown_ms = 1e3 * (time.perf_counter() - started)
        sim = cls(model, boundary, previous.settings, device=str(previous.device),
                  cut_from=(previous, node_parent) if patch else None, state=state)
        sim.setup_ms["remap"] = grown_ms  # (the fields carried over add theirs)
        return sim._carried_over(previous)

    @classmethod
    def continued_after_refinement(cls, previous: Simulation, model: Model, boundary: ResolvedBoundary,
                                   refinement: Refinement, node_parent: np.ndarray) -> Simulation:
        """The run of ``previous`` going on over ``model``: ``refinement`` (simulate.refinement) of the model
        before, then cut (``node_parent``: the node of the refined model each node copies; the identity where
        nothing was cut). Displacement, velocity and warm start are carried over by the refinement's transfer (a
        kept node takes its own values, a new one the interpolation inside its old element). Step, time and work
        carry over. The multigrid hierarchy is patched from ``previous``'s where the refinement split elements and
        where the cut cloned nodes (simulate.hierarchy_patch; built anew where it cannot be); everything else is
        made for the new mesh. All of it depends on the rest state and the changes only, so a resumed run that
        refines and cuts alike makes the same."""
        node_parent = np.asarray(node_parent, np.int64)
        transfer = refinement.transfer[node_parent]
        if transfer.shape != (model.mesh.n_nodes, previous.n_nodes):
            raise ValueError(f"refinement, node_parent: a transfer of shape {transfer.shape}, not (new nodes, old "
                             f"nodes) = ({model.mesh.n_nodes}, {previous.n_nodes})")
        sim = cls(model, boundary, previous.settings, device=str(previous.device),
                  refined_from=(previous, refinement.element_parent))
        return sim._carried_over(previous, lambda a: transfer @ a)

    def _carried_over(self, previous: Simulation, carry=None) -> Simulation:
        """This simulation (of a changed topology) continuing ``previous``: notes, step, time and work as they
        were, displacement, velocity and warm start by ``carry`` (old nodal array -> new; None: they are in this
        simulation's state already, grown from ``previous``'s); then its preconditioner made, as part of the
        topology's update rather than of the next step."""
        self.notes.extend(previous.notes)
        started = time.perf_counter()
        u, v, guess = (None, None, None) if carry is None else (
            carry(previous.displacement()), carry(previous.velocity()), carry(previous.solver_guess()))
        self.restore(previous.step_index, previous.time, previous.external_work, u, v, guess=guess,
                     prescribed_work=previous.prescribed_work, precision_rung=previous.precision_rung)
        # remap: the state grown from the parent maps (after a cut) and the fields carried over
        self.setup_ms["remap"] = self.setup_ms.get("remap", 0.0) + 1e3 * (time.perf_counter() - started)
        started = time.perf_counter()
        self._preconditioner(self.precision_rung, previous=previous)
        self.setup_ms["preconditioner"] = 1e3 * (time.perf_counter() - started)
        return self

    # ----------------------------------------------------------------- helpers
    def _build_coupling(self, cut_from=None):
        """The hybrid FEM/EFG coupling, when asked for and two sub-domains meet somewhere; after a cut
        (``cut_from``), its overlap updated locally from the one before where it can be (simulate.overlap)."""
        s = self.settings
        self.overlap = None
        if s.coupling != "hybrid":
            return None
        from simulate.hybrid import HybridCoupling
        from simulate.overlap import build_overlap, interface_nodes, updated_after_cut

        interface = interface_nodes(self.model)
        if not interface.any():
            return None  # homogeneous, or pieces that do not touch: no interface, no meshless layer
        before = cut_from[0].overlap if cut_from is not None else None
        self.overlap = None if before is None else updated_after_cut(before, self.model, cut_from[1],
                                                                     s.overlap_layers, interface)
        if self.overlap is None:  # a run's first overlap keeps no update state: only a cutting run needs it
            self.overlap = build_overlap(self.model, s.overlap_layers, interface=interface,
                                         for_cuts=cut_from is not None)
        return HybridCoupling(self, self.overlap, s.coupling_iterations, s.coupling_tolerance,
                              memory=s.coupling_memory, warmup=s.coupling_warmup)

    @property
    def step_operator(self) -> WarpedStiffnessOperator:
        """The step's float64 operator on the independent DoFs (what the step's solves invert)."""
        return self._A

    @property
    def prescribed_load(self) -> wp.array:
        """A g of the step: what the prescribed motion g puts on the free DoFs (the right-hand side's lift)."""
        return self._Ag

    def operator(self, mask: wp.array) -> WarpedStiffnessOperator:
        """The step's float64 operator restricted to the DoFs of ``mask`` (the hybrid's domain operator)."""
        return WarpedStiffnessOperator(self.ops, mask)

    def expand(self, x: wp.array) -> None:
        """x[hanging] <- interpolation of x at their masters (no-op without hanging nodes)."""
        self.ops.expand(x)

    def gather(self, f: wp.array) -> None:
        """f <- C^T f: hanging nodes' forces to their masters (no-op without hanging nodes)."""
        self.ops.gather(f)

    def vec3_array(self, a: np.ndarray) -> wp.array:
        """An (N, 3) host array as a float64 vec3 array on this simulation's device (the state's type)."""
        return wp.array(np.ascontiguousarray(a, dtype=np.float64), dtype=self.k.vec3, device=self.device)

    def _patterns(self, patterns: NodalPatterns, count: int) -> tuple[wp.array, wp.array]:
        """The first ``count`` patterns on the device: (nodes, values (count, K))."""
        nodes = wp.array(patterns.nodes.astype(np.int32), dtype=wp.int32, device=self.device)
        values = np.ascontiguousarray(patterns.values[:count], dtype=np.float64)  # (P, K, 3): P x K vec3
        return nodes, wp.array(values, dtype=self.k.vec3, device=self.device)

    def _coefficients(self) -> tuple[float, float]:
        return step_coefficients(self.settings)

    def _norm(self, a: wp.array) -> float:
        inner_product(a, a, self._scalars, 0)
        return float(np.sqrt(self._scalars.numpy()[0]))

    def _combine(self, patterns: tuple[wp.array, wp.array], w: wp.array, curves, t: float, out: wp.array) -> None:
        """out = sum_p curve_p(t) * pattern p (one small host-to-device copy of the weights w)."""
        weights = np.array([c(t) for c in curves] or [0.0], dtype=np.float64)
        w.assign(weights)
        combine_patterns(*patterns, w, out)

    def _set_external(self, t: float, out: wp.array) -> None:
        self._combine(self._force_patterns, self._force_weights, self.boundary.force_curves, t, out)

    def _refresh(self) -> None:
        """Rotations, internal forces, K_R v and element energies for the current state."""
        if self.settings.corotational:
            element_rotations(self.X, self.u, self.hexes, self.scale, self.G_ref, self.R, tol=1e-12)
        element_forces(self.X, self.u, self.v, self.hexes, self.material, self.scale, self.K_table, self.R,
                       self.f_int, self.kv, self._elem_energy, incidence=self.ops.incidence,
                       deterministic=self.ops.deterministic)
        if self._inner is not None:
            self._inner.copy_rotations(self.R)
        if self.settings.corotational:
            for cycle in self._cycles.values():
                if hasattr(cycle, "update_rotations"):
                    cycle.update_rotations(self.R)

    def _preconditioner(self, rung: int, previous: Simulation | None = None):
        """The preconditioner of the PCG on ``rung`` (PRECISION_RUNGS index): Jacobi, or the multigrid cycle
        over that rung's operator (made when first used, after the step has set the Jacobi diagonal). ``previous``:
        the run before a cut, whose cycle of that rung the new one splices its levels from where it can."""
        float64 = rung >= len(PRECISION_RUNGS) - 1
        jacobi = self._jacobi64 if float64 else self._jacobi32
        if self.hierarchy is None and self.deflation is None:
            return jacobi
        cycle = self._cycles.get(rung)
        if cycle is None:
            scalar = wp.float64 if float64 else wp.float32
            cycle = jacobi
            if self.hierarchy is not None:
                operator = self._A if float64 else self._inner
                if isinstance(self.hierarchy, AmgHierarchy):
                    cycle = AmgPreconditioner(self.hierarchy, operator, jacobi, scalar, self.device,
                                              fine_lam_max=self._fine_lambda)
                else:
                    before = previous._cycles.get(rung) if previous is not None else None
                    before = before.inner if isinstance(before, DeflatedPreconditioner) else before
                    cycle = MultigridPreconditioner(self.hierarchy, operator, jacobi, scalar, self.device,
                                                    fine_lam_max=self._fine_lambda,
                                                    fine_blocks=self._blocks64 if float64 else self._blocks32,
                                                    previous=before if isinstance(before, MultigridPreconditioner)
                                                    else None)
            if self.deflation is not None:
                cycle = DeflatedPreconditioner(cycle, self.deflation, self.n_nodes, scalar, self.device,
                                               modes=self._turned)
            self._cycles[rung] = cycle
            if self.settings.corotational and hasattr(cycle, "update_rotations"):
                cycle.update_rotations(self.R)
        return cycle

    def _reactions(self, out: wp.array, dv_over_dt: float | None) -> None:
        """out = what the supports push with on the prescribed DoFs (zero elsewhere): f_int - f_ext, plus
        inertia and damping in a dynamic step (the hanging rows carry none: they are never prescribed)."""
        k, s = self.k, self.settings
        wp.launch(k.reaction_forces, dim=self.n_nodes, device=self.device,
                  inputs=[self.f_int, self.kv, self.f_ext, self.v, self._dx, self.mass, self.prescribed,
                          k.scalar(s.rayleigh_alpha if self.dynamic else 0.0),
                          k.scalar(s.rayleigh_beta if self.dynamic else 0.0),
                          k.scalar(dv_over_dt or 0.0), out])

    def _residual(self, b: wp.array, y: wp.array, out: wp.array) -> None:
        """out = P (b - A y) in float64."""
        self._A(y, out)
        wp.launch(self.k.residual_of, dim=self.n_nodes, device=self.device, inputs=[b, out, self.independent])

    def _solve_linear(self, b: wp.array, y: wp.array) -> SolveResult:
        """P A P y = b (b lifted and masked), y holding the warm start.

        float64: one PCG solve; its answer is judged by the float64 residual. float32: PCG in float32 on
        the float32 operator, its corrections accumulated into the float64 y with reliable updates (the
        residual recomputed in float64 whenever the float32 one fell tenfold), converged when the float64
        residual |b - A y| <= tol |b|. Where float32 stops helping, float64 finishes the solve."""
        s = self.settings
        tol, cap = s.tolerance, s.max_iterations
        b_norm = self._norm(b)
        if not np.isfinite(b_norm):
            return SolveResult(0, float("nan"), NON_FINITE)
        if b_norm == 0.0:
            y.zero_()
            return SolveResult(0, 0.0, CONVERGED)
        total, refinements = 0, 0
        while self._inner is not None:
            res = self._pcg32.solve_reliable(self._inner, self._preconditioner(self.precision_rung),
                                             lambda y_, out: self._residual(b, y_, out),
                                             y, self._r, b_norm, tol, cap - total)
            total += res.iterations
            refinements += 1
            if res.reason in (CONVERGED, ITERATION_CAP):
                return SolveResult(total, res.relative_residual, res.reason, refinements)
            if res.reason == NON_FINITE:
                y.assign(self._snap_y)  # the float32 correction overflowed: start again from the warm start
            self._climb(f"step {self.step_index + 1}: {PRECISION_RUNGS[self.precision_rung]} products stopped "
                        f"({res.reason}) at a float64 residual of {res.relative_residual:.2e}")
        rel = np.inf
        for _restart in range(_RESTARTS):
            res = self.pcg64.solve(self._A, self._preconditioner(len(PRECISION_RUNGS) - 1), b, y, tol, cap - total)
            total += res.iterations
            refinements += 1
            self._residual(b, y, self._r)
            previous, rel = rel, self._norm(self._r) / b_norm
            reason = res.reason
            if reason != CONVERGED or rel <= tol:
                break
            # the recursive residual ran ahead of the true one: restart from the true residual while it helps
            reason = STAGNATION
            if not rel < 0.5 * previous:
                break
        return SolveResult(total, rel, reason, refinements)

    @property
    def _jacobi64(self) -> JacobiPreconditioner:
        """Jacobi over the state's current float64 inverse diagonal."""
        return self._jacobi("inv_diag")

    @property
    def _jacobi32(self) -> JacobiPreconditioner:
        return self._jacobi("inv_diag32")

    def _jacobi(self, name: str) -> JacobiPreconditioner:
        jacobi = self._jacobis.get(name)
        if jacobi is None:
            jacobi = self._jacobis[name] = JacobiPreconditioner(self.state[name])
        return jacobi

    def _after_growth(self, state) -> None:
        """The state's arrays were replaced: drop what held the old ones (preconditioners and their cycles);
        new counts also need a new discretisation (operators, hierarchy, PCG buffers), which a cut makes."""
        self._jacobis.clear()
        self._cycles.clear()
        self._grown_past_discretisation = (state.n_nodes, state.n_elements) != (self.n_nodes, self.n_elements)

    @property
    def pcg64(self) -> PCG:
        """The float64 PCG (the float64 rung, the hybrid's domain solves)."""
        if self._pcg64 is None:
            self._pcg64 = PCG(self.n_nodes, wp.float64, self.device, check_every=self._check_every)
        return self._pcg64

    @property
    def _inner(self):
        """The float32-vector operator of the current rung (None on the float64 rung), made when first used."""
        if self.precision_rung >= len(PRECISION_RUNGS) - 1:
            return None
        op = self._inner_ops.get(self.precision_rung)
        if op is None:
            make = SinglePrecisionOperator if PRECISION_RUNGS[self.precision_rung] == "float32" else \
                MixedPrecisionOperator
            op = self._inner_ops[self.precision_rung] = make(self.ops, self._independent_np)
            op.copy_rotations(self.R)
        return op

    def _climb(self, why: str) -> None:
        """The current rung stopped paying: the rest of the run stands on the next one."""
        self.precision_rung += 1
        self._inner_ops.clear()
        self._cycles = {r: c for r, c in self._cycles.items() if r >= self.precision_rung}
        nxt = PRECISION_RUNGS[self.precision_rung]
        self.notes.append(f"{why}; the run goes on with {nxt} products" + (
            " (float64 PCG)" if nxt == "float64" else " of float32 vectors"))
        if self._inner is not None:
            self._inner.jacobi_inverse(self._inv_diag32)

    def _solve(self, t_new: float) -> SolveResult:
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
        self.ops.jacobi_inverse(self.independent, self._inv_diag)
        if self._blocks64 is not None:
            self.ops.block_jacobi_inverse(self.independent, self._blocks64)
            if self._blocks32 is not None:
                rotations_to_single(self._blocks64, self._blocks32)
        if self.coupling is not None:
            iterations, _ = self.coupling.solve(self._b, self._inv_diag, self._y, s.tolerance, s.max_iterations)
            stats = self.coupling.stats
            self._residual(self._b, self._y, self._r)
            b_norm = self._norm(self._b)
            rel = self._norm(self._r) / b_norm if b_norm > 0 else 0.0
            result = SolveResult(iterations, rel, stats.domain_reason)
        else:
            if self._inner is not None:
                self._inner.jacobi_inverse(self._inv_diag32)
            result = self._solve_linear(self._b, self._y)
        wp.launch(k.add_lift, dim=self.n_nodes, device=dev, inputs=[self._y, self._g, self.independent, self._dx])
        self.expand(self._dx)
        return result

    def _accumulate_work(self, dv_over_dt: float | None) -> None:
        """External work (trapezoid in the forces) and the work of the supports on prescribed motion
        (trapezoid in the reactions), for the increment in self._du."""
        k, dev = self.k, self.device
        wp.launch(k.node_energies, dim=self.n_nodes, device=dev,
                  inputs=[self.mass, self.v, self._f_ext_old, self.f_ext, self._du, self._node_kinetic,
                          self._node_work])
        self.external_work += float(wp.utils.array_sum(self._node_work))
        self._reactions(self._reaction, dv_over_dt)
        wp.launch(k.support_work, dim=self.n_nodes, device=dev,
                  inputs=[self._reaction_old, self._reaction, self._du, self.prescribed, self._node_work])
        self.prescribed_work += float(wp.utils.array_sum(self._node_work))
        wp.copy(self._reaction_old, self._reaction)

    def _static_increment(self, t_new: float) -> tuple[str, int, int, float, int]:
        """Equilibrium at load t_new from the current state (f_ext already at t_new): the fixed point
        K_R(u) du = f_ext - f_int(u) on the rotations (one solve when linear). Returns (failure or "",
        CG iterations, fixed-point iterations, last residual, refinements)."""
        s, k = self.settings, self.k
        cg_total, refinements, rel, failure = 0, 0, 0.0, ""
        previous_inc = None
        growing = 0
        nonlinear = 0
        # the fixed point's increments mixed with the last few (host side: a few vectors per iteration,
        # each of which costs a whole PCG solve)
        mixing = AndersonMixing(s.anderson_depth) if s.corotational and s.anderson_depth > 0 else None
        for nonlinear in range(1, s.nonlinear_iterations + 1):  # noqa: B007 (the count is reported)
            result = self._solve(t_new)
            cg_total += result.iterations
            refinements += result.refinements
            rel = result.residual
            if not result.converged:
                failure = result.reason
                if result.reason == NON_FINITE:
                    break
            if mixing is None or failure:
                wp.launch(k.advance_static, dim=self.n_nodes, device=self.device,
                          inputs=[self._dx, self.u, self._du])
            else:
                u = self.u.numpy().reshape(-1)
                step = mixing.step(u, self._dx.numpy()) - u
                self.u.assign((u + step).reshape(-1, 3))
                self._du.assign(self._du.numpy() + step.reshape(-1, 3))
            self._refresh()
            if failure or not s.corotational:
                break  # linear: one solve is exact
            inc = self._norm(self._dx)
            u_norm = self._norm(self.u)
            if not np.isfinite(inc + u_norm):
                failure = NON_FINITE
                break
            if inc <= s.nonlinear_tolerance * max(u_norm, 1e-300):
                break
            # the fixed point diverges when its increments keep growing (3 in a row)
            growing = growing + 1 if previous_inc is not None and inc > previous_inc else 0
            if growing >= 3:
                failure = NONLINEAR_DIVERGED
                break
            previous_inc = inc
        else:
            failure = NONLINEAR_CAP
        return failure, cg_total, nonlinear, rel, refinements

    def _static_step(self, t_old: float, t_new: float, halvings: int) -> tuple[str, int, int, float, int]:
        """One static load step t_old -> t_new; a failed one is redone as two halves, ``halvings`` deep."""
        wp.copy(self._u_start, self.u)
        work = (self.external_work, self.prescribed_work)
        wp.copy(self._f_ext_old, self.f_ext)
        self._set_external(t_new, self.f_ext)
        self._du.zero_()
        failure, cg, nonlinear, rel, refinements = self._static_increment(t_new)
        self._accumulate_work(None)
        if not failure:
            failure = self._energy_check()
        if failure in ("", NON_FINITE) or halvings == 0:
            return failure, cg, nonlinear, rel, refinements
        # back to the start of the load step and take it in two halves
        wp.copy(self.u, self._u_start)
        self.external_work, self.prescribed_work = work
        self._set_external(t_old, self.f_ext)
        self._refresh()
        self._reactions(self._reaction_old, None)
        self._y.zero_()
        t_mid = 0.5 * (t_old + t_new)
        self.notes.append(f"step {self.step_index + 1}: load step {t_old:g} -> {t_new:g} failed ({failure}); "
                          f"halved")
        total = [cg, nonlinear, refinements]
        for a, b in ((t_old, t_mid), (t_mid, t_new)):
            failure, cg, nonlinear, rel, refinements = self._static_step(a, b, halvings - 1)
            total = [total[0] + cg, total[1] + nonlinear, total[2] + refinements]
            if failure:
                break
        return failure, total[0], total[1], rel, total[2]

    def _energy_check(self) -> str:
        """Static: the elastic energy cannot exceed the work done on the body (it is half of it in linear
        elasticity under proportional load); more means the fixed point ran away."""
        elastic = float(wp.utils.array_sum(self._elem_energy))
        work = self.external_work + self.prescribed_work
        if elastic > 2.0 * abs(work) + 1e-12 * (elastic + abs(work)) and elastic > 0.0:
            return ENERGY_GROWTH
        return ""

    # ----------------------------------------------------------------- API
    def step(self) -> StepStats:
        if self._grown_past_discretisation:
            raise RuntimeError(f"the state has {self.state.n_nodes} nodes and {self.state.n_elements} elements, the "
                               f"discretisation {self.n_nodes} and {self.n_elements}: its operators, hierarchy and "
                               "solver buffers must be made for the new topology before a step")
        start = time.perf_counter()
        k, dev, s = self.k, self.device, self.settings
        for src, dst in ((self.u, self._snap_u), (self.v, self._snap_v), (self._y, self._snap_y)):
            wp.copy(dst, src)
        self._snap = (self.step_index, self.time, self.external_work, self.prescribed_work)
        t_old = self.step_index * s.dt
        t_new = (self.step_index + 1) * s.dt
        refinements = 0
        if self.dynamic:
            wp.copy(self._f_ext_old, self.f_ext)
            self._set_external(t_new, self.f_ext)
            result = self._solve(t_new)
            cg_total, nonlinear, rel, refinements = result.iterations, 1, result.residual, result.refinements
            failure = "" if result.converged else result.reason
            wp.launch(k.advance_dynamic, dim=self.n_nodes, device=dev,
                      inputs=[self._dx, k.scalar(s.dt), self.u, self.v, self._du])
            self._refresh()
            self._accumulate_work(1.0 / s.dt)
        else:
            failure, cg_total, nonlinear, rel, refinements = self._static_step(t_old, t_new, s.load_step_halving)
            self._y.zero_()
        kinetic = float(wp.utils.array_sum(self._node_kinetic))  # node_energies ran in _accumulate_work
        elastic = float(wp.utils.array_sum(self._elem_energy))
        self.step_index += 1
        self.time = t_new
        wp.synchronize_device(dev)
        return StepStats(
            step=self.step_index, time=t_new, wall_s=time.perf_counter() - start, cg_iterations=cg_total,
            residual=rel, nonlinear_iterations=nonlinear, kinetic_energy=kinetic, elastic_energy=elastic,
            external_work=self.external_work,
            coupling_iterations=self.coupling.stats.iterations if self.coupling is not None else 0,
            coupling_residual=self.coupling.stats.residual if self.coupling is not None else 0.0,
            converged=not failure, failure=failure, prescribed_work=self.prescribed_work, refinements=refinements,
            coupling_reached=self.coupling.stats.reached if self.coupling is not None else True,
        )

    def preconditioner(self):
        """The preconditioner the next linear solve uses (Jacobi, or the multigrid cycle of its precision)."""
        return self._preconditioner(self.precision_rung)

    @property
    def capture_failures(self) -> list[str]:
        """Why blocks of PCG iterations could not be captured as CUDA graphs (empty when they all were)."""
        solvers = [self._pcg64] + ([self._pcg32] if self.float32_iterations else [])
        return [msg for pcg in solvers if pcg is not None for msg in pcg.capture_failures]

    def rewind(self) -> None:
        """Undo the last step (after a failed one: the state it started from is the last good one)."""
        if self._snap is None:
            raise RuntimeError("rewind: no step to undo")
        self.step_index, self.time, self.external_work, self.prescribed_work = self._snap
        self._snap = None
        wp.copy(self.u, self._snap_u)
        wp.copy(self.v, self._snap_v)
        wp.copy(self._y, self._snap_y)
        self._set_external(self.time, self.f_ext)
        self._refresh()
        self._reactions(self._reaction_old, None)

    @property
    def fine_smoother_bound(self) -> float | None:
        """The fine Chebyshev smoother's estimate of lambda_max(D^-1 A) (rest state; None without multigrid)."""
        return self._fine_lambda

    def displacement(self) -> np.ndarray:
        return self.u.numpy().astype(np.float64)

    def element_centres(self) -> np.ndarray:
        """(E, 3) the elements' centres in the body as it is displaced now, made on the device: what
        simulate.cutting.element_centres gives of the mesh and :meth:`displacement`, bit for bit (a cut's search
        needs them; on the host they took 0.17 s of a 1M-element cut's update on the H200 machine)."""
        out = wp.empty(self.n_elements, dtype=self.k.vec3, device=self.device)
        element_centres(self.X, self.u, self.hexes, out)
        return out.numpy()

    def velocity(self) -> np.ndarray:
        return self.v.numpy().astype(np.float64)

    def solver_guess(self) -> np.ndarray:
        """The PCG warm start of the next step (the last velocity or displacement increment)."""
        return self._y.numpy().astype(np.float64)

    def rotations(self) -> np.ndarray:
        return self.R.numpy().astype(np.float64)

    def restore(self, step: int, time: float, external_work: float, u: np.ndarray | None, v: np.ndarray | None,
                guess: np.ndarray | None = None, prescribed_work: float = 0.0,
                precision_rung: int | None = None) -> None:
        """Continue from a checkpoint taken after ``step`` steps (``guess``: the PCG warm start;
        ``precision_rung``: the rung the run stood on, for an identical continuation)."""
        self.step_index, self.time, self.external_work = int(step), float(time), float(external_work)
        self.prescribed_work = float(prescribed_work)
        if precision_rung is not None and self.float32_iterations and int(precision_rung) != self.precision_rung:
            # (on the same rung its operator and cycles stand: the refresh below gives them the state's rotations)
            self.precision_rung = int(precision_rung)
            self._inner_ops.clear()
            self._cycles.clear()
        if guess is not None:
            self._y.assign(np.ascontiguousarray(guess, dtype=np.float64))
        self._set_external(self.time, self.f_ext)
        self.set_state(u, v)

    def set_state(self, u: np.ndarray | None = None, v: np.ndarray | None = None) -> None:
        """Replace displacement and/or velocity (initial conditions, restarts) and refresh forces."""
        if u is not None:
            self.u.assign(np.ascontiguousarray(u, dtype=np.float64))
        if v is not None:
            self.v.assign(np.ascontiguousarray(v, dtype=np.float64))
        self.expand(self.u)
        self.expand(self.v)
        self._refresh()
        self._reactions(self._reaction_old, None)
