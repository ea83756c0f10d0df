"""Implicit dynamics: energy never grows in damped free vibration, stays bounded undamped; gravity sag."""

import numpy as np
import pytest

from conftest import block_model
from simulate.boundary import BoundaryConditions, Constraint, Gravity, Selection, resolve
from simulate.settings import SolverSettings
from simulate.simulation import Simulation


def _free_vibration(alpha, beta, corotational, v0=0.5, steps=60, dt=2e-3):
    model = block_model(shape=(8, 2, 2), E=1e6, density=1000.0)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    s = SolverSettings(analysis="dynamic", corotational=corotational, dt=dt, steps=steps, rayleigh_alpha=alpha,
                       rayleigh_beta=beta, tolerance=1e-12, max_iterations=2000, precision="float64")
    sim = Simulation(model, rb, s, device="cpu")
    X = model.mesh.nodes
    L = X[:, 0].max() - X[:, 0].min()
    v = np.zeros_like(X)
    v[:, 2] = v0 * ((X[:, 0] - X[:, 0].min()) / L) ** 2  # first-bending-like shape, zero at the clamp
    sim.set_state(v=v * rb.free_mask)
    e0 = 0.5 * np.sum(model.lumped_mass()[:, None] * (v * rb.free_mask) ** 2)
    energy = [e0]
    for _ in range(steps):
        st = sim.step()
        assert np.isfinite(st.kinetic_energy) and np.isfinite(st.elastic_energy)
        energy.append(st.kinetic_energy + st.elastic_energy)
    return np.array(energy), sim


@pytest.mark.parametrize("corotational", [False, True])
def test_damped_free_vibration_energy_never_increases(corotational):
    energy, sim = _free_vibration(alpha=2.0, beta=1e-3, corotational=corotational)
    growth = np.diff(energy)
    assert np.all(growth <= 1e-10 * energy[0]), f"max growth {growth.max() / energy[0]:.2e} of E0"
    assert energy[-1] < 0.5 * energy[0]  # damping takes energy out


@pytest.mark.parametrize("corotational", [False, True])
def test_undamped_free_vibration_energy_bounded(corotational):
    energy, sim = _free_vibration(alpha=0.0, beta=0.0, corotational=corotational, steps=120)
    assert energy.max() <= energy[0] * (1.0 + 1e-9)
    assert energy[-1] > 0.0 and np.abs(sim.displacement()).max() > 0.0
    # backward Euler damps each mode by 1/(1 + (omega dt)^2) in energy per step: never a gain


def test_gravity_sag_matches_static_solution():
    # a heavily damped dynamic run under constant gravity settles on the static (linear) solution
    model = block_model(shape=(6, 2, 2), E=2e5, density=1000.0)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),), gravity=Gravity((0.0, 0.0, -9.81)))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    static = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-12,
                            max_iterations=2000, precision="float64")
    s_sim = Simulation(model, rb, static, device="cpu")
    s_sim.step()
    dyn = SolverSettings(analysis="dynamic", corotational=False, dt=0.05, steps=200, rayleigh_alpha=20.0,
                         tolerance=1e-12, max_iterations=2000, precision="float64")
    d_sim = Simulation(model, rb, dyn, device="cpu")
    for _ in range(200):
        st = d_sim.step()
    ref = s_sim.displacement()
    assert np.linalg.norm(d_sim.displacement() - ref) <= 1e-6 * np.linalg.norm(ref)
    assert st.kinetic_energy < 1e-12 * st.elastic_energy + 1e-30
    # at rest, external work = 2 x elastic energy (linear, load applied suddenly, dissipated the rest)
    assert np.isclose(st.external_work, 2.0 * st.elastic_energy, rtol=1e-6)


def test_hard_case_large_rotation_and_contrast_1e4_stays_stable():
    """Two beams with stiffness contrast 1e4 under an end load that swings the tip past 45 degrees."""
    from simulate.boundary import Traction
    from simulate.model import Material, Model
    from simulate.voxel_mesh import voxel_hex_mesh

    labels = np.ones((12, 2, 2), np.int32)
    labels[6:] = 2
    mesh = voxel_hex_mesh(labels, np.full(3, 0.01), np.zeros(3), np.eye(3), {1: 0, 2: 1})
    model = Model(mesh, (Material("stiff", 1, 1e7, 0.3, 1000.0), Material("soft", 2, 1e3, 0.3, 1000.0)))
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -200.0)),))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    s = SolverSettings(analysis="dynamic", corotational=True, dt=0.02, steps=40, rayleigh_alpha=2.0,
                       rayleigh_beta=1e-3, tolerance=1e-6, max_iterations=3000, precision="float32")
    sim = Simulation(model, rb, s, device="cpu")
    for _ in range(40):
        st = sim.step()
        assert np.isfinite(st.kinetic_energy + st.elastic_energy)
        assert st.cg_iterations < 3000 and st.residual <= 1e-6  # every solve converged
    u = sim.displacement()
    x = model.mesh.nodes + u
    tip = np.isclose(model.mesh.nodes[:, 0], model.mesh.nodes[:, 0].max())
    mid = model.mesh.node_grid_index[:, 0] == 6  # the material interface
    chord = x[tip].mean(0) - x[mid].mean(0)
    angle = np.degrees(np.arctan2(-chord[2], chord[0]))
    assert angle > 45.0  # the soft half swings down (measured 82.7 degrees): no blow-up
    R = sim.rotations()
    assert np.allclose(np.einsum("eji,ejk->eik", R, R), np.eye(3), atol=1e-4)
