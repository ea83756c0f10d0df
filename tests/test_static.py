"""Static solves: constant-strain patch test, agreement with scikit-fem, and convergence to beam theory."""

import numpy as np
import pytest

from conftest import block_model, constant_strain_stress, random_rotation, test_devices
from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, prescribed_on_hull, resolve
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.stress import element_stress

STATIC64 = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-13,
                          max_iterations=5000, precision="float64")


@pytest.mark.parametrize("device", test_devices())
def test_constant_strain_patch_test_exact(device, rng):
    # anisotropic voxels on a rotated grid; every boundary node gets the linear field u = A x + c
    Q = random_rotation(rng)
    model = block_model(shape=(4, 3, 3), spacing=(0.01, 0.007, 0.013), direction=Q, origin=(0.1, -0.2, 0.05))
    A = rng.normal(scale=1e-3, size=(3, 3))
    c = rng.normal(scale=1e-4, size=3)
    exact = model.mesh.nodes @ A.T + c
    bc = prescribed_on_hull(model.mesh, exact)
    held = (bc.free_mask == 0).all(axis=1)
    assert 0 < held.sum() < model.mesh.n_nodes  # the patch has interior nodes
    sim = Simulation(model, bc, STATIC64, device=device)
    sim.step()
    u = sim.displacement()
    assert np.max(np.abs(u - exact)) <= 1e-10 * np.max(np.abs(exact))
    sigma = element_stress(model, u, corotational=False)
    want = constant_strain_stress(A)
    assert np.max(np.abs(sigma - want)) <= 1e-9 * np.max(np.abs(want))


def _cantilever(n_len, n_cross, L=0.2, h=0.04, E=1e9, nu=0.3, traction=-1e4):
    model = block_model(shape=(n_len, n_cross, n_cross), spacing=(L / n_len, h / n_cross, h / n_cross), E=E, nu=nu)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, traction)),))
    return model, resolve(model.mesh, bc, model.lumped_mass())


def _skfem_solution(model, rb):
    import meshio
    from skfem import Basis, ElementHex1, ElementVector, asm, condense, solve
    from skfem.io.meshio import from_meshio
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    m = model.mesh
    sk = from_meshio(meshio.Mesh(m.nodes, [("hexahedron", m.hexes.astype(np.int64))]))
    assert np.allclose(sk.p.T, m.nodes)  # same node numbering
    basis = Basis(sk, ElementVector(ElementHex1()))
    mat = model.materials[0]
    K = asm(linear_elasticity(*lame_parameters(mat.E, mat.nu)), basis)
    nd = basis.nodal_dofs  # (3, N): dof of component d at node i
    F = np.zeros(basis.N)
    f = rb.forces_at(1.0)
    for d in range(3):
        F[nd[d]] = f[:, d]
    fixed = np.where(rb.free_mask[:, 0] == 0.0)[0]
    x = solve(*condense(K, F, D=nd[:, fixed].ravel()))
    return np.stack([x[nd[d]] for d in range(3)], axis=1)


def test_static_cantilever_matches_scikit_fem():
    model, rb = _cantilever(10, 2)
    sim = Simulation(model, rb, STATIC64, device="cpu")
    sim.step()
    u = sim.displacement()
    ref = _skfem_solution(model, rb)
    assert np.linalg.norm(u - ref) <= 1e-6 * np.linalg.norm(ref)


def test_tip_deflection_converges_to_timoshenko_beam():
    """Tip deflection under an end shear P on a clamped 0.2 x 0.04 x 0.04 m beam (L/h = 5).

    Timoshenko: d = P L^3 / (3 E I) + P L / (k G A), k = 5/6. Full-integration trilinear hexes lock in
    bending, so the deflection grows under refinement towards its limit at a rate approaching h^2.
    Measured (float64, `pytest tests/test_static.py`): 0.636, 0.856, 0.947, 0.975 of Timoshenko at
    1, 2, 4, 8 elements through the depth; successive-difference rates 1.27, 1.69; the Richardson
    limit is 0.988. The 3-D clamp restrains the section's Poisson contraction and warping, which
    beam theory ignores, so the 3-D limit sits ~1% below it: the tolerance is 2%.
    """
    L, h, E, nu, t = 0.2, 0.04, 1e9, 0.3, -1e4
    P = t * h * h
    I = h**4 / 12.0
    G = E / (2 * (1 + nu))
    timoshenko = P * L**3 / (3 * E * I) + P * L / (5.0 / 6.0 * G * h * h)
    tips = []
    for n in (1, 2, 4, 8):
        model, rb = _cantilever(5 * n, n, L, h, E, nu, t)
        sim = Simulation(model, rb, STATIC64, device="cpu")
        sim.step()
        u = sim.displacement()
        tip = np.isclose(model.mesh.nodes[:, 0], model.mesh.nodes[:, 0].max())
        tips.append(u[tip, 2].mean())
    ratios = np.array(tips) / timoshenko
    steps = np.diff(ratios)
    assert np.all(steps > 0)  # monotone towards the limit
    rates = np.log2(steps[:-1] / steps[1:])
    assert rates[-1] > 1.5 and rates[-1] > rates[0]  # entering the second-order regime
    limit = ratios[-1] + steps[-1] / (2 ** rates[-1] - 1)
    assert abs(limit - 1.0) < 0.02
    assert abs(ratios[-1] - 1.0) < 0.05
