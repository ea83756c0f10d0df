"""Hybrid FEM/EFG coupling (simulate.hybrid): the interface CG over domain-parallel solves, with the
material-aware EFG overlap as its preconditioner, tends to the monolithic solution and reproduces a
linear field across the overlap."""

import numpy as np
import pytest

from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, prescribed_on_hull, resolve
from simulate.model import Material, Model
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.voxel_mesh import voxel_hex_mesh

BASE = dict(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-12, max_iterations=20000,
            precision="float64")


def _bar(contrast: float, shape=(9, 3, 3)):
    labels = np.ones(shape, np.int32)
    labels[shape[0] // 3: 2 * shape[0] // 3] = 2  # soft | stiff | soft: three sub-domains, two interfaces
    mats = (Material("soft", 1, 1e6, 0.3, 1000.0), Material("stiff", 2, 1e6 * contrast, 0.3, 1000.0))
    return Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1}), mats)


def test_patch_test_across_the_overlap(rng):
    model = _bar(contrast=30.0)
    A = rng.normal(scale=1e-3, size=(3, 3))
    exact = model.mesh.nodes @ A.T
    bc = prescribed_on_hull(model.mesh, exact)
    # heterogeneous: a linear field is an equilibrium only where the material is uniform, so use one E
    model = Model(model.mesh, (Material("a", 1, 1e6, 0.3, 1000.0), Material("b", 2, 1e6, 0.3, 1000.0)))
    sim = Simulation(model, bc, SolverSettings(**BASE, coupling="hybrid", coupling_iterations=200,
                                               coupling_tolerance=1e-13), device="cpu")
    assert sim.coupling is not None and sim.overlap.interface.sum() > 0
    sim.step()
    assert np.max(np.abs(sim.displacement() - exact)) <= 1e-10 * np.max(np.abs(exact))


@pytest.mark.parametrize("contrast", [1.0, 30.0])
def test_hybrid_tends_to_the_monolithic_solution(contrast):
    model = _bar(contrast)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -1e3)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    ref = Simulation(model, rb, SolverSettings(**BASE), device="cpu")
    ref.step()
    u_ref = ref.displacement()
    errors = []
    for iterations in (2, 8, 60):
        sim = Simulation(model, rb, SolverSettings(**BASE, coupling="hybrid", coupling_iterations=iterations,
                                                   coupling_tolerance=1e-12), device="cpu")
        sim.step()
        errors.append(np.linalg.norm(sim.displacement() - u_ref) / np.linalg.norm(u_ref))
    assert errors[-1] < 1e-8, errors  # converged: the monolithic solution
    assert errors[1] < errors[0], errors


def test_a_homogeneous_scene_builds_no_meshless_layer():
    labels = np.ones((6, 3, 3), np.int32)
    model = Model(voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0}),
                  (Material("a", 1, 1e6, 0.3, 1000.0),))
    bc = resolve(model.mesh, BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),)),
                 model.lumped_mass())
    sim = Simulation(model, bc, SolverSettings(**BASE, coupling="hybrid"), device="cpu")
    assert sim.coupling is None and not hasattr(sim, "overlap")
