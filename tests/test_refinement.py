"""Refining an octree during a run (simulate.refinement): the refined mesh is a valid balanced octree, fields
carry over exactly where they can (linear fields, kept nodes, hanging-node rows), mass is conserved, earlier
cuts survive, and a cut through a coarse interior refined on contact behaves as one meshed fine ahead."""

import numpy as np
import pytest

from simulate import cutting as ct
from simulate import refinement as rf
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, resolve
from simulate.model import Material, Model
from simulate.octree import octree_hex_mesh
from simulate.settings import SolverSettings
from simulate.simulation import Simulation

H = 0.01
MATERIALS = (Material("soft", 1, 1e5, 0.3, 1000.0), Material("stiff", 2, 1e7, 0.3, 2000.0))


def _octree(shape=(16, 16, 16), split=8, max_level=2, direction=None) -> Model:
    direction = np.eye(3) if direction is None else direction
    lab = np.ones(shape, np.int32)
    lab[:, :, split:] = 2
    om = octree_hex_mesh(lab - 1, lab, np.full(3, H), np.array([0.1, -0.2, 0.3]), direction, max_level=max_level)
    return Model(om.mesh, MATERIALS, constraints=om.constraints,
                 domains={"subdomain": om.subdomain, "boundary_elements": om.boundary_elements})


def _quad(*corners) -> np.ndarray:
    a, b, c, d = (np.asarray(p, float) for p in corners)
    return np.array([[a, b, c], [a, c, d]])


def _levels_by_cell(model: Model) -> np.ndarray:
    lat = rf.cell_lattice(model.mesh)
    span = (lat.origin + lat.size[:, None]).max(axis=0)
    levels = np.full(span, -1, np.int64)
    for e in range(model.mesh.n_elements):
        o, s = lat.origin[e], lat.size[e]
        levels[o[0]:o[0] + s, o[1]:o[1] + s, o[2]:o[2] + s] = model.mesh.level[e]
    return levels


def _balanced(levels: np.ndarray) -> bool:
    """No two cells that share a face or an edge lie in leaves more than one level apart."""
    for off in [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)
                if 1 <= abs(a) + abs(b) + abs(c) <= 2]:
        sl_a = tuple(slice(max(o, 0), n + min(o, 0)) for o, n in zip(off, levels.shape, strict=True))
        sl_b = tuple(slice(max(-o, 0), n + min(-o, 0)) for o, n in zip(off, levels.shape, strict=True))
        a, b = levels[sl_a], levels[sl_b]
        both = (a >= 0) & (b >= 0)
        if np.any(np.abs(a - b)[both] > 1):
            return False
    return True


@pytest.mark.parametrize("mirrored", [False, True])
def test_a_refined_octree_is_valid_balanced_and_carries_linear_fields_and_positions_exactly(mirrored):
    # a left-handed index-to-world map (mirrored) flips the element node order: the refinement follows it
    direction = np.diag([1.0, -1.0, 1.0]) if mirrored else np.eye(3)
    model = _octree(shape=(24, 24, 24), split=12, direction=direction)
    coarse = np.flatnonzero(model.mesh.level > 0)
    assert model.mesh.level.max() == 2 and coarse.size > 10
    asked = coarse[np.argsort(-model.mesh.level[coarse])[:5]]  # the five coarsest
    r = rf.refine(model, asked)
    new = r.model
    assert np.all(new.mesh.level[np.isin(r.element_parent, asked)] == 0)
    assert _balanced(_levels_by_cell(new))
    assert ct.check_topology(new, r.allowed_groups, ct.label_masses(model), rtol=1e-12) == []
    _assert_hands_on_what_a_fresh_look_finds(r)
    # the rest positions are the map from the lattice the old ones follow, at the new lattice points
    lattice = new.mesh.node_grid_index.astype(float)
    fit, *_ = np.linalg.lstsq(np.c_[model.mesh.node_grid_index, np.ones(model.mesh.n_nodes)], model.mesh.nodes,
                              rcond=None)
    old_error = np.abs(model.mesh.nodes - np.c_[model.mesh.node_grid_index, np.ones(model.mesh.n_nodes)] @ fit).max()
    assert np.abs(new.mesh.nodes - np.c_[lattice, np.ones(new.mesh.n_nodes)] @ fit).max() <= 2 * old_error + 1e-16
    # children take their parent's material, label and sub-domain; untouched elements keep their order
    for key in ("material", "label"):
        assert np.array_equal(getattr(new.mesh, key), getattr(model.mesh, key)[r.element_parent])
    assert np.array_equal(new.domains["subdomain"], model.domains["subdomain"][r.element_parent])
    assert np.all(np.diff(r.element_parent) >= 0)
    assert np.all(new.mesh.level[new.domains["boundary_elements"]] == 0)
    # a linear field: exactly the same field on the new nodes; kept nodes: their own values, bit for bit
    rng = np.random.default_rng(3)
    A, b = rng.normal(size=(3, 3)), rng.normal(size=3)
    u = model.mesh.nodes @ A.T + b
    assert np.abs(r.transfer @ u - (new.mesh.nodes @ A.T + b)).max() <= 1e-14
    kept = r.node_source >= 0
    w = rng.normal(size=(model.mesh.n_nodes, 3))
    assert np.array_equal((r.transfer @ w)[kept], w[r.node_source[kept]])
    assert np.all(np.isin(np.arange(model.mesh.n_nodes), r.node_source))  # no node of the old mesh is lost


