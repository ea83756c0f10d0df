"""Tractions act on the body's outer surface only (simulate.boundary.outer_surface): not on an octree's inner
coarse-fine faces (a coarse face on four fine ones belongs to one element each, as the surface's faces do), and
not on the walls of a cut. The surface is a closed, outward one; a cut keeps it, so the resolve after a cut
takes it from the one before."""

from __future__ import annotations

import numpy as np
import pytest

from simulate.boundary import (BoundaryConditions, Constraint, Selection, Traction, boundary_faces, outer_surface,
                               resolve)
from simulate.model import Material, Model
from simulate.octree import octree_hex_mesh
from simulate.voxel_mesh import voxel_hex_mesh

H = 0.01
MATERIALS = (Material("soft", 1, 1e5, 0.4, 1000.0), Material("stiff", 2, 1e8, 0.3, 1500.0))


def _octree(n: int = 16) -> Model:
    """An n^3 block, two materials in halves along z, leaves up to 4 voxels: fine at the interface, coarse away."""
    labels = np.ones((n, n, n), np.int32)
    labels[:, :, n // 2:] = 2
    om = octree_hex_mesh(labels - 1, labels, np.full(3, H), np.zeros(3), np.eye(3), max_level=3)
    return Model(om.mesh, MATERIALS, constraints=om.constraints)


def _block(n: int = 8) -> Model:
    labels = np.ones((n, n, n), np.int32)
    labels[:, :, ::3] = 2
    return Model(voxel_hex_mesh(labels, np.full(3, H), np.zeros(3), np.eye(3), {1: 0, 2: 1}), MATERIALS)


def _vector_areas(x: np.ndarray) -> np.ndarray:
    return 0.5 * np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 1])  # planar quads


def test_an_octree_has_inner_faces_of_one_element_that_the_outer_surface_leaves_out():
    """The block's outer surface is its six sides: area 6 (nH)^2, vector areas summing to zero, and the divergence
    theorem gives the volume. The faces of one element alone include the coarse-fine interfaces (more area)."""
    model = _octree()
    mesh = model.mesh
    assert np.unique(mesh.level).size > 1, "the octree should mix levels"
    side = 16 * H
    everything = mesh.nodes[boundary_faces(mesh.hexes)]
    assert np.linalg.norm(_vector_areas(everything), axis=1).sum() > 6 * side ** 2 * 1.1  # interfaces among them
    surface = outer_surface(mesh)
    x = mesh.nodes[surface.nodes(mesh.hexes)]
    a = _vector_areas(x)
    assert np.linalg.norm(a, axis=1).sum() == pytest.approx(6 * side ** 2, rel=1e-12)
    assert np.allclose(a.sum(axis=0), 0.0, atol=1e-15)
    assert np.sum(np.einsum("fi,fi->f", x.mean(axis=1), a)) / 3.0 == pytest.approx(side ** 3, rel=1e-12)


def test_a_voxel_mesh_outer_surface_is_every_face_of_one_element():
    mesh = _block().mesh
    surface = outer_surface(mesh)
    assert np.array_equal(surface.nodes(mesh.hexes), boundary_faces(mesh.hexes))


def test_a_traction_box_reaching_into_an_octree_loads_only_the_surface_in_it():
    """A box over the top half: the top face and the four sides' upper halves, side^2 (1 + 4 / 2) in all."""
    model = _octree()
    mesh = model.mesh
    lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
    mid = 0.5 * (lo[2] + hi[2])
    bc = BoundaryConditions(tractions=(Traction(Selection(box=((-1, -1, mid), (1, 1, 1))), (0.0, 0.0, -1e3)),))
    loaded = resolve(mesh, bc, model.lumped_mass())
    side = hi[0] - lo[0]
    assert loaded.force_patterns.totals()[0, 2] == pytest.approx(-1e3 * side ** 2 * (1 + 4 * 0.5), rel=1e-12)


def _cut_from_the_top(model: Model, bc: BoundaryConditions):
    """A CuttingStepper that cuts a vertical plane between two voxel columns, from the top down to mid-height."""
    import warp as wp

    from simulate.cut_stepper import CuttingStepper
    from simulate.settings import SolverSettings

    wp.config.quiet = True
    lo, hi = model.mesh.nodes.min(axis=0), model.mesh.nodes.max(axis=0)
    x0 = 0.5 * (lo[0] + hi[0])
    z0, z1 = 0.5 * (lo[2] + hi[2]), hi[2] + H
    y0, y1 = lo[1] + 1.5 * H, hi[1] - 1.5 * H
    a, b, c, d = [x0, y0, z0], [x0, y1, z0], [x0, y1, z1], [x0, y0, z1]
    blade = np.array([[a, b, c], [a, c, d]], np.float64)
    run = CuttingStepper(model, bc, SolverSettings(analysis="dynamic", dt=1e-3, steps=2), lambda t0, t1: blade,
                         device="cpu")
    before = run.simulation.boundary
    event = run.cut(0.0, 1e-3)
    assert event is not None and event.nodes_cloned > 0
    return run, before


@pytest.mark.parametrize("body", ["block", "octree"])
def test_a_cut_inside_a_traction_box_puts_no_load_on_its_walls(body):
    """The press over the top half loads the same outer surface after the cut as before (its total force is
    unchanged, where the walls inside the box would add their area), and the surface kept through the cut is the
    one found on the cut mesh. On the octree the blade crosses coarse elements, which the cut refines first."""
    model = _block() if body == "block" else _octree()
    lo = model.mesh.nodes.min(axis=0)
    hi = model.mesh.nodes.max(axis=0)
    mid = 0.5 * (lo[2] + hi[2]) - 0.25 * H
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(box=((-1, -1, mid), (1, 1, 1))), (0.0, 0.0, -1e3)),))
    run, before = _cut_from_the_top(model, bc)
    after = run.simulation.boundary
    total = before.force_patterns.totals()[0]
    assert after.force_patterns.totals()[0] == pytest.approx(total, rel=1e-12, abs=1e-12)
    mesh = run.model.mesh
    fresh = outer_surface(mesh)
    kept = after.surface
    key = lambda s: np.unique(6 * s.element + s.side)  # noqa: E731
    assert np.array_equal(key(kept), key(fresh))
    walls = boundary_faces(mesh.hexes).shape[0] - len(fresh.element)
    assert walls > 0  # the cut opened faces in the box, and none of them is loaded
    assert np.allclose(resolve(mesh, bc, run.model.lumped_mass()).force_patterns.dense(), after.force_patterns.dense(),
                       rtol=0, atol=1e-12)
