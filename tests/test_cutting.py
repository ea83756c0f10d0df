"""Cutting the mesh (simulate.cutting): which faces a swept surface separates, node cloning per separated group
of elements, the topology validator, and a run that goes on after the cut (a bar cut through falls free)."""

import dataclasses

import numpy as np
import pytest
from scipy import sparse
from scipy.sparse import csgraph

from simulate import cutting as ct
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, resolve
from simulate.kernels.elastic import NodeIncidence
from simulate.model import Material, Model
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.voxel_mesh import voxel_hex_mesh

H = 0.01  # voxel edge [m]


def _bar(nx=6, ny=3, nz=3, labels=None) -> Model:
    lab = np.ones((nx, ny, nz), np.int32) if labels is None else labels
    mesh = voxel_hex_mesh(lab, np.full(3, H), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    return Model(mesh, (Material("soft", 1, 1e5, 0.3, 1000.0), Material("stiff", 2, 1e7, 0.3, 2000.0)))


def _plane_x(x0, y_range=(-1.0, 1.0), z_range=(-1.0, 1.0)) -> np.ndarray:
    """Two triangles of the plane x = x0 over a y, z rectangle."""
    (y0, y1), (z0, z1) = y_range, z_range
    a, b, c, d = [x0, y0, z0], [x0, y1, z0], [x0, y1, z1], [x0, y0, z1]
    return np.array([[a, b, c], [a, c, d]], np.float64)


def _pieces(model) -> int:
    h = model.mesh.hexes.astype(np.int64)
    E = h.shape[0]
    g = sparse.coo_matrix((np.ones(E * 8), (np.repeat(np.arange(E), 8), h.reshape(-1))),
                          shape=(E, model.mesh.n_nodes)).tocsr()
    return csgraph.connected_components(g @ g.T, directed=False)[0]


def _cut(model, triangles, u=None):
    cut = ct.find_cut(model.mesh, triangles, u)
    cloning = ct.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, cut)
    new = ct.cut_model(model, cloning)
    problems = ct.check_topology(new, ct.allowed_groups_after(cloning, ct.element_groups_per_node(model)),
                                 ct.label_masses(model))
    assert problems == [], problems
    # the mass summed anew at the cloned nodes and their parents only is bit for bit the whole sum
    assert np.array_equal(new.lumped_mass(), dataclasses.replace(new).lumped_mass())
    return cut, cloning, new


def test_a_plane_through_the_bar_separates_the_cross_section_and_clones_its_nodes():
    model = _bar()  # voxel centres at x = 0, 1, ..., 5 cm: the plane x = 2.5 cm lies between columns 2 and 3
    cut, cloning, new = _cut(model, _plane_x(0.025))
    assert cut.n_cut == 3 * 3  # one face per voxel of the cross-section
    assert cloning.n_clones == 4 * 4  # every node of the plane, once
    assert new.mesh.n_nodes == model.mesh.n_nodes + 16 and _pieces(new) == 2
    assert ct.shared_faces(new.mesh.hexes).elements.shape[0] == cut.faces.elements.shape[0] - 9
    # clones sit at their parents' rest positions and lattice points
    parent = cloning.node_parent
    assert np.array_equal(new.mesh.nodes, model.mesh.nodes[parent])
    assert np.array_equal(new.mesh.node_grid_index, model.mesh.node_grid_index[parent])


def test_a_partial_cut_clones_only_the_nodes_it_separates_and_leaves_one_piece():
    model = _bar()
    # the plane covers voxel rows y = 0, 1 of 3 (centres at 0, 1, 2 cm): 6 faces, and the node rows y = -0.5,
    # 0.5 cm on it are separated all round; the row at y = 1.5 cm is the crack front, joined around it
    cut, cloning, new = _cut(model, _plane_x(0.025, y_range=(-1.0, 0.015)))
    assert cut.n_cut == 6 and cloning.n_clones == 2 * 4
    assert _pieces(new) == 1


def test_an_edge_joint_of_the_voxels_stays_and_the_validator_knows_it():
    labels = np.zeros((2, 2, 1), np.int32)
    labels[0, 0, 0] = labels[1, 1, 0] = 1  # two voxels that share only an edge
    model = _bar(labels=labels)
    cut, cloning, new = _cut(model, np.zeros((0, 3, 3)))
    assert cut.n_cut == 0 and cloning.n_clones == 0 and new.mesh.n_nodes == model.mesh.n_nodes
    assert ct.element_groups_per_node(model).max() == 2  # the edge's two nodes join two groups
    assert ct.check_topology(model) != []  # ... which the strict check (one group a node) reports


def test_the_cut_is_made_where_the_body_is_now_not_where_it_was():
    model = _bar()
    u = np.zeros((model.mesh.n_nodes, 3))
    u[:, 0] = 0.01  # the whole bar moved 1 cm along x: the plane x = 2.5 cm now lies between columns 1 and 2
    at_rest = ct.find_cut(model.mesh, _plane_x(0.025))
    moved = ct.find_cut(model.mesh, _plane_x(0.025), u)
    c = ct.element_centres(model.mesh)
    left = lambda cut: np.unique(np.round(c[cut.faces.elements[cut.cut]].min(axis=1)[:, 0], 6))  # noqa: E731
    assert left(at_rest).tolist() == [0.02] and left(moved).tolist() == [0.01]


def test_the_displaced_centres_made_on_the_device_are_the_hosts_bit_for_bit():
    """Simulation.element_centres (a Warp kernel) against simulate.cutting.element_centres of the mesh and the
    run's displacement after a few dynamic steps, and the cut found from either is the same."""
    model = _bar(8, 4, 4)
    held = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", corotational=True, dt=1e-2, steps=3, precision="float64")
    sim = Simulation(model, resolve(model.mesh, held, model.lumped_mass()), settings, device="cpu")
    for _ in range(3):
        assert sim.step().converged
    u = sim.displacement()
    assert np.abs(u).max() > 1e-6  # it moved
    host = ct.element_centres(model.mesh, u)
    device = sim.element_centres()
    assert device.dtype == host.dtype and np.array_equal(device.view(np.uint64), host.view(np.uint64))
    plane = _plane_x(0.045)
    a, b = ct.find_cut(model.mesh, plane, u), ct.find_cut(model.mesh, plane, u, centres=device)
    assert a.n_cut > 0 and np.array_equal(a.cut, b.cut)


def test_the_validator_finds_what_is_broken():
    model = _bar()
    _, cloning, new = _cut(model, _plane_x(0.025))
    allowed = ct.allowed_groups_after(cloning, ct.element_groups_per_node(model))
    # a clone folded back onto its parent: the node joins two groups no face connects
    hexes = new.mesh.hexes.copy()
    clone = model.mesh.n_nodes
    hexes[hexes == clone] = cloning.node_parent[clone]
    import dataclasses
    glued = dataclasses.replace(new, mesh=dataclasses.replace(new.mesh, hexes=hexes))
    assert any("no face connects" in p for p in ct.check_topology(glued, allowed))
    # an inverted element, a face of three elements, a mass that changed
    flipped = new.mesh.hexes.copy()
    flipped[0] = flipped[0][[4, 5, 6, 7, 0, 1, 2, 3]]
    bad = dataclasses.replace(new, mesh=dataclasses.replace(new.mesh, hexes=flipped))
    assert any("non-positive volume" in p for p in ct.check_topology(bad, allowed))
    m = new.mesh
    tripled = dataclasses.replace(new, mesh=dataclasses.replace(
        m, hexes=np.vstack([m.hexes, m.hexes[:1]]), material=np.append(m.material, m.material[0]),
        label=np.append(m.label, m.label[0]), level=np.append(m.level, m.level[0])))
    problems = ct.check_topology(tripled, allowed, ct.label_masses(model))
    assert any("more than two" in p for p in problems) and any("mass" in p for p in problems)
    # the cut's nodal masses with a clone's share left on its parent: the label masses still sum, the nodes not
    lost = new.lumped_mass().copy()
    parent = cloning.node_parent[clone]
    lost[parent] += lost[clone]
    lost[clone] = 0.0
    moved = dataclasses.replace(new)
    moved.keep_lumped_mass(lost)
    assert ct.check_topology(new, allowed, ct.label_masses(model)) == []
    assert any("row sums" in p for p in ct.check_topology(moved, allowed, ct.label_masses(model)))


def test_the_validator_counts_the_clones_against_the_faces_cut():
    # a cross-section parted, each node cloned once per side: valid as a cut of those faces, and of no other
    model = _bar()
    cut, cloning, new = _cut(model, _plane_x(0.025))
    allowed = ct.allowed_groups_after(cloning, ct.element_groups_per_node(model))
    faces = np.sort(cut.faces.elements[cut.cut], axis=1)
    assert faces.shape[0] == 9 and ct.check_topology(new, allowed, cut_faces=faces) == []
    problems = ct.check_topology(new, allowed, cut_faces=faces[1:])
    assert problems == ["1 faces are parted that no blade cut (first elements "
                        f"{faces[0, 0]}, {faces[0, 1]})"], problems
    assert any("no blade cut" in p for p in ct.check_topology(new, allowed, cut_faces=np.zeros((0, 2))))
    # two voxels joined by an edge only share its two nodes (one group each, a joint): parted without a cut,
    # the edge's copies outnumber the groups any cut made
    lab = np.zeros((2, 2, 1), np.int32)
    lab[0, 0, 0] = lab[1, 1, 0] = 1
    joint = _bar(labels=lab)
    h = joint.mesh.hexes.astype(np.int64)
    shared = np.intersect1d(h[0], h[1])
    assert shared.size == 2
    allowed = ct.element_groups_per_node(joint)
    assert ct.check_topology(joint, allowed) == [] and allowed[shared].tolist() == [2, 2]
    m = joint.mesh.n_nodes
    h2 = h.copy()
    for k, node in enumerate(shared):
        h2[1][h[1] == node] = m + k
    apart = ct.copied_model(joint, h2, np.concatenate([np.arange(m), shared]))
    problems = ct.check_topology(apart, np.ones(m + 2, np.int64))
    assert any("copies" in p for p in problems), problems


