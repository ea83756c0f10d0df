"""A run that cuts: before each step, the surface the blades sweep over the step separates the faces it crosses
in the body as it is now (simulate.cutting), and the run goes on over the cut model.

``CuttingStepper(model, boundary_conditions, settings, sweep).step()`` is ``Simulation.step()`` with the cut
first. ``sweep(t0, t1)`` gives the swept triangles (T, 3, 3) of every active blade between two times
(simulate.blades.swept_triangles for a scene's blades; any callable in tests). Each topology change is
recorded as a :class:`TopologyEvent` with the time its parts took.

What this first version does not do yet (the cutting issue's later parts): refine coarse octree elements to
level 0 on the blade's path (a sweep that crosses one is refused, naming it), patch the multigrid hierarchy
and the device state locally instead of making the operators again (Simulation.continued_after_cut patches the
multigrid hierarchy and makes the rest anew), and recompute the hybrid coupling's meshless distances across the cut.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from simulate import cutting
from simulate.boundary import BoundaryConditions, resolve
from simulate.model import Model
from simulate.pieces import find_pieces, hold_report
from simulate.settings import SolverSettings
from simulate.simulation import Simulation, StepStats


@dataclass(frozen=True)
class TopologyEvent:
    """One cut: where in the run, how much changed, and what each part of the update took."""

    step: int  #: the step the cut was made before (1-based, as StepStats.step)
    time: float  #: the time the blades' sweep ended
    faces_cut: int
    nodes_cloned: int
    nodes: int  #: node count after the cut
    find_ms: float  #: the faces the sweep crosses
    clone_ms: float  #: the clones and the new connectivity
    rebuild_ms: float  #: boundary resolved again, discretisation and state carried over (the next two included)
    hierarchy_ms: float = 0.0  #: of which: the multigrid hierarchy patched (or built where it cannot be)
    preconditioner_ms: float = 0.0  #: of which: the device cycle made over it (and the smoother's bound)


def blade_sweep(blades, max_angle: float = 0.1, max_step: float | None = None) -> Callable[[float, float], np.ndarray]:
    """``sweep(t0, t1)``: the triangles every blade's cutting edge sweeps between t0 and t1, together."""
    from simulate.blades import swept_triangles

    def sweep(t0: float, t1: float) -> np.ndarray:
        parts = [swept_triangles(b, t0, t1, max_angle=max_angle, max_step=max_step) for b in blades]
        return np.concatenate(parts) if parts else np.zeros((0, 3, 3))

    return sweep


def replayed(simulation: Simulation, model: Model, conditions: BoundaryConditions,
             chain: list[tuple[np.ndarray, np.ndarray]]) -> tuple[Simulation, Model, np.ndarray]:
    """(simulation, model, origin) after the recorded cuts ``chain`` [(hexes, node_parent), ...], made in order
    from ``simulation`` of ``model``: a resumed run makes the run's own updates again (its multigrid hierarchy is
    patched cut by cut, so it is the run's bit for bit); the state is the caller's to restore."""
    origin = np.arange(model.mesh.n_nodes)
    for hexes, parent in chain:
        model = cutting.copied_model(model, hexes, parent)
        boundary = resolve(model.mesh, conditions, model.lumped_mass())
        simulation = Simulation.continued_after_cut(simulation, model, boundary, parent)
        origin = origin[parent]
    return simulation, model, origin


class CutError(ValueError):
    """A cut this version cannot make (a coarse element on the blade's path)."""


def _refuse_unheld_pieces(model: Model, boundary, step: int) -> None:
    """A static analysis has no answer for a piece the cut freed that nothing holds: say which, before the
    run takes the cut (a dynamic run lets it move, falling under gravity)."""
    pieces = find_pieces(model.mesh, model.constraints)
    report = hold_report(pieces, model.mesh, boundary.free_mask)
    bad = np.flatnonzero(~report.held)
    if bad.size:
        k = int(bad[0])
        lo, hi = (", ".join(f"{v:.4g}" for v in b[k]) for b in (pieces.lo, pieces.hi))
        raise CutError(f"the cut before step {step} leaves piece {k + 1} of {pieces.count} ({int(pieces.elements[k])} "
                       f"elements, bounding box [{lo}]..[{hi}] m) {report.status(k)} by the boundary conditions: a "
                       "static analysis has no unique answer for it; hold it, or run analysis: dynamic")


