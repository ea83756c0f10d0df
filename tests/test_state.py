"""The one owner of the per-node and per-element device arrays (simulate.state): growth by parent maps keeps
every existing entry, gives appended ones their parent's value or zero as declared, refuses maps that would
renumber or point nowhere, and Simulation reads its arrays only through the state."""

import numpy as np
import pytest
import warp as wp

from simulate.boundary import LoadCurve, NodalPatterns, ResolvedBoundary
from simulate.model import Material, Model
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.state import DeviceState
from simulate.voxel_mesh import voxel_hex_mesh


def _state(rng, n_nodes=5, n_elements=3):
    s = DeviceState("cpu", n_nodes, n_elements)
    u = rng.standard_normal((n_nodes, 3))
    s.add("u", "node", wp.vec3d, u, on_growth="inherit")
    s.add("f", "node", wp.vec3d, rng.standard_normal((n_nodes, 3)))  # zero on growth (the default)
    s.add("m", "node", wp.float64, rng.random(n_nodes), on_growth="inherit")
    e = rng.random(n_elements)
    s.add("energy", "element", wp.float64, e)
    return s, u, e


def test_growth_keeps_entries_and_gives_clones_their_parents_values(rng):
    s, u, e = _state(rng)
    f_before, m_before = s["f"].numpy().copy(), s["m"].numpy().copy()
    seen = []
    s.on_growth(lambda state: seen.append((state.generation, state.n_nodes, state.n_elements)))
    node_parent = np.array([0, 1, 2, 3, 4, 2, 4, 2])  # nodes 2 and 4 cloned (2 twice)
    element_parent = np.array([0, 1, 2, 1])
    s.grow(node_parent, element_parent)
    assert (s.n_nodes, s.n_elements, s.generation) == (8, 4, 1) and seen == [(1, 8, 4)]
    assert np.array_equal(s["u"].numpy(), u[node_parent])
    assert np.array_equal(s["m"].numpy(), m_before[node_parent])
    f = s["f"].numpy()
    assert np.array_equal(f[:5], f_before) and np.all(f[5:] == 0.0)
    energy = s["energy"].numpy()
    assert np.array_equal(energy[:3], e) and energy[3] == 0.0
    assert all(s[f.name].shape[0] == s.count(f.kind) for f in s.fields())


def test_a_growth_callback_that_is_a_method_does_not_keep_its_object_alive(rng):
    """An object's method registered with on_growth is held weakly: the object goes when its owner lets go of it
    (a Simulation registers one and owns the state: held strongly, the two made a reference cycle), and a
    growth after that skips it; a plain function is still called."""
    import gc
    import weakref

    class Listener:
        def __init__(self):
            self.seen = []

        def grown(self, state):
            self.seen.append(state.n_nodes)

    s, _, _ = _state(rng)
    kept, dropped, plain = Listener(), Listener(), []
    s.on_growth(kept.grown)
    s.on_growth(dropped.grown)
    s.on_growth(lambda state: plain.append(state.n_nodes))
    gone = weakref.ref(dropped)
    gc.disable()
    try:
        del dropped
        assert gone() is None  # freed by its reference count alone
    finally:
        gc.enable()
    s.grow(np.array([0, 1, 2, 3, 4, 4]), np.arange(3))
    assert kept.seen == [6] and plain == [6]


@pytest.mark.parametrize("node_parent, message", [
    (np.array([1, 0, 2, 3, 4]), "identity"),          # renumbers existing nodes
    (np.array([0, 1, 2, 3]), "identity"),             # drops one
    (np.array([0, 1, 2, 3, 4, 5]), "current entries"),  # a parent that does not exist
    (np.array([0, 1, 2, 3, 4, -1]), "current entries"),
    (np.array([0.0, 1, 2, 3, 4]), "integer"),
])
def test_a_bad_parent_map_is_refused_and_changes_nothing(rng, node_parent, message):
    s, u, _ = _state(rng)
    with pytest.raises(ValueError, match=message):
        s.grow(node_parent, np.arange(3))
    assert s.n_nodes == 5 and s.generation == 0 and np.array_equal(s["u"].numpy(), u)


def test_an_array_is_declared_once_with_one_row_per_entry(rng):
    s, _, _ = _state(rng)
    with pytest.raises(ValueError, match="declared twice"):
        s.add("u", "node", wp.vec3d)
    with pytest.raises(ValueError, match="4 rows for 5 nodes"):
        s.add("w", "node", wp.vec3d, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="kind"):
        s.add("w", "face", wp.float64)
    with pytest.raises(ValueError, match="values or fill"):
        s.add("w", "node", wp.vec3d, np.zeros((5, 3)), fill=1.0)
    ones = s.add("ones", "node", wp.vec3d, fill=1.0, on_growth="inherit")  # filled on the device
    assert np.array_equal(ones.numpy(), np.ones((5, 3)))
    assert s.ensure("ones", "node", wp.vec3d, fill=2.0, on_growth="inherit") is ones  # a fill starts a new one only


def _beam():
    labels = np.ones((8, 3, 3), np.int32)
    labels[:, :, 1] = 2
    mesh = voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    model = Model(mesh=mesh, materials=(Material("soft", 1, 1e4, 0.3, 1000.0), Material("stiff", 2, 1e7, 0.3,
                                                                                             1000.0)))
    nodes = mesh.nodes
    mask = np.ones((mesh.n_nodes, 3))
    mask[nodes[:, 0] < 1e-9] = 0.0
    load = np.zeros((1, mesh.n_nodes, 3))
    load[0, nodes[:, 0] > nodes[:, 0].max() - 1e-9, 2] = -0.05
    rb = ResolvedBoundary(free_mask=mask, force_patterns=NodalPatterns.from_dense(load),
                          force_curves=(LoadCurve(),),
                          target_patterns=NodalPatterns.none(mesh.n_nodes), target_curves=())
    return model, rb