def test_random_planes_through_a_heterogeneous_block_keep_the_topology_valid(rng):
    labels = rng.integers(1, 3, size=(5, 4, 4)).astype(np.int32)
    labels[rng.random(labels.shape) < 0.15] = 0  # holes: edge and corner joints appear
    model = _bar(labels=labels)
    incidence = NodeIncidence(model.mesh.hexes, model.mesh.n_nodes, "cpu")
    for _ in range(20):
        normal = rng.standard_normal(3)
        normal /= np.linalg.norm(normal)
        point = rng.random(3) * np.array([0.05, 0.04, 0.04])
        a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(normal, a)
        r = rng.random() * 0.05
        corners = [point + r * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        tri = np.array([[corners[0], corners[1], corners[2]], [corners[0], corners[2], corners[3]]])
        cut, cloning, new = _cut(model, tri)
        # the clones, grouped locally, are the groups the whole mesh gained (counted over every node again)
        assert cloning.n_clones == new.mesh.n_nodes - model.mesh.n_nodes
        assert ct.element_groups_per_node(new).sum() == ct.element_groups_per_node(model).sum() + cloning.n_clones
        # the shared faces after the cut, kept from those before, are the ones a fresh search finds, in its order
        fresh = ct.shared_faces(new.mesh.hexes)
        cloned = cloning.node_parent[cloning.n_old:]
        kept = ct.shared_faces_after_cut(cut.faces, new.mesh.hexes, cloned)  # those with a cloned node looked at
        told = ct.shared_faces_after_cut(cut.faces, new.mesh.hexes, cloned, new.mesh.n_nodes)  # the node count given
        for field in ("elements", "corners", "nodes", "overshared"):
            assert np.array_equal(getattr(kept, field), getattr(fresh, field)), field
            assert np.array_equal(getattr(told, field), getattr(fresh, field)), field
        assert (kept.elements.shape[0] < cut.faces.elements.shape[0]) == (cloning.n_clones > 0)  # a clone parts faces
        # the node incidence of the products, moved from the one before, is the one made anew (the same sums)
        moved = NodeIncidence.after_cut(incidence, new.mesh.hexes, cloning.node_parent)
        incidence = NodeIncidence(new.mesh.hexes, new.mesh.n_nodes, "cpu")
        assert np.array_equal(moved.offsets_np, incidence.offsets_np)
        assert np.array_equal(moved.corners_np, incidence.corners_np)
        assert np.array_equal(moved.corners.numpy(), incidence.corners.numpy())
        model = new  # cut again, on the cut body


def test_a_bar_cut_through_drops_its_free_end_in_free_fall_and_the_held_end_stays():
    model = _bar(labels=np.full((8, 3, 3), 2, np.int32))  # E 1e7: the held end sags ~2e-5 m statically
    g = -9.81
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, g)))
    dt = 1e-3
    settings = SolverSettings(analysis="dynamic", dt=dt, steps=1200, tolerance=1e-10, precision="float64",
                              preconditioner="multigrid")
    sim = Simulation(model, resolve(model.mesh, bc, model.lumped_mass()), settings, device="cpu")
    # cut at t = 0, at rest: the free end holds no stress and falls as a rigid body
    cut, cloning, new = _cut(model, _plane_x(0.045))
    assert new.mesh.n_nodes == model.mesh.n_nodes + 16
    sim = Simulation.continued_after_cut(sim, new, resolve(new.mesh, bc, new.lumped_mass()), cloning.node_parent)
    assert sim.n_nodes == model.mesh.n_nodes + 16 and sim.state.n_nodes == sim.n_nodes
    c = ct.element_centres(new.mesh)
    free_nodes = np.unique(new.mesh.hexes[c[:, 0] > 0.045])
    held_nodes = np.unique(new.mesh.hexes[c[:, 0] < 0.045])
    assert not np.intersect1d(free_nodes, held_nodes).size
    mass = new.lumped_mass()
    # backward Euler's free fall: v_k = k g dt, z_k = g dt^2 k (k + 1) / 2, which lags g t^2 / 2 by exactly 1/k
    # (relative): the centre of mass follows g t^2 / 2 to within 1e-3 once past step 1000 (t = 1 s)
    n = 1200
    for k in range(1, n + 1):
        assert sim.step().converged
        u = sim.displacement()
        com = (mass[free_nodes, None] * u[free_nodes]).sum(axis=0) / mass[free_nodes].sum()
        z_be, z = g * dt * dt * k * (k + 1) / 2, g * (k * dt) ** 2 / 2
        assert abs(com[2] - z_be) <= 1e-9 * abs(z_be), (k, com, z_be)  # the scheme, step by step
        if k > 1000:
            assert abs(com[2] - z) <= 1e-3 * abs(z), (k, com, z)
        assert abs(com[0]) < 1e-9 and abs(com[1]) < 1e-9
    # the free end did not deform: every node fell alike
    assert np.ptp(u[free_nodes], axis=0).max() <= 1e-6 * abs(z_be)
    # the held end only sags: far less than the fall
    assert np.abs(u[held_nodes]).max() < 0.01 * abs(z_be)


@pytest.mark.parametrize("bad", ["renumbered", "short"])
def test_a_continued_run_refuses_a_parent_map_that_does_not_fit(bad):
    model = _bar()
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    sim = Simulation(model, resolve(model.mesh, bc, model.lumped_mass()),
                     SolverSettings(analysis="static", dt=1.0, steps=1, precision="float64"), device="cpu")
    _, cloning, new = _cut(model, _plane_x(0.025))
    parent = cloning.node_parent.copy()
    if bad == "renumbered":
        parent[[0, 1]] = parent[[1, 0]]
    else:
        parent = parent[:-1]
    with pytest.raises(ValueError, match="node_parent"):
        Simulation.continued_after_cut(sim, new, resolve(new.mesh, bc, new.lumped_mass()), parent)


STATIC64 = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-12,
                          precision="float64", preconditioner="multigrid")


def test_constant_stress_parallel_to_an_internal_cut_is_reproduced_exactly():
    # uniaxial stress sigma_yy puts no traction on the plane x = const: the crack faces are free and the body
    # must still carry the linear field exactly; the cut (16 faces, 3 x 3 cloned nodes) stays inside
    from simulate.boundary import prescribed_on_hull

    model = _bar(6, 6, 6)
    _, cloning, new = _cut(model, _plane_x(0.025, y_range=(0.005, 0.045), z_range=(0.005, 0.045)))
    assert cloning.n_clones == 9 and _pieces(new) == 1
    nu, eps = model.materials[0].nu, 1e-4
    X = new.mesh.nodes
    exact = np.stack([-nu * eps * X[:, 0], eps * X[:, 1], -nu * eps * X[:, 2]], axis=1)
    sim = Simulation(new, prescribed_on_hull(new.mesh, exact), STATIC64, device="cpu")
    assert sim.step().converged
    u = sim.displacement()
    assert np.max(np.abs(u - exact)) <= 1e-10 * np.max(np.abs(exact))
    # a stress across the cut (sigma_xx) is not: the crack faces open where the hull does not hold them
    exact_x = np.stack([eps * X[:, 0], -nu * eps * X[:, 1], -nu * eps * X[:, 2]], axis=1)
    sim = Simulation(new, prescribed_on_hull(new.mesh, exact_x), STATIC64, device="cpu")
    assert sim.step().converged
    assert np.max(np.abs(sim.displacement() - exact_x)) > 1e-3 * np.max(np.abs(exact_x))


def _crack_opening(u, model, cloning) -> float:
    """Mean opening along x of the cloned nodes from their parents, signed: positive when the side of larger x
    moved away from the side of smaller x (the crack is open), negative when the faces passed each other."""
    n_old = cloning.n_old
    clones = np.arange(n_old, cloning.node_parent.size)
    parents = cloning.node_parent[clones]
    # which copy is on the +x side: the one whose elements' centres lie at larger x
    c = ct.element_centres(model.mesh)
    side = np.zeros(model.mesh.n_nodes)
    np.add.at(side, model.mesh.hexes.reshape(-1), np.repeat(c[:, 0], 8))
    count = np.bincount(model.mesh.hexes.reshape(-1), minlength=model.mesh.n_nodes)
    side /= np.maximum(count, 1)
    plus = np.where(side[clones] > side[parents], clones, parents)
    minus = np.where(side[clones] > side[parents], parents, clones)
    return float(np.mean(u[plus, 0] - u[minus, 0]))


