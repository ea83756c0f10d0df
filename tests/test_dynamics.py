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