def test_every_old_node_keeps_its_value_whichever_element_comes_first():
    """An old hanging node lies on a coarse element's face; where that element is refined and one of its children
    is the node's first element, the node is still the old one (a unit row, its own value), not its masters'
    mean: its first element is taken among the elements whose parents were kept whole. Three rounds of random
    coarse elements refined (before this, the second round of this seed lost an old hanging node)."""
    lab = np.ones((16, 8, 8), np.int32)
    lab[:, :, 5:] = 2
    om = octree_hex_mesh(lab - 1, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=2)
    model = Model(om.mesh, MATERIALS, constraints=om.constraints)
    rng = np.random.default_rng(0)
    for _ in range(3):
        coarse = np.flatnonzero(model.mesh.level > 0)
        r = rf.refine(model, rng.choice(coarse, size=min(3, coarse.size), replace=False))
        kept = r.node_source >= 0
        assert np.array_equal(np.sort(r.node_source[kept]), np.arange(model.mesh.n_nodes))  # each old node, once
        w = rng.normal(size=(model.mesh.n_nodes, 3))
        assert np.array_equal((r.transfer @ w)[kept], w[r.node_source[kept]])
        model = r.model


def test_a_field_that_meets_the_old_hanging_rows_meets_the_new_ones():
    model = _octree()
    c = model.constraints
    rng = np.random.default_rng(5)
    u = model.constraints.matrix(model.mesh.n_nodes) @ rng.normal(size=(model.mesh.n_nodes, 3))  # C u: conforming
    r = rf.refine(model, np.flatnonzero(model.mesh.level > 0)[::3])
    v = r.transfer @ u
    cn = r.model.constraints
    assert cn.count and c.count
    assert np.abs(cn.matrix(r.model.mesh.n_nodes) @ v - v).max() <= 1e-14 * np.abs(v).max()


def test_refining_everything_gives_the_uniform_grid_and_nothing_hangs():
    model = _octree(shape=(8, 8, 8), split=4)
    r = rf.refine(model, np.flatnonzero(model.mesh.level > 0))
    assert r.model.mesh.n_elements == 8 ** 3 and r.model.mesh.n_nodes == 9 ** 3
    assert r.model.constraints.count == 0 and np.all(r.model.mesh.level == 0)
    assert rf.refine(model, np.flatnonzero(model.mesh.level == 0)).model.mesh.n_elements == model.mesh.n_elements