def test_a_partial_cut_under_tension_opens_as_far_as_the_bars_added_compliance_says():
    # linear statics, the bar held at x-min and pulled at x-max, cut over half its cross-section or not: with w the
    # uncut answer on the cut mesh (a clone takes its parent's value), r = K_cut w - f is zero but at the cloned
    # pairs (r_clone = -r_parent: the force the uncut bar carries across the crack there), and reciprocity gives
    # f . (u_cut - w) = -sum over clones of r_clone . (u_clone - u_parent): the load's extra work is the crack's
    # opening against those forces, exactly; it is positive (a cut only frees)
    from simulate import multigrid as mg
    from simulate.boundary import Traction

    model = _bar(8, 4, 4)
    _, cloning, new = _cut(model, _plane_x(0.035, y_range=(-1.0, 0.015)))
    assert cloning.n_clones == 2 * 5 and _pieces(new) == 1
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (1e3, 0.0, 0.0)),))
    settings = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-13,
                              precision="float64", preconditioner="multigrid")

    def solved(m):
        boundary = resolve(m.mesh, bc, m.lumped_mass())
        sim = Simulation(m, boundary, settings, device="cpu")
        assert sim.step().converged
        return sim.displacement(), boundary.forces_at(1.0)

    u_cut, f = solved(new)
    u, _ = solved(model)
    w = u[cloning.node_parent]
    mesh = new.mesh
    K = mg.assemble_elements(mesh.hexes.astype(np.int64), new.reference_stiffness()[mesh.material]
                             * mesh.scale[:, None, None, None, None], mesh.n_nodes)
    r = (K @ w.reshape(-1)).reshape(-1, 3) - f
    clones = np.arange(cloning.n_old, mesh.n_nodes)
    parents = cloning.node_parent[clones]
    held = mesh.nodes[:, 0] < 1e-9
    elsewhere = np.ones(mesh.n_nodes, bool)
    elsewhere[np.concatenate([clones, parents])] = False
    elsewhere &= ~held
    assert np.abs(r[elsewhere]).max() <= 1e-9 * np.abs(f).max()
    assert np.abs(r[clones] + r[parents]).max() <= 1e-9 * np.abs(r[clones]).max()
    extra_work = float(np.sum(f * (u_cut - w)))
    crack_work = -float(np.sum(r[clones] * (u_cut[clones] - u_cut[parents])))
    assert extra_work > 0.0
    assert abs(extra_work - crack_work) <= 1e-8 * extra_work, (extra_work, crack_work)
    assert _crack_opening(u_cut, new, cloning) > 0.0


def test_the_check_compares_the_masses_the_solver_steps_with():
    """CuttingStepper.check reads the nodal masses on the solver's device, not only the model's: after a cut they
    agree; one node's mass moved by 1e-9 of the largest (as a remap that grew masses from the parents wrongly
    would) is named."""
    import warp as wp

    from simulate.cut_stepper import CuttingStepper

    model = _bar(8, 2, 2)
    plane = _plane_x(0.035)
    settings = SolverSettings(analysis="dynamic", corotational=False, dt=0.01, steps=2, tolerance=1e-10,
                              precision="float64")
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    run = CuttingStepper(model, bc, settings, lambda t0, t1: plane if t0 == 0.0 else np.zeros((0, 3, 3)),
                         device="cpu")
    run.step()
    assert run.events and run.check() == []
    mass = run.simulation.mass.numpy()
    clone = run.model.mesh.n_nodes - 1  # a clone the cut appended
    mass[clone] += 1e-9 * mass.max()
    run.simulation.mass.assign(wp.array(mass, dtype=run.simulation.mass.dtype, device="cpu"))
    problems = run.check()
    assert len(problems) == 1 and f"node {clone}:" in problems[0] and "nodal masses" in problems[0]


def test_a_partial_cut_under_tension_opens_and_pressing_it_shut_does_not_glue_it():
    from types import SimpleNamespace

    from simulate.boundary import LoadCurve, Traction
    from simulate.cut_stepper import CuttingStepper

    model = _bar(8, 4, 4)
    # the plane x = 3.5 cm over half the cross-section (voxel rows y = 0, 1 of 4), swept in the first step only
    plane = _plane_x(0.035, y_range=(-1.0, 0.015))
    # one run: pulled (t = 1), pushed (t = 2), pulled again (t = 3)
    curve = LoadCurve((1.0, 2.0, 3.0), (1.0, -1.0, 1.0))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (1e3, 0.0, 0.0), curve),))
    settings = SolverSettings(analysis="static", corotational=True, dt=1.0, steps=3, tolerance=1e-12,
                              precision="float64", preconditioner="multigrid")
    run = CuttingStepper(model, bc, settings, lambda t0, t1: plane if t0 == 0.0 else np.zeros((0, 3, 3)),
                         device="cpu")
    gaps, nodes, walls = [], [], []
    for _ in range(3):
        assert run.step().converged
        assert run.check() == []  # the faces parted are the faces cut, each label's mass kept
        cloning = SimpleNamespace(n_old=model.mesh.n_nodes, node_parent=run.changes[0].node_parent)
        gaps.append(_crack_opening(run.simulation.displacement(), run.model, cloning))
        nodes.append(run.model.mesh.n_nodes)
        walls.append(ct.shared_faces(run.model.mesh.hexes).elements.shape[0])
    assert len(run.events) == 1 and run.events[0].nodes_cloned == 2 * 5
    assert nodes == [model.mesh.n_nodes + 10] * 3 and walls[0] == walls[1] == walls[2]  # pressed: no face shared anew
    stretch = np.abs(run.simulation.displacement()[:, 0]).max()
    assert gaps[0] > 0.0 and stretch > 0.0  # open (by how far: the test above)
    assert gaps[1] < 0.0  # pushed: no contact model, the faces pass each other rather than weld
    assert abs(gaps[2] - gaps[0]) <= 1e-6 * gaps[0]  # pulled again: the same crack opens as far


def test_random_sweeps_through_a_heterogeneous_block_while_it_moves_keep_it_valid_and_bounded(rng):
    # dynamic, co-rotational, 1e4 stiffness contrast, gravity and a held face; each step a random blade plane
    # sweeps part of the body as it now is: the validator passes after every step, nothing is NaN, and the
    # energy stays below the work put in (backward Euler only takes energy out)
    from simulate.cut_stepper import CuttingStepper

    labels = rng.integers(1, 3, size=(6, 4, 4)).astype(np.int32)
    model = _bar(labels=labels)
    model = Model(model.mesh, (Material("soft", 1, 1e4, 0.45, 1000.0), Material("stiff", 2, 1e8, 0.3, 1500.0)))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", corotational=True, dt=2e-3, steps=30, tolerance=1e-8,
                              precision="float64", preconditioner="multigrid", rayleigh_alpha=0.5)
    planes = []
    for _ in range(30):
        normal = rng.standard_normal(3)
        normal /= np.linalg.norm(normal)
        a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(normal, a)
        point, r = rng.random(3) * np.array([0.05, 0.03, 0.03]), 0.005 + rng.random() * 0.02
        corners = [point + r * (sa * a + sb * b) for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        planes.append(np.array([[corners[0], corners[1], corners[2]], [corners[0], corners[2], corners[3]]]))
    run = CuttingStepper(model, bc, settings, lambda t0, t1: planes[int(round(t0 / 2e-3))] if t0 < 0.04 else
                         np.zeros((0, 3, 3)), device="cpu")
    for _ in range(30):
        stats = run.step()
        assert stats.converged, stats.failure
        assert run.check() == []
        u = run.simulation.displacement()
        assert np.isfinite(u).all()
        energy = stats.kinetic_energy + stats.elastic_energy
        assert energy <= stats.external_work + 1e-9 * max(abs(stats.external_work), 1e-12)
    assert run.events and all(e.faces_cut > 0 for e in run.events)
    assert run.simulation.n_nodes == model.mesh.n_nodes + sum(e.nodes_cloned for e in run.events)


def test_a_scalpel_that_enters_draws_and_leaves_cuts_a_groove_and_leaves_one_piece():
    # a scalpel on a 12 x 3 x 3 block (voxel centres 0 .. 11 cm along x, top face at z = 2.5 cm): in to z = 0.5
    # cm at x = 0.5 cm, along x to 10.5 cm, out again; the groove lies in the plane y = 1.5 cm, between voxel rows
    # y = 1 and 2 (positions between voxel centres: no face is a borderline case)
    from simulate.blades import Blade, Keyframe
    from simulate.cut_stepper import CuttingStepper, blade_sweep

    model = _bar(12, 3, 3)
    scalpel = Blade("scalpel", ((0.0, 0.0, 0.0), (0.0, 0.0, 0.02)), (
        Keyframe(0.0, (0.005, 0.015, 0.03)), Keyframe(0.1, (0.005, 0.015, 0.005)),
        Keyframe(0.5, (0.105, 0.015, 0.005)), Keyframe(0.6, (0.105, 0.015, 0.03))))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="zmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", dt=0.1, steps=7, tolerance=1e-8, precision="float64")
    run = CuttingStepper(model, bc, settings, blade_sweep([scalpel]), device="cpu")
    for _ in range(7):
        assert run.step().converged
        assert run.check() == []
    cut_faces = sum(e.faces_cut for e in run.events)
    # the groove: faces between rows y = 1 and 2, in the top two voxel layers (centres z = 1, 2 cm), in the
    # columns x = 1 .. 10 cm: 20 faces, none elsewhere; the body stays one piece (the bottom layer holds)
    assert cut_faces == 20, [(e.step, e.faces_cut) for e in run.events]
    assert _pieces(run.model) == 1
    assert [e.step for e in run.events] == sorted(e.step for e in run.events) and len(run.events) >= 4


def test_a_sweep_through_a_coarse_octree_element_refines_it_first_or_with_refining_off_is_refused():
    from simulate.cut_stepper import CutError, CuttingStepper
    from simulate.octree import octree_hex_mesh

    lab = np.ones((16, 16, 16), np.int32)
    lab[:, :, 8:] = 2
    om = octree_hex_mesh(lab - 1, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=2)
    model = Model(om.mesh, (Material("soft", 1, 1e5, 0.3, 1000.0), Material("stiff", 2, 1e7, 0.3, 1000.0)),
                  constraints=om.constraints)
    coarse = np.flatnonzero(model.mesh.level > 0)
    assert coarse.size
    target = ct.element_centres(model.mesh)[coarse[0]]
    # a plane a voxel and a half wide past the centre of a level-1 element: once split, the faces between its
    # children's two columns are cut over the middle of it
    plane = _plane_x(target[0] + 1e-4, (target[1] - 0.006, target[1] + 0.006), (target[2] - 0.006, target[2] + 0.006))
    assert coarse[0] in ct.find_cut(model.mesh, plane).coarse_crossed
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    settings = SolverSettings(analysis="dynamic", dt=1e-3, steps=1, precision="float64")
    refusing = CuttingStepper(model, bc, settings, lambda t0, t1: plane, device="cpu", refine=False)
    with pytest.raises(CutError, match="above the finest level"):
        refusing.step()
    run = CuttingStepper(model, bc, settings, lambda t0, t1: plane, device="cpu")
    assert run.step().converged
    (event,) = run.events
    assert event.elements_refined >= 1 and event.elements == run.model.mesh.n_elements > model.mesh.n_elements
    children = run.changes[0].element_parent == coarse[0]
    assert children.sum() == 8 ** model.mesh.level[coarse[0]] and np.all(run.model.mesh.level[children] == 0)
    assert event.faces_cut == 4  # the 2 x 2 faces between the children's two columns the plane covers
    assert run.check() == [] and ct.check_topology(run.model, run.allowed_groups, ct.label_masses(model)) == []
    assert (run.origin < 0).any()  # nodes the refinement made copy no node of the model before


