"""A run that cuts: before each step, the surface the blades sweep over the step separates the faces it crosses
in the body as it is now (simulate.cutting), and the run goes on over the cut model.

``CuttingStepper(model, boundary_conditions, settings, sweep).step()`` is ``Simulation.step()`` with the cut
first. ``sweep(t0, t1)`` gives the swept triangles (T, 3, 3) of every active blade between two times
(simulate.blades.swept_triangles for a scene's blades; any callable in tests). Each topology change is
recorded as a :class:`TopologyEvent` with the time its parts took.

A sweep that crosses elements above level 0 refines them first (simulate.refinement: split to level 0, the
octree balanced again, earlier cuts kept, the state carried over by interpolation), then cuts; the
simulation is then made for the refined mesh with its multigrid hierarchy patched from the one before
(Simulation.continued_after_refinement). A cut alone keeps
the elements and appends clones: Simulation.continued_after_cut patches the multigrid hierarchy and makes the
operators anew; a hybrid run's overlap is updated locally (simulate.overlap.updated_after_cut).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from simulate import cutting, refinement
from simulate.background import Beside
from simulate.boundary import BoundaryConditions, resolve
from simulate.index_ranges import distinct_rows, prepare_row_tests, union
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
    #: of which: the multigrid hierarchy patched (or built where it cannot be); a patch runs beside the device's
    #: set-up, so this is its own time and overlaps the rest of the rebuild
    hierarchy_ms: float = 0.0
    preconditioner_ms: float = 0.0  #: of which: the device cycle made over it (and the smoother's bound)
    elements_refined: int = 0  #: elements above level 0 the sweep crossed, split to level 0 before the cut
    elements: int = 0  #: element count after the change
    refine_ms: float = 0.0  #: the refinement, with the finds it makes again on the refined mesh
    #: of rebuild_ms: the remap, every per-node and per-element array of the device state grown from the parent
    #: maps (after a cut alone) and the displacement, velocity and warm start carried over
    remap_ms: float = 0.0


@dataclass(frozen=True, eq=False)
class TopologyChange:
    """How one event's topology comes from the one before: what a resumed run makes again."""

    node_parent: np.ndarray  #: (N,) the node of the cut's own model (the refined one, if refined) each copies
    element_parent: np.ndarray  #: (E,) the element of the topology before each element lies in
    refined: np.ndarray  #: (K,) the elements of the topology before refined first (none: a cut alone)
    cut_faces: np.ndarray  #: (F, 2) every face cut so far, as sorted pairs of this topology's elements


def blade_sweep(blades, max_angle: float = 0.1, max_step: float | None = None) -> Callable[[float, float], np.ndarray]:
    """``sweep(t0, t1)``: the triangles every blade's cutting edge sweeps between t0 and t1, together."""
    from simulate.blades import swept_triangles

    def sweep(t0: float, t1: float) -> np.ndarray:
        parts = [swept_triangles(b, t0, t1, max_angle=max_angle, max_step=max_step) for b in blades]
        return np.concatenate(parts) if parts else np.zeros((0, 3, 3))

    return sweep


def replayed(simulation: Simulation, model: Model, conditions: BoundaryConditions,
             chain: list[tuple]) -> tuple[Simulation, Model, np.ndarray, np.ndarray]:
    """(simulation, model, origin, cut_faces) after the recorded changes ``chain`` [(hexes, node_parent,
    refined, cut_faces), ...], made in order from ``simulation`` of ``model``: a resumed run makes the run's own
    updates again (its multigrid hierarchy is patched cut by cut, so it is the run's bit for bit); the state is
    the caller's to restore."""
    origin = np.arange(model.mesh.n_nodes)
    cut_faces = np.zeros((0, 2), np.int64)
    for hexes, parent, refined, faces_after in chain:
        ref = refinement.refine(model, refined, cut_faces) if len(refined) else None
        model = cutting.copied_model(model if ref is None else ref.model, hexes, parent)
        boundary = resolve(model.mesh, conditions, model.lumped_mass(),
                           surface=simulation.boundary.surface if ref is None else None)
        if ref is None:
            simulation = Simulation.continued_after_cut(simulation, model, boundary, parent)
            origin = origin[parent]
        else:
            simulation = Simulation.continued_after_refinement(simulation, model, boundary, ref, parent)
            origin = _kept(origin, ref.node_source)[parent]
        cut_faces = faces_after
    return simulation, model, origin, cut_faces


def _kept(origin: np.ndarray, source: np.ndarray) -> np.ndarray:
    """The uncut model's node each node of a refined mesh copies (-1: a node the refinement made)."""
    return np.where(source >= 0, origin[np.maximum(source, 0)], -1)