def test_an_earlier_cut_survives_a_refinement_elsewhere_and_across_it():
    model = _octree()
    mass = ct.label_masses(model)
    # a horizontal cut through the level-0 layer either side of the interface (z = 7.5 voxels), over half of x
    found = ct.find_cut(model.mesh, _quad([0.09, -0.3, 0.3752], [0.1752, -0.3, 0.3752], [0.1752, 0.0, 0.3752],
                                          [0.09, 0.0, 0.3752]))
    cloning = ct.clone_nodes(model.mesh.hexes, model.mesh.n_nodes, found)
    cut = ct.cut_model(model, cloning)
    crack = ct.crack_faces_on_lattice(cut.mesh.hexes, cut.mesh.node_grid_index)
    assert found.n_cut > 0 and crack.shape[0] == 2 * found.n_cut
    assert np.array_equal(np.sort(crack, axis=0),
                          np.sort(ct.crack_faces(model.mesh.hexes, cut.mesh.hexes, cloning.node_parent), axis=0))
    pieces = _pieces(cut)
    for asked in (np.flatnonzero(cut.mesh.level > 0)[:4], np.flatnonzero(cut.mesh.level > 0)):
        r = rf.refine(cut, asked)
        new = r.model
        assert ct.check_topology(new, r.allowed_groups, mass) == []
        assert ct.crack_faces_on_lattice(new.mesh.hexes, new.mesh.node_grid_index).shape[0] == crack.shape[0]
        assert new.mesh.n_nodes - np.unique(new.mesh.node_grid_index, axis=0).shape[0] == cloning.n_clones
        assert _pieces(new) == pieces
        assert np.array_equal(rf.cut_face_cells(new.mesh).shape, rf.cut_face_cells(cut.mesh).shape)
        _assert_hands_on_what_a_fresh_look_finds(r)
        # a field with a jump across the crack (a random one on the cut mesh, conforming at hanging nodes)
        # carries over inside every element as its old element had it: each new element's nodal values are its
        # parent's trilinear field at its corners (a node took them from an element on its own side)
        rng = np.random.default_rng(11)
        u = cut.constraints.matrix(cut.mesh.n_nodes) @ rng.normal(size=(cut.mesh.n_nodes, 3))
        v = r.transfer @ u
        old, lat_new = rf.cell_lattice(cut.mesh), rf.cell_lattice(new.mesh)
        p = r.element_parent
        corners = lat_new.origin[:, None, :] + lat_new.pattern[None] * lat_new.size[:, None, None]  # (E', 8, 3)
        t = (corners - old.origin[p][:, None, :]) / old.size[p][:, None, None]
        w = np.prod(np.where(old.pattern[None, None] == 1, t[:, :, None, :], 1.0 - t[:, :, None, :]), axis=3)
        inside = np.einsum("eck,ekd->ecd", w, u[cut.mesh.hexes[p]])  # (E', 8, 3)
        assert np.abs(v[new.mesh.hexes] - inside).max() <= 1e-14 * np.abs(u).max()


def _assert_hands_on_what_a_fresh_look_finds(r: rf.Refinement) -> None:
    """The refined model's shared faces, coarse pairs and lattice, which a refinement hands on to the next sweep
    (made from its own leaves and the uncut faces), are those made anew from its mesh."""
    mesh = r.model.mesh
    fresh = ct.shared_faces(mesh.hexes)
    for name in ("elements", "corners", "nodes", "overshared"):
        assert np.array_equal(getattr(r.faces, name), getattr(fresh, name)), name
    assert np.array_equal(r.coarse_pairs, rf.coarse_neighbour_pairs(mesh))
    lattice = rf.cell_lattice(mesh)
    for name in ("unit", "origin", "size", "pattern"):
        assert np.array_equal(getattr(r.lattice, name), getattr(lattice, name)), name


def _pieces(model) -> int:
    from simulate.pieces import find_pieces

    return find_pieces(model.mesh, model.constraints).count