def test_the_voxels_along_a_blades_path_are_marked_within_the_margin():
    from simulate.blades import Blade, Keyframe, swept_voxels

    # a vertical edge from z = 0.4 to 2.4 cm drawn along x from 1 to 6 cm at y = 2 cm (voxel centres at integer
    # cm): voxels x 1..6, y 2, z 0..2, and one more each way
    blade = Blade("b", ((0.0, 0.0, 0.0), (0.0, 0.0, 0.02)), (Keyframe(0.0, (0.01, 0.02, 0.004)),
                                                             Keyframe(1.0, (0.06, 0.02, 0.004))))
    mask = swept_voxels(blade, (10, 6, 6), np.zeros(3), np.full(3, H), np.eye(3), margin=1)
    assert mask[0:8, 1:4, 0:4].all() and mask.sum() == 8 * 3 * 4


def test_an_octree_keeps_a_blades_path_at_level_0_so_the_scripted_cut_goes_through(tmp_path):
    import copy

    import yaml

    from pipeline.api import mesh_stage, preprocess_stage
    from pipeline.scene import load_scene
    from simulate.cut_stepper import CuttingStepper, blade_sweep
    from simulate.model import read_model

    scene_data = {
        "name": "octree_cut",
        "volume": {"phantom": "block", "size": [16, 8, 8], "spacing": [H, H, H]},
        "materials": {1: {"name": "a", "E": 1.0e5, "nu": 0.3, "density": 1000.0}},
        "mesh": {"max_level": 2},
        "boundary": {"fixed": [{"face": "zmin"}]},
        "solver": {"dt": 0.1, "steps": 6, "device": "cpu", "precision": "float64"},
        # the block spans -0.5 .. 15.5 x -0.5 .. 7.5 x -0.5 .. 7.5 cm; the scalpel goes down from above into the
        # middle, along x, out again, through what would be its coarse interior (off voxel centres: no
        # borderline faces)
        "blades": [{"name": "scalpel", "length": 0.03, "keyframes": [
            {"time": 0.0, "position": [0.045, 0.025, 0.085]}, {"time": 0.1, "position": [0.045, 0.025, 0.025]},
            {"time": 0.5, "position": [0.105, 0.025, 0.025]}, {"time": 0.6, "position": [0.105, 0.025, 0.085]}]}],
    }
    models = {}
    for name, data in (("with", scene_data), ("without", {k: v for k, v in scene_data.items() if k != "blades"})):
        path = tmp_path / f"{name}.yaml"
        path.write_text(yaml.safe_dump(copy.deepcopy(data), sort_keys=False))
        scene = load_scene(path)
        out = tmp_path / name
        preprocess_stage(scene, out, log=lambda *_: None)
        models[name] = (read_model(mesh_stage(scene, out, log=lambda *_: None)), scene)
    (plain, _), (refined, scene) = models["without"], models["with"]
    sweep = blade_sweep(scene.blades)
    everything = sweep(0.0, 0.6)
    assert ct.find_cut(plain.mesh, everything).coarse_crossed.size > 0  # the octree without the path: in the way
    assert ct.find_cut(refined.mesh, everything).coarse_crossed.size == 0
    assert refined.mesh.n_elements > plain.mesh.n_elements
    bc = scene.boundary
    run = CuttingStepper(refined, bc, scene.solver, sweep, device="cpu")
    for _ in range(6):
        assert run.step().converged
        assert run.check() == []
    assert sum(e.faces_cut for e in run.events) > 0 and _pieces(run.model) == 1
    # the octree meshed without the path, refined where the sweep meets it during the run, cuts the same
    # faces (the blade passes off cell centres: the small difference in deformation moves no face across it)
    contact = CuttingStepper(plain, bc, scene.solver, sweep, device="cpu")
    for _ in range(6):
        assert contact.step().converged
        assert contact.check() == []
    assert sum(e.elements_refined for e in contact.events) > 0 and _pieces(contact.model) == 1
    assert contact.model.mesh.n_elements < run.model.mesh.n_elements  # only where the blade went, no margin
    assert sum(e.faces_cut for e in contact.events) == sum(e.faces_cut for e in run.events)

    def crack_cells(m):
        from simulate.refinement import cut_face_cells

        pairs = cut_face_cells(m.mesh)  # (F, 2, 3): each face's two cells, in either order
        rows = np.array([np.concatenate(sorted(map(tuple, p))) for p in pairs])
        return rows[np.lexsort(rows.T[::-1])]

    assert np.array_equal(crack_cells(contact.model), crack_cells(run.model))


GUILLOTINE_SCENE = """
name: guillotine
volume: {phantom: block, size: [8, 3, 3], spacing: [0.01, 0.01, 0.01]}
materials: {1: {name: a, E: 1.0e6, nu: 0.3, density: 1000.0}}
boundary: {fixed: [{face: xmin}]}
loads: {gravity: {acceleration: [0, 0, -9.81]}}
solver: {analysis: dynamic, dt: 0.05, steps: 8, device: cpu, precision: float64}
output: {every: 2}
blades:
  - name: guillotine           # a horizontal edge across the bar (y -1 .. 3 cm) coming down at x = 3.5 cm
    edge: [[0, -0.01, 0], [0, 0.03, 0]]
    keyframes:
      - {time: 0.0, position: [0.035, 0.0, 0.03]}
      - {time: 0.2, position: [0.035, 0.0, -0.02]}
"""


def _guillotine(tmp_path):
    path = tmp_path / "guillotine.yaml"
    path.write_text(GUILLOTINE_SCENE)
    return path