class CutError(ValueError):
    """A cut this run cannot make (a piece a static run cannot hold, coarse elements refining cannot clear)."""


#: refinements of one sweep before it is refused: each splits what the last one left crossed (in practice one)
MAX_REFINEMENTS = 4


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
    ``patch``: patch the multigrid hierarchy at each cut (False: build it anew, for comparison); ``refine``:
    split coarse elements a sweep crosses (False: refuse the sweep, naming them); ``cut_faces``: for a model
    that is already cut, the faces cut so far (TopologyChange.cut_faces)."""

    def __init__(self, model: Model, conditions: BoundaryConditions, settings: SolverSettings,
                 sweep: Callable[[float, float], np.ndarray], device: str | None = None,
                 simulation: Simulation | None = None, origin: np.ndarray | None = None, patch: bool = True,
                 refine: bool = True, cut_faces: np.ndarray | None = None):
        self.model = model
        prepare_row_tests(model.mesh.hexes.size)  # at set-up, not inside the first cut
        self.patch = patch
        self.refine = refine
        self.conditions = conditions
        self.sweep = sweep
        self.simulation = simulation if simulation is not None else Simulation(
            model, resolve(model.mesh, conditions, model.lumped_mass()), settings, device=device)
        #: (N,) the node of the uncut model each node is a copy of (the identity before any cut; -1 for a node
        #: a refinement made)
        self.origin = np.arange(model.mesh.n_nodes) if origin is None else np.asarray(origin, np.int64)
        self.events: list[TopologyEvent] = []
        self.changes: list[TopologyChange] = []  #: per event, how its topology comes from the one before
        #: (F, 2) every face cut so far, sorted element pairs: a cut face whose four nodes all lie on its crack's
        #: front separates nothing yet, and the nodes alone would forget it before the crack grows past it
        self.cut_faces = np.zeros((0, 2), np.int64) if cut_faces is None else np.asarray(cut_faces, np.int64)
        self._faces = cutting.shared_faces(model.mesh.hexes)  #: the current model's shared faces
        #: its face-adjacent pairs with a coarse element (what a sweep must refine before it cuts there)
        #: its elements as lattice cubes (what a refinement starts from; a cut keeps them)
        self._lattice = refinement.cell_lattice(model.mesh) if refine else None
        self._coarse_pairs = refinement.coarse_neighbour_pairs(model.mesh, self._lattice) if refine else None
        #: each node's joints (element groups meeting only by an edge or corner) the validator allows
        self.allowed_groups = cutting.element_groups_per_node(model)
        #: {label: mass} of the model at the start, which every cut and refinement must keep (the validator's)
        self.label_masses = cutting.label_masses(model)

    def cut(self, t0: float, t1: float) -> TopologyEvent | None:
        """Separate what the blades sweep between t0 and t1 in the body as it is now (refining the coarse
        elements it crosses first); None if nothing changed."""
        triangles = np.asarray(self.sweep(t0, t1), np.float64).reshape(-1, 3, 3)
        if triangles.shape[0] == 0:
            return None
        sim = self.simulation
        start = time.perf_counter()
        u_now = sim.displacement()
        model, coarse_pairs = self.model, self._coarse_pairs
        found = cutting.find_cut(model.mesh, triangles, u_now, faces=self._faces, coarse_pairs=coarse_pairs,
                                 centres=sim.element_centres())
        t_find = time.perf_counter()
        refined, rounds = None, 0  # the refinement of the model before, redone from it with each round's additions
        while found.coarse_crossed.size:
            if not self.refine:
                raise CutError(f"the blades cross {found.coarse_crossed.size} elements above the finest level "
                               f"(first element {found.coarse_crossed[0]}) and refining is off")
            if rounds == MAX_REFINEMENTS:
                raise CutError(f"the blades still cross {found.coarse_crossed.size} elements above the finest "
                               f"level after {MAX_REFINEMENTS} refinements (first element {found.coarse_crossed[0]})")
            asked = found.coarse_crossed if refined is None else \
                union(refined.refined, refined.element_parent[found.coarse_crossed])
            refined, rounds = refinement.refine(self.model, asked, self.cut_faces, self._lattice), rounds + 1
            model, coarse_pairs = refined.model, refined.coarse_pairs
            found = cutting.find_cut(model.mesh, triangles, refined.transfer @ u_now, faces=refined.faces,
                                     coarse_pairs=coarse_pairs)
        t_refine = time.perf_counter()
        # the faces cut before stay cut (where their nodes do not show it yet, too)
        before = self.cut_faces if refined is None else refined.cut_pairs
        remembered = cutting.pairs_in(found.faces.elements, before)
        new_faces = found.cut & ~remembered
        if not new_faces.any() and refined is None:
            return None
        found = dataclasses.replace(found, cut=found.cut | remembered)
        cloning = cutting.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
        # a cut keeps the elements (of the refined model, after a refinement), so the next sweep's shared faces follow
        # from those before it where only clones changed them: made on a thread beside this one while it makes the
        # cut's simulation (NumPy's passes over the faces let go of the GIL; at 1M elements the faces took 134 of
        # 1,456 ms on an H200 host, profiled)
        faces_after = Beside(cutting.shared_faces_after_cut, found.faces, cloning.hexes,
                             cloning.node_parent[cloning.n_old:], cloning.node_parent.size)
        cut = cutting.cut_model(model, cloning)
        t_clone = time.perf_counter()
        cut_faces = distinct_rows(np.concatenate([before, np.sort(found.faces.elements[found.cut], axis=1)])
                                  .astype(np.int64))
        # a cut alone keeps the elements, so the outer surface the loads act on (its walls are not part of it)
        boundary = resolve(cut.mesh, self.conditions, cut.lumped_mass(),
                           surface=sim.boundary.surface if refined is None else None)
        if sim.settings.analysis == "static":
            _refuse_unheld_pieces(cut, boundary, sim.step_index + 1)
        parent, step_index = cloning.node_parent, sim.step_index
        if refined is None:
            self.simulation = Simulation.continued_after_cut(sim, cut, boundary, parent, patch=self.patch)
            self.allowed_groups = cutting.allowed_groups_after(cloning, self.allowed_groups)
            self.origin = self.origin[parent]
            change = TopologyChange(parent, np.arange(cut.mesh.n_elements), np.zeros(0, np.int64), cut_faces)
        else:
            self.simulation = Simulation.continued_after_refinement(sim, cut, boundary, refined, parent)
            self.allowed_groups = cutting.allowed_groups_after(cloning, refined.allowed_groups)
            self.origin = _kept(self.origin, refined.node_source)[parent]
            change = TopologyChange(parent, refined.element_parent, refined.refined, cut_faces)
        # the Simulation before goes now, its device arrays and graphs with it: part of the update (nothing else
        # holds it; held on, it was freed in the step after, or by the collector inside later steps)
        del sim
        # the next sweep's shared faces belong to the update
        self._faces = faces_after.result()
        t_rebuild = time.perf_counter()
        self.model = cut
        self.cut_faces = cut_faces
        self._coarse_pairs = coarse_pairs  # a cut keeps the elements and their lattice cells
        if refined is not None:
            self._lattice = refined.lattice
        setup = self.simulation.setup_ms
        event = TopologyEvent(step_index + 1, t1, int(new_faces.sum()), cloning.n_clones, cut.mesh.n_nodes,
                              1e3 * (t_find - start), 1e3 * (t_clone - t_refine), 1e3 * (t_rebuild - t_clone),
                              setup.get("hierarchy", 0.0), setup.get("smoother_bound", 0.0)
                              + setup.get("preconditioner", 0.0),
                              elements_refined=0 if refined is None else int(refined.refined.size),
                              elements=cut.mesh.n_elements, refine_ms=1e3 * (t_refine - t_find),
                              remap_ms=setup.get("remap", 0.0))
        self.events.append(event)
        self.changes.append(change)
        return event

    def step(self) -> StepStats:
        """Cut what the blades sweep over the coming step, then take the step."""
        dt, index = self.simulation.settings.dt, self.simulation.step_index  # no reference kept past a cut
        self.cut(index * dt, (index + 1) * dt)
        return self.simulation.step()

    def check(self) -> list[str]:
        """The topology validator on the current model (simulate.cutting.check_topology), each label's mass
        against the start's and the faces parted against the faces cut; and the nodal masses the solver steps with
        (on its device) against the model's, to 1e-12 relative (hanging nodes' given to their masters)."""
        problems = cutting.check_topology(self.model, self.allowed_groups, self.label_masses,
                                          cut_faces=self.cut_faces)
        sim = self.simulation
        expected = np.asarray(sim.nodal_mass, np.float64)
        on_device = sim.mass.numpy().astype(np.float64)
        if on_device.shape != expected.shape:
            problems.append(f"the solver steps with {on_device.size} nodal masses for {expected.size} nodes")
        elif not np.all(np.abs(on_device - expected) <= 1e-12 * np.abs(expected).max()):
            worst = int(np.argmax(np.abs(on_device - expected)))
            problems.append(f"the solver's nodal masses are not the model's (node {worst}: {on_device[worst]:.17g} "
                            f"instead of {expected[worst]:.17g})")
        return problems