def test_a_bar_cut_through_its_coarse_interior_during_the_run_drops_its_free_end():
    # an octree bar (its interior at level 1) held at x-min, at rest; a plane through the middle crosses
    # coarse elements: they are refined at the cut, the cut goes through, and the free end falls freely
    from simulate.cut_stepper import CuttingStepper

    lab = np.full((16, 8, 8), 2, np.int32)
    om = octree_hex_mesh(lab - 2, lab, np.full(3, H), np.zeros(3), np.eye(3), max_level=1)
    model = Model(om.mesh, (Material("stiff", 2, 1e7, 0.3, 2000.0),), constraints=om.constraints)
    assert model.mesh.level.max() == 1
    g, dt, n = -9.81, 1e-3, 30
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, g)))
    settings = SolverSettings(analysis="dynamic", dt=dt, steps=n, tolerance=1e-10, precision="float64",
                              preconditioner="multigrid")
    x_cut = 0.0752  # between cell centres 7 and 8 (x = 0.07, 0.08), through level-1 elements of [6, 8) and [8, 10)
    plane = _quad([x_cut, -1, -1], [x_cut, 1, -1], [x_cut, 1, 1], [x_cut, -1, 1])
    assert ct.find_cut(model.mesh, plane).coarse_crossed.size > 0
    run = CuttingStepper(model, bc, settings, lambda t0, t1: plane if t0 == 0.0 else np.zeros((0, 3, 3)),
                         device="cpu")
    assert run.step().converged
    (event,) = run.events
    assert event.elements_refined > 0 and event.faces_cut == 8 * 8
    new = run.model
    assert ct.check_topology(new, run.allowed_groups, ct.label_masses(model)) == [] and _pieces(new) == 2
    c = ct.element_centres(new.mesh)
    free_nodes, held_nodes = np.unique(new.mesh.hexes[c[:, 0] > x_cut]), np.unique(new.mesh.hexes[c[:, 0] < x_cut])
    assert not np.intersect1d(free_nodes, held_nodes).size
    for _ in range(n - 1):
        assert run.step().converged
    u = run.simulation.displacement()
    mass = new.lumped_mass()
    com = (mass[free_nodes, None] * u[free_nodes]).sum(axis=0) / mass[free_nodes].sum()
    # backward Euler's free fall from rest (the cut at step 1): z_n = g dt^2 n (n + 1) / 2
    z_be = g * dt * dt * n * (n + 1) / 2
    assert abs(com[2] - z_be) <= 1e-3 * abs(z_be), (com, z_be)
    assert np.ptp(u[free_nodes], axis=0).max() <= 1e-6 * abs(z_be)  # it fell as a rigid body
    assert np.abs(u[held_nodes]).max() < 0.01 * abs(z_be)


def test_a_continued_run_refuses_a_transfer_that_does_not_fit():
    model = _octree(shape=(8, 8, 8), split=4)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    settings = SolverSettings(analysis="dynamic", dt=1e-3, steps=1, precision="float64")
    sim = Simulation(model, resolve(model.mesh, bc, model.lumped_mass()), settings, device="cpu")
    r = rf.refine(model, np.flatnonzero(model.mesh.level > 0))
    with pytest.raises(ValueError, match="transfer"):  # a node parent map of one node too few
        Simulation.continued_after_refinement(sim, r.model, resolve(r.model.mesh, bc, r.model.lumped_mass()), r,
                                              np.arange(r.model.mesh.n_nodes - 1))


def test_a_mesh_off_the_lattice_is_refused():
    model = _octree(shape=(8, 8, 8), split=4)
    import dataclasses

    grid = model.mesh.node_grid_index.copy()
    grid[model.mesh.hexes[0, 1]] += 1
    bad = dataclasses.replace(model, mesh=dataclasses.replace(model.mesh, node_grid_index=grid))
    with pytest.raises(rf.RefinementError, match="lattice"):
        rf.refine(bad, [0])