def test_a_cutting_scene_runs_through_the_pipeline_and_writes_each_topology(tmp_path):
    import json

    import h5py
    import meshio

    from pipeline.cli import main

    out = tmp_path / "out"
    assert main(["run", str(_guillotine(tmp_path)), "--out", str(out), "--no-progress"]) == 0
    with h5py.File(out / "results.h5") as f:
        n0 = f["mesh/nodes"].shape[0]
        events = {k: f["topology_events"][k][()] for k in f["topology_events"]}
        cuts = len(events["step"])
        assert cuts >= 2 and len(f["topologies"]) == cuts  # the blade passes the bar in several steps
        assert events["faces_cut"].sum() == 9 and events["nodes_cloned"].sum() == 16  # cut through, once
        last = f["topologies"][str(cuts)]
        assert last["origin"].shape[0] == n0 + 16 and last["fields/displacement"].shape[1] == n0 + 16
        steps = np.concatenate([f["fields/step"][()]] + [f["topologies"][k]["fields/step"][()] for k in
                                                         sorted(f["topologies"], key=int)])
        assert steps.tolist() == [0, 2, 4, 6, 8]
        u_last = last["fields/displacement"][-1]
        origin = last["origin"][()]
        # a float64 run keeps its stresses in float64 too, in every topology
        assert all(g[name].dtype == np.float64 for g in (f["fields"], last["fields"])
                   for name in ("displacement", "stress", "von_mises"))
    # the VTU of each output has that output's topology; the free end has fallen, the held one has not
    report = json.loads((out / "report.json").read_text())
    assert report["cutting"]["cuts"] == cuts and report["cutting"]["final_nodes"] == n0 + 16
    vtus = report["outputs"]["vtu"]
    assert len(vtus) == 5
    counts = [meshio.read(out / "post" / v).points.shape[0] for v in vtus]
    assert counts[0] == n0 and counts[-1] == n0 + 16 and counts == sorted(counts)
    mesh = meshio.read(out / "post" / vtus[-1])
    assert np.array_equal(mesh.points, meshio.read(out / "post" / vtus[0]).points[origin])
    hexes = mesh.cells_dict["hexahedron"]
    beyond = mesh.points[hexes].mean(axis=1)[:, 0] > 0.035  # the elements past the cut plane
    free, held = np.unique(hexes[beyond]), np.unique(hexes[~beyond])
    assert not np.intersect1d(free, held).size  # the pieces share no node
    assert u_last[free, 2].mean() < -0.05 and abs(u_last[held, 2]).max() < 0.01  # one falls, one hangs
    # the crack per output (both sides of the 9 faces once through) and the blade's sweep between outputs
    import vtk
    from vtkmodules.util.numpy_support import vtk_to_numpy

    def polydata(name):
        r = vtk.vtkXMLPolyDataReader()
        r.SetFileName(str(out / "post" / name))
        r.Update()
        return r.GetOutput()

    assert len(report["outputs"]["cut_vtp"]) == len(report["outputs"]["blade_vtp"]) == 5
    crack = polydata(report["outputs"]["cut_vtp"][-1])
    # the crack's points alone: the 4 x 4 nodes of the cut plane and their 16 clones, each with its node of the VTU
    # (point data node_id) and that node's position and displacement
    assert crack.GetNumberOfPolys() == 2 * 9 and crack.GetNumberOfPoints() == 2 * 16
    node_id = vtk_to_numpy(crack.GetPointData().GetArray("node_id"))
    assert np.array_equal(np.sort(node_id), np.unique(node_id)) and node_id.size == 32
    assert np.array_equal(vtk_to_numpy(crack.GetPoints().GetData()), mesh.points[node_id])
    assert np.array_equal(vtk_to_numpy(crack.GetPointData().GetArray("displacement")), u_last[node_id])
    assert np.intersect1d(node_id, free).size == 16 and np.intersect1d(node_id, held).size == 16
    assert polydata(report["outputs"]["cut_vtp"][0]).GetNumberOfPolys() == 0
    area = 0.0
    for name in report["outputs"]["blade_vtp"]:
        tri = polydata(name)
        pts = vtk_to_numpy(tri.GetPoints().GetData()).reshape(-1, 3, 3) if tri.GetNumberOfPoints() else []
        area += sum(0.5 * np.linalg.norm(np.cross(t[1] - t[0], t[2] - t[0])) for t in pts)
    assert abs(area - 0.04 * 0.05) <= 1e-12  # the 4 cm edge came down 5 cm
    # the body's surface per output, the crack's walls marked: before the cut the bar's outer faces alone; after
    # it the same outer faces and both walls, closing each piece (every edge on exactly two faces)
    assert len(report["outputs"]["surface_vtp"]) == 5
    first, last = (polydata(report["outputs"]["surface_vtp"][k]) for k in (0, -1))
    cut_flag = [vtk_to_numpy(p.GetCellData().GetArray("cut")) for p in (first, last)]
    assert cut_flag[0].size == first.GetNumberOfPolys() > 0 and not cut_flag[0].any()
    assert last.GetNumberOfPolys() == first.GetNumberOfPolys() + 2 * 9 and int(cut_flag[1].sum()) == 2 * 9
    quads = vtk_to_numpy(last.GetPolys().GetConnectivityArray()).reshape(-1, 4)
    edges = np.sort(np.stack([quads, np.roll(quads, -1, axis=1)], axis=2).reshape(-1, 2), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert np.all(uses == 2)
    # the surface's points alone, each on one of its faces (the bar's interior nodes are left out)
    surface_nodes = vtk_to_numpy(last.GetPointData().GetArray("node_id"))
    assert np.array_equal(np.unique(quads), np.arange(last.GetNumberOfPoints()))
    assert last.GetNumberOfPoints() < mesh.points.shape[0]
    assert np.array_equal(vtk_to_numpy(last.GetPoints().GetData()), mesh.points[surface_nodes])


def test_a_cutting_run_interrupted_after_a_cut_resumes_to_the_same_result(tmp_path, monkeypatch):

    from pipeline.cli import main

    scene = _guillotine(tmp_path)
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0
    _interrupt_and_resume(scene, cut, monkeypatch, 6)  # Ctrl-C after step 6: the last checkpoint holds the cuts
    _assert_same_cutting_run(full, cut, ("hexes", "origin", "fields/step", "fields/displacement", "fields/velocity"),
                             ("step", "faces_cut", "nodes_cloned"))


def test_a_run_with_crack_smoothing_interrupted_after_a_cut_resumes_to_the_same_result(tmp_path, monkeypatch):
    """solver.crack_smoothing: the replayed cuts patch the hierarchy smoothed at the crack as the run did, omega
    of the first cut included, so the resumed run is the uninterrupted one bit for bit."""
    import simulate.simulation as simulation
    from pipeline.cli import main

    scene = tmp_path / "guillotine.yaml"
    scene.write_text(GUILLOTINE_SCENE.replace("precision: float64}", "precision: float64, crack_smoothing: 2}"))
    full, cut = tmp_path / "full", tmp_path / "cut"
    patched, patch = [], simulation.patch_hierarchy

    def kept(*args, **kwargs):
        patched.append(patch(*args, **kwargs))
        return patched[-1]

    monkeypatch.setattr(simulation, "patch_hierarchy", kept)
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0
    assert patched and all(h is not None and h.fine_smoothing_matrix is not None for h in patched)  # it smoothed
    _interrupt_and_resume(scene, cut, monkeypatch, 6)
    _assert_same_cutting_run(full, cut, ("hexes", "origin", "fields/step", "fields/displacement", "fields/velocity"),
                             ("step", "faces_cut", "nodes_cloned"))


def _interrupt_and_resume(scene, out, monkeypatch, step):
    """``hexcut run`` of ``scene`` into ``out`` stopped by Ctrl-C after ``step``, then resumed to the end."""
    from conftest import interrupt_simulation_at
    from pipeline.cli import main

    restore = interrupt_simulation_at(monkeypatch, step)
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 130
    restore()
    assert main(["run", str(scene), "--out", str(out), "--no-progress", "--resume"]) == 0


def _assert_same_cutting_run(full, cut, topology_names, event_names):
    """The two runs' results.h5 hold the same datasets, equal bit for bit, but the wall-clock timings
    (series/wall_s, the events' *_ms): each topology's fields (stress and von Mises too), parent maps and faces
    cut, the first topology's fields, the per-step series, a hybrid run's overlap. Among them, every topology has
    ``topology_names`` and the events ``event_names``."""
    import h5py

    def datasets(f):
        out = {}
        f.visititems(lambda name, obj: out.__setitem__(name, obj) if isinstance(obj, h5py.Dataset) else None)
        return out

    with h5py.File(full / "results.h5") as a, h5py.File(cut / "results.h5") as b:
        da, db = datasets(a), datasets(b)
        assert sorted(da) == sorted(db)
        assert a["topologies"] and all(f"topologies/{k}/{name}" in da for k in a["topologies"] for name in
                                       topology_names)
        assert all(f"topology_events/{name}" in da for name in event_names)
        timed = [n for n in da if n == "series/wall_s" or (n.startswith("topology_events/") and n.endswith("_ms"))]
        for name in sorted(set(da) - set(timed)):
            x, y = da[name][()], db[name][()]
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"), name


HYBRID_CUT_SCENE = """
name: hybrid_cut
volume: {phantom: bar, size: [20, 3, 3], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: soft, E: 1.0e8, nu: 0.3, density: 1000.0}
  2: {name: stiff, E: 3.0e9, nu: 0.3, density: 1000.0}
  3: {name: medium, E: 5.0e8, nu: 0.3, density: 1000.0}
boundary: {fixed: [{face: xmin}]}
loads: {gravity: {acceleration: [0, 0, -9.81]}}
solver: {analysis: dynamic, dt: 0.02, steps: 8, device: cpu, precision: float64, coupling: hybrid,
         corotational: false, tolerance: 1.0e-9}
output: {every: 2}
blades:
  - name: knife                # an edge across the bar (y -1 .. 4 cm) down through two of its three rows at
    edge: [[0, -0.01, 0], [0, 0.04, 0]]    # x = 12.5 cm, in the stiff section, inside the overlap
    keyframes:
      - {time: 0.0, position: [0.125, 0.0, 0.035]}
      - {time: 0.1, position: [0.125, 0.0, 0.005]}
"""


def test_a_hybrid_cutting_run_interrupted_after_a_cut_resumes_to_the_same_result(tmp_path, monkeypatch):
    from pipeline.cli import main

    scene = tmp_path / "hybrid_cut.yaml"
    scene.write_text(HYBRID_CUT_SCENE)
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0
    import h5py

    with h5py.File(full / "results.h5") as f:
        assert "overlap" in f and len(f["topology_events/step"]) >= 2  # hybrid, cut in more than one step
        assert int(f["topology_events/step"][0]) <= 4
    _interrupt_and_resume(scene, cut, monkeypatch, 4)  # Ctrl-C after step 4: the checkpoint holds a cut
    _assert_same_cutting_run(full, cut, ("hexes", "origin", "fields/displacement", "fields/efg_correction"),
                             ("step", "faces_cut", "nodes_cloned"))


def test_a_cut_through_a_material_interface_lengthens_the_meshless_distances_and_keeps_the_shape_functions():
    # a bar of two materials meeting at x = 4 cm (between voxel columns 3 and 4); the cut plane y = 1.5 cm
    # runs from x = 1 to 7 cm over the upper half of the height, across the interface and its overlap
    from scipy.sparse.csgraph import dijkstra

    from simulate import meshless
    from simulate.overlap import build_overlap

    labels = np.ones((8, 4, 4), np.int32)
    labels[4:] = 2
    model = _bar(labels=labels)
    y0 = 0.015
    tri = np.array([[[0.01, y0, 0.015], [0.07, y0, 0.015], [0.07, y0, 0.1]],
                    [[0.01, y0, 0.015], [0.07, y0, 0.1], [0.01, y0, 0.1]]])
    _, cloning, cut = _cut(model, tri)
    assert cloning.n_clones > 0

    def distances(m):
        ov = build_overlap(m, 2, for_cuts=True)  # with its material distances and Gauss points kept
        hexes = np.searchsorted(ov.nodes, m.mesh.hexes[ov.elements])
        indptr, indices, weights = meshless.element_graph(hexes, m.mesh.nodes[ov.nodes], ov.m)
        G = sparse.csr_matrix((weights, indices, indptr), shape=(ov.n, ov.n))
        return ov, dijkstra(G, directed=False)

    before, D0 = distances(model)
    after, D1 = distances(cut)
    # two nodes facing each other across the crack, off the crack's plane, at the interface's x
    X = model.mesh.nodes
    a = np.flatnonzero(np.all(np.isclose(X, [0.035, y0 - 0.01, 0.035]), axis=1))[0]  # on the top face, 2 cm
    b = np.flatnonzero(np.all(np.isclose(X, [0.035, y0 + 0.01, 0.035]), axis=1))[0]  # above the crack's front
    ia, ib = np.searchsorted(before.nodes, [a, b])
    ja, jb = np.searchsorted(after.nodes, [a, b])  # the uncloned nodes keep their ids
    assert D1[ja, jb] > 2.0 * D0[ia, ib], (D0[ia, ib], D1[ja, jb])  # around the crack's front now
    # the overlap's own distances (D[J, I], within the supports) are these: b lies in a's support (radius 5.5 cm)
    # before the cut at 2 cm, after it at 4.8 cm, around the crack's front
    assert ia in before.distances[ib].indices and ja in after.distances[jb].indices
    assert np.isclose(before.distances[ib, ia], D0[ia, ib], rtol=1e-12, atol=0.0)
    assert np.isclose(after.distances[jb, ja], D1[ja, jb], rtol=1e-12, atol=0.0)
    # the cut overlap's shape functions: a partition of unity that reproduces linear fields, at its nodes ...
    Xa = cut.mesh.nodes[after.nodes]
    assert np.abs(after.E @ np.ones(after.n) - 1.0).max() <= 1e-10
    assert np.abs(after.E @ Xa - Xa).max() <= 1e-10 * np.abs(Xa).max()
    # ... and at the Gauss points the EFG rows integrate: sum phi = 1, sum phi X = x, sum grad phi = 0,
    # sum grad phi (x) X = I
    from simulate import hex8

    gp_ptr, support, phi, dphi = after.gauss
    N = hex8.shape_functions(hex8.gauss_2x2x2()[0])  # (8 q, 8 a)
    xq = np.einsum("qa,eak->eqk", N, Xa[after.hexes]).reshape(-1, 3)
    point = np.repeat(np.arange(gp_ptr.size - 1), np.diff(gp_ptr))
    n_q = gp_ptr.size - 1
    assert n_q == 8 * after.elements.size and support.size > 4 * n_q

    def summed(v):
        out = np.zeros((n_q,) + v.shape[1:])
        np.add.at(out, point, v)
        return out

    scale = np.abs(Xa).max()
    assert np.abs(summed(phi) - 1.0).max() <= 1e-10
    assert np.abs(summed(phi[:, None] * Xa[support]) - xq).max() <= 1e-10 * scale
    assert np.abs(summed(dphi)).max() <= 1e-10 / scale
    grad_x = summed(dphi[:, :, None] * Xa[support][:, None, :])  # (q, derivative, coordinate)
    assert np.abs(grad_x - np.eye(3)).max() <= 1e-10


def test_a_hybrid_run_goes_on_through_a_cut_across_the_interface():
    from simulate.cut_stepper import CuttingStepper

    labels = np.ones((8, 3, 3), np.int32)
    labels[4:] = 2
    model = _bar(labels=labels)
    plane = _plane_x(0.045, (-1.0, 0.015), (-1.0, 1.0))  # a partial cut inside the overlap, on its stiff side
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", dt=0.01, steps=4, tolerance=1e-10, precision="float64",
                              coupling="hybrid", corotational=False)
    run = CuttingStepper(model, bc, settings, lambda t0, t1: plane if t0 == 0.0 else np.zeros((0, 3, 3)),
                         device="cpu")
    for _ in range(4):
        assert run.step().converged
        assert run.check() == []
    assert run.simulation.coupling is not None and run.events[0].nodes_cloned == 2 * 4
    assert set(run.simulation.overlap.nodes.tolist()) & set(range(model.mesh.n_nodes, run.model.mesh.n_nodes))