class CuttingStepper:
    """``simulation``: an existing Simulation of ``model`` to go on with (else one is made); ``origin``: for a
    model that is already cut (a resumed run), the node of the uncut model each of its nodes copies;
    ``patch``: patch the multigrid hierarchy at each cut (False: build it anew, for comparison)."""

    def __init__(self, model: Model, conditions: BoundaryConditions, settings: SolverSettings,
                 sweep: Callable[[float, float], np.ndarray], device: str | None = None,
                 simulation: Simulation | None = None, origin: np.ndarray | None = None, patch: bool = True):
        self.model = model
        self.patch = patch
        self.conditions = conditions
        self.sweep = sweep
        self.simulation = simulation if simulation is not None else Simulation(
            model, resolve(model.mesh, conditions, model.lumped_mass()), settings, device=device)
        #: (N,) the node of the uncut model each node is a copy of (the identity before any cut)
        self.origin = np.arange(model.mesh.n_nodes) if origin is None else np.asarray(origin, np.int64)
        self.events: list[TopologyEvent] = []
        self.node_parents: list[np.ndarray] = []  #: per event, the node of the model before each node copies
        self._faces = cutting.shared_faces(model.mesh.hexes)  #: the current model's shared faces
        #: each node's joints (element groups meeting only by an edge or corner) the validator allows
        self.allowed_groups = cutting.element_groups_per_node(model)

    def cut(self, t0: float, t1: float) -> TopologyEvent | None:
        """Separate what the blades sweep between t0 and t1 in the body as it is now; None if nothing."""
        triangles = np.asarray(self.sweep(t0, t1), np.float64).reshape(-1, 3, 3)
        if triangles.shape[0] == 0:
            return None
        sim = self.simulation
        start = time.perf_counter()
        found = cutting.find_cut(self.model.mesh, triangles, sim.displacement(), faces=self._faces)
        if found.coarse_crossed.size:
            raise CutError(f"the blades cross {found.coarse_crossed.size} elements above the finest level (first "
                           f"element {found.coarse_crossed[0]}): refining them before a cut is not done yet; "
                           "mesh the region the blades pass at level 0 (mesh.refine boxes)")
        t_find = time.perf_counter()
        if found.n_cut == 0:
            return None
        cloning = cutting.clone_nodes(self.model.mesh.hexes, self.model.mesh.n_nodes, found)
        model = cutting.cut_model(self.model, cloning)
        t_clone = time.perf_counter()
        boundary = resolve(model.mesh, self.conditions, model.lumped_mass())
        if sim.settings.analysis == "static":
            _refuse_unheld_pieces(model, boundary, sim.step_index + 1)
        self.simulation = Simulation.continued_after_cut(sim, model, boundary, cloning.node_parent, patch=self.patch)
        t_rebuild = time.perf_counter()
        self.allowed_groups = cutting.allowed_groups_after(cloning, self.allowed_groups)
        self.origin = self.origin[cloning.node_parent]
        self.model = model
        self._faces = cutting.shared_faces(model.mesh.hexes)
        setup = self.simulation.setup_ms
        event = TopologyEvent(sim.step_index + 1, t1, found.n_cut, cloning.n_clones, model.mesh.n_nodes,
                              1e3 * (t_find - start), 1e3 * (t_clone - t_find), 1e3 * (t_rebuild - t_clone),
                              setup.get("hierarchy", 0.0), setup.get("smoother_bound", 0.0)
                              + setup.get("preconditioner", 0.0))
        self.events.append(event)
        self.node_parents.append(cloning.node_parent)
        return event

    def step(self) -> StepStats:
        """Cut what the blades sweep over the coming step, then take the step."""
        sim = self.simulation
        dt = sim.settings.dt
        self.cut(sim.step_index * dt, (sim.step_index + 1) * dt)
        return self.simulation.step()

    def check(self) -> list[str]:
        """The topology validator on the current model (simulate.cutting.check_topology)."""
        return cutting.check_topology(self.model, self.allowed_groups)