@pytest.mark.parametrize("analysis, preconditioner, precision", [
    ("dynamic", "multigrid", "float64"), ("dynamic", "multigrid", "float32"), ("static", "jacobi", "float64"),
    ("static", "amg", "float32")])
def test_a_simulation_reads_its_arrays_only_through_the_state(analysis, preconditioner, precision):
    # the arrays are replaced (same values) between steps: a run that kept using an old array would drift
    # from the uninterrupted one, in which the state never grew
    model, rb = _beam()
    settings = SolverSettings(analysis=analysis, dt=0.01 if analysis == "dynamic" else 0.5, steps=3,
                              tolerance=1e-10, precision=precision, preconditioner=preconditioner)
    plain = Simulation(model, rb, settings, device="cpu")
    for _ in range(3):
        plain.step()
    grown = Simulation(model, rb, settings, device="cpu")
    assert grown.u is grown.state["u"] and grown._snap_y is grown.state["snap_y"]
    old_u = grown.u
    grown.step()
    grown.state.grow(np.arange(grown.n_nodes), np.arange(grown.n_elements))
    assert grown.u is not old_u and grown.state.generation == 1
    for _ in range(2):
        grown.step()
    assert np.array_equal(grown.displacement(), plain.displacement())
    assert np.array_equal(grown.velocity(), plain.velocity())
    with pytest.raises(AttributeError, match="state's array"):
        grown.u = old_u


def test_a_simulation_whose_state_grew_past_its_discretisation_refuses_to_step():
    # a cut grows the state first; until the new operators exist a step would mix two topologies
    model, rb = _beam()
    sim = Simulation(model, rb, SolverSettings(analysis="static", dt=1.0, steps=1, precision="float64"), device="cpu")
    n = sim.n_nodes
    sim.state.grow(np.concatenate([np.arange(n), [n - 1]]), np.arange(sim.n_elements))
    assert sim.u.shape[0] == n + 1 and np.array_equal(sim.u.numpy()[n], sim.u.numpy()[n - 1])
    with pytest.raises(RuntimeError, match="must be made for the new topology"):
        sim.step()


def test_grown_makes_a_new_state_and_leaves_this_one_and_its_callbacks_alone(rng):
    s, u, e = _state(rng)
    seen = []
    s.on_growth(lambda state: seen.append(state.generation))
    node_parent = np.array([0, 1, 2, 3, 4, 3])
    g = s.grown(node_parent, np.array([0, 1, 2, 0]))
    assert (g.n_nodes, g.n_elements, g.generation) == (6, 4, 1) and seen == []
    assert (s.n_nodes, s.n_elements, s.generation) == (5, 3, 0) and np.array_equal(s["u"].numpy(), u)
    assert np.array_equal(g["u"].numpy(), u[node_parent]) and np.all(g["f"].numpy()[5] == 0.0)
    assert np.array_equal(g["energy"].numpy()[:3], e) and [f.name for f in g.fields()] == [f.name for f in s.fields()]
    assert g.ensure("u", "node", wp.vec3d, on_growth="inherit") is g["u"]  # declared so: kept as it stands
    with pytest.raises(ValueError, match="declared as node"):
        g.ensure("u", "node", wp.vec3d)  # the same name asked for as a "zero" array


def test_a_cut_continues_on_the_state_grown_from_the_run_before():
    """Simulation.continued_after_cut takes the run's state grown on the device: the clones start with their
    parents' displacement, velocity and warm start, the old nodes with their own, and the run before keeps its
    state untouched (a cut made on it could be undone)."""
    from simulate.boundary import BoundaryConditions, Constraint, Selection, resolve
    from simulate.cut_stepper import CuttingStepper

    model, _ = _beam()
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    settings = SolverSettings(analysis="dynamic", dt=0.01, steps=4, precision="float64")
    x0 = 0.045  # between voxel columns 4 and 5
    blade = np.array([[[x0, -1, -1], [x0, 1, -1], [x0, 1, 1]], [[x0, -1, -1], [x0, 1, 1], [x0, -1, 1]]])
    run = CuttingStepper(model, bc, settings, lambda t0, t1: blade if t0 > 0.015 else np.zeros((0, 3, 3)),
                         device="cpu")
    run.simulation.set_state(v=np.tile([0.0, 0.0, -0.1], (model.mesh.n_nodes, 1)))
    for _ in range(2):
        run.step()
    before = run.simulation
    u, v, y = before.displacement(), before.velocity(), before.solver_guess()
    event = run.cut(2 * settings.dt, 3 * settings.dt)
    after = run.simulation
    parent = run.changes[-1].node_parent
    assert event.nodes_cloned > 0 and after is not before
    assert after.state.generation == before.state.generation + 1 and after.state is not before.state
    assert np.array_equal(after.displacement(), u[parent]) and np.array_equal(after.velocity(), v[parent])
    assert np.array_equal(after.solver_guess(), y[parent])
    assert np.array_equal(before.displacement(), u) and before.state.n_nodes == before.n_nodes
    assert (after.step_index, after.time) == (before.step_index, before.time)
    assert after.step().converged
    with pytest.raises(ValueError, match="for a model of"):
        Simulation(run.model, resolve(run.model.mesh, bc, run.model.lumped_mass()), settings, device="cpu",
                   state=before.state)