_OCTREE_LABELS = None


def _octree_labels():
    global _OCTREE_LABELS
    if _OCTREE_LABELS is None:
        rng = np.random.default_rng(7)
        lab = np.ones((12, 8, 8), np.int32)
        lab[:, :, 4:] = 2
        lab[3:9, 2:6, 2:6] = np.where(rng.random((6, 4, 4)) < 0.5, 3, lab[3:9, 2:6, 2:6])  # a speckled inclusion
        _OCTREE_LABELS = lab
    return _OCTREE_LABELS


def _random_blade_paths(examples: int, lab: np.ndarray, prerefined: bool, lo=(-0.01, -0.01, -0.01),
                        hi=(0.13, 0.09, 0.09)) -> list[tuple[int, int]]:
    """Seeded (derandomised) hypothesis: a straight edge on two random poses (position and turn) sweeps a small
    octree of three materials (contrast 1e3) held at x-min, dynamic and co-rotational, for 3 steps; the octree
    keeps the path at level 0 (``prerefined``, as the mesh stage does) or is refined where the blade meets coarse
    elements (on contact). After every step: the validator passes (each label's mass, the faces parted against
    those cut), the state is finite, kinetic + elastic energy stay below the work put in, and every solve
    converged. ``lab``: the labels (1, 2, 3); the blade's poses lie in the box ``lo``..``hi`` [m]. Returns (faces
    cut, elements refined) per path."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from simulate.blades import Blade, Keyframe, swept_triangles, swept_voxels
    from simulate.cut_stepper import CuttingStepper
    from simulate.octree import octree_hex_mesh

    mats = (Material("a", 1, 1e5, 0.3, 1000.0), Material("b", 2, 1e7, 0.45, 1200.0),
            Material("c", 3, 1e8, 0.3, 1500.0))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    solver = SolverSettings(analysis="dynamic", corotational=True, dt=0.01, steps=3, tolerance=1e-8,
                            precision="float64", preconditioner="multigrid", rayleigh_alpha=0.5)
    pos = st.tuples(*[st.floats(a, b) for a, b in zip(lo, hi, strict=True)])
    turn = st.tuples(*[st.floats(-0.8, 0.8)] * 3)
    paths = []
    uniform = None if prerefined else octree_hex_mesh(lab - 1, lab, np.full(3, H), np.zeros(3), np.eye(3),
                                                      max_level=2)

    @settings(max_examples=examples, deadline=None, derandomize=True, database=None)
    @given(length=st.floats(0.01, 0.05), p0=pos, p1=pos, r0=turn, r1=turn)
    def one(length, p0, p1, r0, r1):
        if np.linalg.norm(np.subtract(p1, p0)) < 5e-3:  # a blade (nearly) at rest would sweep (next to) nothing
            p1 = (p0[0] + 0.02, p0[1], p0[2])
        blade = Blade("b", ((0.0, 0.0, 0.0), (0.0, 0.0, length)), (Keyframe(0.0, p0, r0), Keyframe(0.03, p1, r1)))
        om = uniform
        if prerefined:
            refine = swept_voxels(blade, lab.shape, np.zeros(3), np.full(3, H), np.eye(3), margin=2)
            om = octree_hex_mesh(lab - 1, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=2, refine=refine)
        model = Model(om.mesh, mats, constraints=om.constraints)
        run = CuttingStepper(model, bc, solver, lambda t0, t1: swept_triangles(blade, t0, t1), device="cpu")
        for _ in range(3):
            stats = run.step()
            assert stats.converged, stats.failure
            assert run.check() == []
            assert np.isfinite(run.simulation.displacement()).all()
            energy = stats.kinetic_energy + stats.elastic_energy
            assert energy <= stats.external_work + 1e-9 * max(abs(stats.external_work), 1e-12)
        paths.append((sum(e.faces_cut for e in run.events), sum(e.elements_refined for e in run.events)))

    one()
    return paths


def test_two_hundred_random_blade_paths_through_a_heterogeneous_octree_keep_it_valid_and_bounded():
    # (this volume's octree is level 0 throughout: every voxel lies next to a sub-domain's boundary)
    cuts = [faces for faces, _ in _random_blade_paths(200, _octree_labels(), prerefined=True)]
    # every example is a path (measured at 2ac0652: 173 of the 200 cut, a median of 9 faces)
    assert len(cuts) == 200 and np.count_nonzero(cuts) >= 0.8 * len(cuts), (len(cuts), np.count_nonzero(cuts))


def test_random_blade_paths_through_a_coarse_octree_refine_it_on_contact_and_keep_it_valid():
    # two materials in 5-voxel slabs: their octree (max level 2) has 24 elements of level 1 among 1,008 of level 0
    # inside the slabs; the octree as the mesh stage makes it without the blade, the poses inside the body: the
    # sweep meets coarse elements, which each step refines (the hierarchy patched) before it cuts
    lab = np.ones((12, 10, 10), np.int32)
    lab[:, :, 5:] = 2
    paths = _random_blade_paths(60, lab, prerefined=False, lo=(0.02, 0.02, 0.02), hi=(0.10, 0.08, 0.08))
    # measured at 2ac0652: all 60 cut, 58 refined first
    assert len(paths) == 60 and sum(r > 0 for _, r in paths) >= 0.75 * len(paths)


def test_a_static_cut_that_frees_a_piece_nothing_holds_is_refused_naming_it():
    from simulate.cut_stepper import CutError, CuttingStepper

    model = _bar(8, 3, 3)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="static", dt=1.0, steps=2, precision="float64")
    run = CuttingStepper(model, bc, settings, lambda t0, t1: _plane_x(0.045) if t0 == 1.0 else np.zeros((0, 3, 3)),
                         device="cpu")
    assert run.step().converged
    with pytest.raises(CutError, match=r"piece 2 of 2 \(27 elements.*unheld by the boundary conditions"):
        run.step()
    assert run.model.mesh.n_nodes == model.mesh.n_nodes  # the cut was not taken


#: the bar phantom's three materials, held at x-min under gravity (the pipeline cut scenes below)
BAR_HELD_UNDER_GRAVITY = """materials:
  1: {name: soft, E: 1.0e6, nu: 0.3, density: 1000.0}
  2: {name: stiff, E: 3.0e7, nu: 0.3, density: 1000.0}
  3: {name: medium, E: 5.0e6, nu: 0.3, density: 1000.0}