# ------------------------------------------------------------------------- below the voxel (refine_below_voxel)
def _voxel_bar(shape=(16, 4, 4)) -> Model:
    from simulate.voxel_mesh import voxel_hex_mesh

    lab = np.ones(shape, np.int32)
    lab[shape[0] // 2:] = 2
    return Model(voxel_hex_mesh(lab, np.full(3, H), np.zeros(3), np.eye(3), {1: 0, 2: 1}), MATERIALS)


def _cut_at_the_first_step(model: Model, plane: np.ndarray, held: str, steps: int):
    """A dynamic run (float64, multigrid) of ``model`` held at face ``held`` under gravity, ``plane`` swept at
    its first step, after ``steps`` steps (each converged)."""
    from simulate.cut_stepper import CuttingStepper

    bc = BoundaryConditions(constraints=(Constraint(Selection(face=held)),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="dynamic", dt=1e-3, steps=steps, tolerance=1e-10, precision="float64",
                              preconditioner="multigrid")
    run = CuttingStepper(model, bc, settings, lambda t0, t1: plane if t0 == 0.0 else np.zeros((0, 3, 3)),
                         device="cpu")
    for _ in range(steps):
        assert run.step().converged
    return run


@pytest.mark.parametrize("k", [1, 3])
def test_a_subdivided_model_is_the_same_body_and_solves_the_same(k):
    # levels + k over a reference element 2**-k the edge: K = 2**level K_ref (K_ref linear in the edge) and the
    # masses are the same to rounding, a face band of `within` voxels selects the same nodes, and a static solve
    # gives the same displacement
    model = _octree(shape=(8, 8, 8), split=4, max_level=2)
    fine = rf.subdivided(model, k)
    assert np.array_equal(fine.mesh.level, model.mesh.level + k) and fine.mesh.voxel_level == k
    assert np.array_equal(fine.mesh.node_grid_index, model.mesh.node_grid_index * 2**k)
    assert np.allclose(fine.lumped_mass(), model.lumped_mass(), rtol=1e-14, atol=0)
    stiffness = model.reference_stiffness()[:, None] * model.mesh.scale[None, :, None, None, None, None]
    fine_stiffness = fine.reference_stiffness()[:, None] * fine.mesh.scale[None, :, None, None, None, None]
    assert np.allclose(fine_stiffness, stiffness, rtol=0, atol=1e-14 * np.abs(stiffness).max())
    band = Selection(face="xmax", within=1.5)
    picked = band.node_mask(model.mesh)
    assert np.array_equal(band.node_mask(fine.mesh), picked) and picked.sum() > 81  # more than the face's nodes
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    settings = SolverSettings(analysis="static", steps=1, tolerance=1e-12, precision="float64",
                              preconditioner="multigrid")
    u = []
    for m in (model, fine):
        sim = Simulation(m, resolve(m.mesh, bc, m.lumped_mass()), settings, device="cpu")
        assert sim.step().converged
        u.append(sim.displacement())
    assert np.abs(u[1] - u[0]).max() <= 1e-9 * np.abs(u[0]).max()


@pytest.mark.parametrize("k", [0, 1, 2])
def test_a_cut_below_the_voxel_lies_within_half_its_finest_edge_of_the_blade(k):
    # a voxel bar (16 x 4 x 4, held at x-min) cut through by a plane 0.8 mm past a voxel centre: the crack is
    # the plane of element faces nearest the blade on the lattice 2**-k a voxel, so within half its edge
    # (4.2 / 0.8 / 0.8 mm off for k = 0 / 1 / 2), the whole section cut, each node of it cloned once
    model = _voxel_bar()
    fine = rf.subdivided(model, k)
    x_blade = 6 * H + 0.0008  # voxel centres at i * H, faces halfway
    plane = _quad([x_blade, -1, -1], [x_blade, 1, -1], [x_blade, 1, 1], [x_blade, -1, 1])
    run = _cut_at_the_first_step(fine, plane, "xmin", 3)
    (event,) = run.events
    n = 4 * 2**k  # elements across the section
    assert event.faces_cut == n * n and event.nodes_cloned == (n + 1) ** 2
    assert (event.elements_refined > 0) == (k > 0)
    x_faces = ct.element_centres(run.model.mesh)[run.cut_faces].mean(axis=1)[:, 0]
    h = H / 2**k
    nearest = -H / 2 + h * np.rint((x_blade + H / 2) / h)  # the lattice's face planes lie at -H/2 + j h
    assert np.ptp(x_faces) < 1e-12 and abs(x_faces[0] - nearest) < 1e-12 and abs(nearest - x_blade) <= h / 2
    assert ct.check_topology(run.model, run.allowed_groups, ct.label_masses(model)) == [] and _pieces(run.model) == 2


def test_subdividing_refuses_levels_it_does_not_make():
    model = _voxel_bar()
    for bad in (-1, rf.MAX_BELOW_VOXEL + 1, 1.5, True):
        with pytest.raises(ValueError, match="levels below the voxel"):
            rf.subdivided(model, bad)
    assert rf.subdivided(model, 0) is model


def test_elements_in_cells_are_those_covering_a_marked_cell():
    model = _octree(shape=(8, 8, 8), split=4, max_level=2)
    lat = rf.cell_lattice(model.mesh)
    cells = np.zeros((10, 10, 10), bool)  # larger than the mesh: the cells outside are ignored
    cells[3, 3, 3] = cells[9, 9, 9] = True
    hit = rf.elements_in_cells(model.mesh, cells)
    inside = np.all((lat.origin <= 3) & (3 < lat.origin + lat.size[:, None]), axis=1)
    assert np.array_equal(hit, np.flatnonzero(inside)) and hit.size == 1


def test_the_copies_of_a_hanging_node_a_partial_cut_separates_stay_on_their_coarse_face():
    # a cut into the upper half of a two-material octree, through its coarse interior: the crack's front meets
    # the faces of coarse elements, and the nodes hanging on them are cloned. Both copies are glued to the same
    # coarse face, so each takes its original's constraint row; the validator says so, and the displacement
    # keeps every copy on its face. Without those rows the validator names the free copies.
    import dataclasses

    from simulate.model import Constraints

    model = _octree((16, 16, 16), split=8, max_level=2)
    lo, hi = model.mesh.nodes.min(axis=0), model.mesh.nodes.max(axis=0)
    x, y, z = lo[0] + 7.52 * H, 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])
    plane = _quad([x, lo[1] - 1, z], [x, y, z], [x, y, hi[2] + 1], [x, lo[1] - 1, hi[2] + 1])
    run = _cut_at_the_first_step(model, plane, "zmin", 2)
    cut = run.model
    c = cut.constraints
    _, point, copies = np.unique(cut.mesh.node_grid_index, axis=0, return_inverse=True, return_counts=True)
    point = point.reshape(-1)
    hanging_copies = np.flatnonzero((copies[point] > 1) & np.isin(np.arange(cut.mesh.n_nodes), c.node))
    assert run.events[0].elements_refined > 0 and hanging_copies.size > 0
    last = np.array([np.flatnonzero(point == point[i]).max() for i in hanging_copies])  # one copy of each
    assert run.check() == []
    u = run.simulation.displacement()
    assert np.abs(c.matrix(cut.mesh.n_nodes) @ u - u).max() <= 1e-12 * np.abs(u).max()
    keep = ~np.isin(c.node, last)
    counts = np.diff(c.row_ptr)
    rows = np.repeat(keep, counts)
    stripped = Constraints(c.node[keep], np.concatenate([[0], np.cumsum(counts[keep])]).astype(np.int32),
                           c.master[rows], c.weight[rows])
    problems = ct.check_topology(dataclasses.replace(cut, constraints=stripped), run.allowed_groups)
    assert any("hanging and free copies" in p for p in problems), problems