boundary: {fixed: [{face: xmin}]}
loads: {gravity: {acceleration: [0, 0, -9.81]}}
"""


def test_a_hybrid_cutting_run_marks_each_topologys_own_overlap(tmp_path):
    import h5py
    import meshio

    from pipeline.cli import main

    scene = tmp_path / "hybrid_cut.yaml"
    scene.write_text("""
name: hybrid_cut
volume: {phantom: bar, size: [20, 3, 3], spacing: [0.01, 0.01, 0.01]}
""" + BAR_HELD_UNDER_GRAVITY + """blades:
  - {name: cleaver, edge: [[0, -0.01, 0], [0, 0.03, 0]],
     keyframes: [{time: 0.0, position: [0.125, 0.0, 0.03]}, {time: 0.02, position: [0.125, 0.0, 0.005]}]}
solver: {dt: 0.01, steps: 3, coupling: hybrid, corotational: false, precision: float64, device: cpu}
output: {every: 1, png: false}
""")
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    with h5py.File(out / "results.h5") as f:
        assert "overlap" in f and len(f["topologies"]) >= 1
        last = f["topologies"][str(len(f["topologies"]))]
        want = np.zeros(last["hexes"].shape[0], np.int32)
        want[last["overlap_elements"][()]] = 1
    final = meshio.read(out / "post" / "step_00003.vtu")
    assert np.array_equal(final.cell_data["overlap"][0], want) and want.sum() > 0


ON_CONTACT_SCENE = """
name: on_contact
volume: {phantom: block, size: [16, 8, 8], spacing: [0.01, 0.01, 0.01]}
materials: {1: {name: a, E: 1.0e5, nu: 0.3, density: 1000.0}}
mesh: {max_level: 2, blade_refinement: on_contact}
boundary: {fixed: [{face: zmin}]}
solver: {dt: 0.1, steps: 6, device: cpu, precision: float64}
blades:
  - name: scalpel            # down into the middle of the block, along x through its coarse interior, out
    length: 0.03
    keyframes:
      - {time: 0.0, position: [0.045, 0.025, 0.085]}
      - {time: 0.1, position: [0.045, 0.025, 0.025]}
      - {time: 0.5, position: [0.105, 0.025, 0.025]}
      - {time: 0.6, position: [0.105, 0.025, 0.085]}
"""


def test_a_run_that_refines_on_contact_writes_each_topology_and_resumes_to_the_same_result(tmp_path, monkeypatch):
    import json

    import h5py
    import meshio

    from pipeline.cli import main
    from simulate.model import read_model

    scene = tmp_path / "on_contact.yaml"
    scene.write_text(ON_CONTACT_SCENE)
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(["run", str(scene), "--out", str(full), "--no-progress"]) == 0
    model = read_model(full / "model.h5")
    assert model.mesh.level.max() > 0 and ct.find_cut(model.mesh, np.zeros((0, 3, 3))).n_cut == 0
    with h5py.File(full / "results.h5") as f:
        ev = {k: f["topology_events"][k][()] for k in f["topology_events"]}
        assert ev["elements_refined"].sum() > 0 and np.all(np.diff(ev["elements"]) >= 0)
        last = f["topologies"][str(len(ev["step"]))]
        assert last["nodes"].shape[0] == last["fields/displacement"].shape[1]
        assert np.any(last["origin"][()] < 0)  # nodes the refinements made
        assert last["subdomain"].shape[0] == last["hexes"].shape[0] == ev["elements"][-1]
    report = json.loads((full / "report.json").read_text())
    vtus = report["outputs"]["vtu"]
    final = meshio.read(full / "post" / vtus[-1])
    assert final.cells_dict["hexahedron"].shape[0] == ev["elements"][-1]
    assert final.cell_data_dict["subdomain"]["hexahedron"].shape[0] == ev["elements"][-1]
    _interrupt_and_resume(scene, cut, monkeypatch, 4)  # Ctrl-C after step 4: the checkpoint holds refined cuts
    _assert_same_cutting_run(full, cut, ("hexes", "nodes", "origin", "refined", "cut_faces", "fields/displacement",
                                         "fields/velocity"),
                             ("step", "faces_cut", "nodes_cloned", "elements_refined", "elements"))


BELOW_VOXEL_SCENE = """
name: below_voxel
volume: {phantom: bar, size: [16, 4, 4], spacing: [0.01, 0.01, 0.01]}
""" + BAR_HELD_UNDER_GRAVITY + """cutting: {refine_below_voxel: 1}
blades:
  - {name: cleaver, edge: [[0, -0.01, 0], [0, 0.05, 0]],
     keyframes: [{time: 0.0, position: [0.0608, 0.0, 0.05]}, {time: 0.02, position: [0.0608, 0.0, -0.02]}]}
solver: {dt: 0.01, steps: 3, device: cpu, precision: float64}
output: {every: 1, png: false}
"""


def test_a_run_below_the_voxel_cuts_on_the_finer_lattice_along_the_blade(tmp_path):
    # cutting.refine_below_voxel: 1 splits the voxels along the cleaver's path in two each way when meshing;
    # the cleaver 0.8 mm past a voxel centre then cuts the bar through on the half-voxel face nearest it
    # (x = 6 cm; a voxel face would be 4.2 mm off), 8 x 8 faces, and the report says so
    import json

    import h5py

    from pipeline.api import mesh_stage
    from pipeline.cli import main
    from pipeline.scene import load_scene
    from simulate.model import read_model

    scene = tmp_path / "below_voxel.yaml"
    scene.write_text(BELOW_VOXEL_SCENE)
    out = tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    model = read_model(out / "model.h5")
    fine = model.mesh.level == 0
    assert model.mesh.voxel_level == 1 and fine.sum() == 3 * 16 * 8  # 3 voxel columns (the path, 1 each side)
    assert np.all(model.mesh.level[~fine] == 1) and not ct.check_topology(model, ct.element_groups_per_node(model))
    with h5py.File(out / "results.h5") as f:
        last = f["topologies"][str(len(f["topologies"]))]
        nodes, hexes, pairs = last["nodes"][()], last["hexes"][()], last["cut_faces"][()]
        assert f["topology_events"]["elements_refined"][()].sum() == 0  # all of it refined ahead
    x = nodes[hexes].mean(axis=1)[pairs].mean(axis=1)[:, 0]
    assert pairs.shape[0] == 64 and np.allclose(x, 0.06, rtol=0, atol=1e-12)
    report = json.loads((out / "report.json").read_text())
    assert report["cutting"]["faces_cut"] == 64 and report["cutting"]["final_elements"] == model.mesh.n_elements
    assert report["cutting"]["levels_below_voxel"] == 1
    # the mesh stage depends on the key: at 0 the model is the voxel grid again
    s = load_scene(scene)
    mesh_stage(type(s)(**{**s.__dict__, "cutting": type(s.cutting)(0), "raw": {**s.raw, "cutting": {}}}), out)
    assert read_model(out / "model.h5").mesh.voxel_level == 0


@pytest.mark.parametrize("corner", [True, False])
def test_a_cuts_local_meshless_update_is_the_overlap_built_anew(corner):
    # a bar of two materials meeting at x = 7.5 cm; a slit y = 2.8 cm from x = 5 to 11 cm across the interface
    # and its overlap, through the top 2 voxels of a 24 x 24 section (corner: the update redoes under half the
    # overlap's rows and splices K) or the top 4 of an 8 x 8 one (most of it: K summed whole). Either way the
    # locally updated overlap is the one built from scratch on the cut model: the same distances, shape
    # functions, Gauss points, K and M
    from simulate.overlap import build_overlap, updated_after_cut

    n = 24 if corner else 8
    labels = np.ones((16, n, n), np.int32)
    labels[8:] = 2
    model = _bar(labels=labels)
    z0 = (n - 2.5) * H if corner else 3.5 * H
    y0 = 0.028
    tri = np.array([[[0.05, y0, z0], [0.11, y0, z0], [0.11, y0, 1.0]],
                    [[0.05, y0, z0], [0.11, y0, 1.0], [0.05, y0, 1.0]]])
    _, cloning, cut = _cut(model, tri)
    before = build_overlap(model, 2, for_cuts=True)
    local = updated_after_cut(before, cut, cloning.node_parent, 2)
    anew = build_overlap(cut, 2, for_cuts=True)
    assert local is not None and (local.seconds["rows_redone"] < local.n // 2) == corner
    assert local.seconds["points_redone"] < anew.n
    for name in ("elements", "nodes", "boundary", "interface", "m", "radius", "M", "hexes", "h"):
        assert np.array_equal(getattr(local, name), getattr(anew, name)), name
    for name in ("E", "K", "distances"):
        a, b = getattr(local, name), getattr(anew, name)
        assert a.shape == b.shape and a.nnz == b.nnz and abs(a - b).max() <= 1e-14 * abs(b).max(), name
    for x, y in zip(local.gauss, anew.gauss, strict=True):
        assert np.array_equal(x, y)


def test_a_cut_that_changes_the_overlaps_elements_is_built_anew():
    # a crack along the interface plane itself: the clones on one side are no interface nodes, so the overlap's
    # rings (and its elements) change, and the local update declines
    from simulate.overlap import build_overlap, updated_after_cut

    labels = np.ones((8, 4, 4), np.int32)
    labels[4:] = 2
    model = _bar(labels=labels)
    _, cloning, cut = _cut(model, _plane_x(0.035))
    before = build_overlap(model, 2, for_cuts=True)
    assert updated_after_cut(before, cut, cloning.node_parent, 2) is None


def test_a_hybrid_runs_later_cuts_update_its_overlap_locally():
    # the first cut builds the overlap anew, keeping what the second one updates from; after the second, the
    # run's overlap is the local update (it says how many points it redid) and equals the overlap built anew
    from simulate.cut_stepper import CuttingStepper
    from simulate.overlap import build_overlap

    labels = np.ones((8, 6, 6), np.int32)
    labels[4:] = 2
    model = _bar(labels=labels)
    def slit(y0):  # a slit y = y0 from x = 0.5 to 6.5 cm (across the interface at 3.5 cm), the top 2 voxels deep
        a, b, c, d = [0.005, y0, 0.035], [0.065, y0, 0.035], [0.065, y0, 1.0], [0.005, y0, 1.0]
        return np.array([[a, b, c], [a, c, d]])

    first, second = slit(0.015), slit(0.035)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", dt=0.01, steps=3, tolerance=1e-10, precision="float64",
                              coupling="hybrid", corotational=False)
    sweeps = {0: first, 1: second}
    run = CuttingStepper(model, bc, settings,
                         lambda t0, t1: sweeps.get(int(round(t0 / 0.01)), np.zeros((0, 3, 3))), device="cpu")
    for _ in range(3):
        assert run.step().converged
        assert run.check() == []
    assert len(run.events) == 2
    local = run.simulation.overlap
    assert "points_redone" in local.seconds
    anew = build_overlap(run.model, 2)
    assert np.array_equal(local.nodes, anew.nodes) and np.array_equal(local.M, anew.M)
    assert abs(local.K - anew.K).max() <= 1e-14 * abs(anew.K).max()
    assert abs(local.E - anew.E).max() <= 1e-14


def test_the_boundary_faces_close_the_surface_of_a_holed_block_outward(rng):
    """Every exposed face once: with a hole of one voxel the count is the block's faces plus the hole's six, the
    outward area vectors sum to zero (a closed surface) and the divergence theorem gives the volume."""
    from simulate.boundary import boundary_faces

    labels = np.ones((5, 4, 3), np.int32)
    labels[2, 1, 1] = 0  # an inner void voxel
    model = _bar(labels=labels)
    faces = boundary_faces(model.mesh.hexes)
    assert faces.shape[0] == 2 * (5 * 4 + 4 * 3 + 5 * 3) + 6
    assert np.unique(np.sort(faces, axis=1), axis=0).shape[0] == faces.shape[0]
    x = model.mesh.nodes[faces]  # (F, 4, 3)
    area = 0.5 * np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1])  # planar quads: the vector area
    assert np.allclose(area.sum(axis=0), 0.0, atol=1e-15)
    volume = np.sum(np.einsum("fi,fi->f", x.mean(axis=1), area)) / 3.0
    assert volume == pytest.approx((5 * 4 * 3 - 1) * H ** 3, rel=1e-12)


def test_a_node_incidence_is_moved_only_for_a_cut_of_its_mesh():
    model = _bar(labels=np.full((4, 2, 2), 1, np.int32))
    incidence = NodeIncidence(model.mesh.hexes, model.mesh.n_nodes, "cpu")
    n = model.mesh.n_nodes
    with pytest.raises(ValueError, match="no cut of a mesh"):
        NodeIncidence.after_cut(incidence, model.mesh.hexes[:-1], np.arange(n))
    hexes = model.mesh.hexes.copy()
    hexes[0, 0] = n  # a new node in an element, but the parent map says it copies a node the element never had
    other = int(np.setdiff1d(np.arange(n), model.mesh.hexes[0])[0])
    with pytest.raises(ValueError, match="parent map does not explain"):
        NodeIncidence.after_cut(incidence, hexes, np.append(np.arange(n), other))
    swapped = model.mesh.hexes.copy()
    swapped[0, 0] = swapped[1, 7] = n  # two elements' corners on a clone of one of them only: the second is wrong
    with pytest.raises(ValueError, match="not its node's clone|parent map does not explain"):
        NodeIncidence.after_cut(incidence, swapped, np.append(np.arange(n), model.mesh.hexes[0, 0]))


def test_pairs_in_finds_the_unordered_pairs_of_a_table(rng):
    """pairs_in against a set of frozensets: either order, pairs with one member listed but not the pair, none."""
    table = rng.integers(0, 40, size=(30, 2))
    pairs = np.vstack([table[:10, ::-1], table[10:15], rng.integers(0, 60, size=(200, 2))])
    known = {frozenset(map(int, p)) for p in table}
    expected = np.array([frozenset(map(int, p)) in known for p in pairs])
    assert expected[:15].all() and not expected.all()
    assert np.array_equal(ct.pairs_in(pairs, table), expected)
    assert not ct.pairs_in(pairs, np.zeros((0, 2), np.int64)).any()
    assert ct.pairs_in(np.zeros((0, 2), np.int64), table).shape == (0,)


def test_a_hybrid_run_goes_on_through_a_cut_that_misses_the_overlap():
    # a partial cut in the soft part, a column away from the overlap's outer ring (the overlap: two rings of
    # elements about the interface at x = 4 cm): no sampling point changes, the overlap carries over as it was
    from simulate.cut_stepper import CuttingStepper
    from simulate.overlap import build_overlap

    labels = np.ones((8, 3, 3), np.int32)
    labels[4:] = 2
    model = _bar(labels=labels)
    # two cuts: the overlap after the first is built for the local update, which the second takes
    planes = [_plane_x(0.005, (-1.0, 0.015), (-1.0, 1.0)), _plane_x(0.005, (0.015, 1.0), (-1.0, 0.015))]
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="ymin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", dt=0.01, steps=3, tolerance=1e-10, precision="float64",
                              coupling="hybrid", corotational=False)
    run = CuttingStepper(model, bc, settings, lambda t0, t1: planes[round(t0 / 0.01)] if t0 < 0.015 else
                         np.zeros((0, 3, 3)), device="cpu")
    before = run.simulation.overlap
    for _ in range(3):
        assert run.step().converged
        assert run.check() == []
    after = run.simulation.overlap
    assert len(run.events) == 2 and run.events[0].nodes_cloned == 2 * 4 and run.events[1].nodes_cloned > 0
    clones = set(range(model.mesh.n_nodes, run.model.mesh.n_nodes))
    assert not clones & set(after.nodes.tolist())  # the cut missed the overlap
    fresh = build_overlap(run.model, 2, for_cuts=True)
    assert np.array_equal(after.nodes, before.nodes) and np.array_equal(after.nodes, fresh.nodes)
    assert abs(after.K - fresh.K).max() <= 1e-12 * abs(fresh.K).max()
    assert abs(after.E - fresh.E).max() <= 1e-12


def _cut_runs(case: str):
    """A CuttingStepper whose blade cuts in its first or second step, per kind of Simulation a cut replaces."""
    from simulate.cut_stepper import CuttingStepper
    from simulate.octree import octree_hex_mesh

    held = "zmin" if case == "co-rotational multigrid, deflated" else "xmin"
    bc = BoundaryConditions(constraints=(Constraint(Selection(face=held)),), gravity=Gravity((0.0, 0.0, -9.81)))
    if case == "co-rotational multigrid, deflated":
        from benchmarks.bench_cut import layered_block, square_blade

        blade, dt = square_blade(8, 60), 1.0 / 60.0
        settings = SolverSettings(analysis="dynamic", dt=dt, steps=4, tolerance=1e-6, precision="float32",
                                  preconditioner="multigrid")
        return CuttingStepper(layered_block(8), bc, settings,
                              lambda t0, t1: blade if t0 < 1.5 * dt <= t1 else np.zeros((0, 3, 3)), device="cpu")
    if case == "hybrid":
        labels = np.ones((8, 3, 3), np.int32)
        labels[4:] = 2
        model, plane = _bar(labels=labels), _plane_x(0.045, (-1.0, 0.015), (-1.0, 1.0))
        settings = SolverSettings(analysis="dynamic", dt=0.01, steps=4, tolerance=1e-10, precision="float64",
                                  coupling="hybrid", corotational=False)
    else:  # a refinement: level-1 octree elements on the blade's path
        lab = np.full((16, 8, 8), 2, np.int32)
        om = octree_hex_mesh(lab - 2, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=1)
        model = Model(om.mesh, (Material("stiff", 2, 1e7, 0.3, 2000.0),), constraints=om.constraints)
        plane = _plane_x(0.0752)
        settings = SolverSettings(analysis="dynamic", dt=1e-3, steps=4, tolerance=1e-10, precision="float64",
                                  preconditioner="multigrid")
    return CuttingStepper(model, bc, settings, lambda t0, t1: plane if t0 == 0.0 else np.zeros((0, 3, 3)),
                          device="cpu")


@pytest.mark.parametrize("case", ["co-rotational multigrid, deflated", "hybrid", "refinement"])
def test_a_cut_frees_the_simulation_before_it_within_its_update(case, monkeypatch):
    """A cut replaces the run's Simulation; the old one (on CUDA its device arrays and graphs) must be gone by the
    time the new one takes its first step, without the collector. Objects it owned held it in reference cycles
    (the state's growth callback, the deflation's probe, the hybrid coupling), and the stepper held it through
    the step after: it was freed there, or by the collector inside later steps."""
    import gc
    import weakref

    run = _cut_runs(case)
    before, gone_at_step = None, []
    real_step = Simulation.step

    def spied(self):
        if before is not None and before() is not self:
            gone_at_step.append(before() is None)
        return real_step(self)

    monkeypatch.setattr(Simulation, "step", spied)
    gc.collect()
    gc.disable()
    try:
        for _ in range(2):
            before = weakref.ref(run.simulation)
            assert run.step().converged
            if gone_at_step:
                break
        assert run.events, "the blade cut nothing"
        assert gone_at_step == [True], f"{case}: the Simulation before the cut outlived its update"
        if case == "refinement":
            assert run.events[0].elements_refined > 0
        if case == "hybrid":
            assert run.simulation.coupling is not None
            assert run.step().converged  # the coupling's simulation is the live one
    finally:
        gc.enable()