def test_coarse_neighbour_pairs_are_the_face_adjacent_pairs_with_a_coarse_member():
    """Brute force over the octree's elements as lattice boxes: two elements are face-adjacent when their boxes
    touch over a face of positive area."""
    model = _octree()
    lat = rf.cell_lattice(model.mesh)
    lo, hi = lat.origin, lat.origin + lat.size[:, None]
    coarse = model.mesh.level > 0
    overlap = np.minimum(hi[:, None], hi[None]) - np.maximum(lo[:, None], lo[None])  # (E, E, 3)
    touch = (hi[:, None] == lo[None]) | (hi[None] == lo[:, None])
    adjacent = np.zeros(overlap.shape[:2], bool)
    for k in range(3):
        others = [i for i in range(3) if i != k]
        adjacent |= touch[..., k] & np.all(overlap[..., others] > 0, axis=-1)
    a, b = np.nonzero(np.triu(adjacent & (coarse[:, None] | coarse[None]), 1))
    pairs = rf.coarse_neighbour_pairs(model.mesh)
    assert coarse.any() and a.size > 0
    assert np.array_equal(pairs, np.stack([a, b], axis=1))  # each pair once, ascending, in lexicographic order


@pytest.mark.parametrize("mirrored", [False, True])
def test_the_faces_found_on_the_lattice_are_the_shared_faces_entry_for_entry(mirrored):
    """A conforming octree's shared faces from its cells' owners (what a refinement uses for the uncut refined
    mesh) are cutting.shared_faces of its hexes: same pairs, corners and nodes, in the same order. Checked on an
    octree with three levels, on either node order, and on it refined (elements of all sizes side by side)."""
    direction = np.diag([1.0, -1.0, 1.0]) if mirrored else np.eye(3)
    model = _octree(shape=(20, 12, 16), split=10, max_level=3, direction=direction)
    refined = rf.refine(model, np.flatnonzero(model.mesh.level > 0)[::7]).model
    for mesh in (model.mesh, refined.mesh):
        lattice = rf.cell_lattice(mesh)
        found = rf._faces_on_lattice(mesh.hexes, lattice, rf._cell_owner(lattice, np.asarray(mesh.level)))
        fresh = ct.shared_faces(mesh.hexes)
        assert fresh.elements.shape[0] > 3 * mesh.n_elements // 2
        for name in ("elements", "corners", "nodes", "overshared"):
            got, want = getattr(found, name), getattr(fresh, name)
            assert got.dtype == want.dtype and np.array_equal(got, want), name
