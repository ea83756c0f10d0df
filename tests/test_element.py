"""The locking-free mean-dilatation element (``mesh.element: hex8-bbar``, simulate.hex8.mean_dilatation_bbar).

Patch test, rigid-body null space and co-rotational invariance, spectrum at nu = 0.499, the one volumetric
constraint per element that makes it locking-free, the centre stress, model.h5, and the nu = 0.499
cantilever against a converged reference (benchmarks/RESULTS.md, locking-free element).
"""

import dataclasses

import numpy as np
import pytest

from conftest import block_model, constant_strain_stress, random_rotation
from simulate import corotation, hex8
from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, prescribed_on_hull, resolve
from simulate.model import read_model, write_model
from simulate.settings import SolverSettings
from simulate.simulation import Simulation
from simulate.stress import element_stress

STATIC64 = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-13,
                          max_iterations=5000, precision="float64")

#: Converged tip deflection [m] (load-weighted mean u_z of the loaded face = compliance / load) of the
#: 0.2 x 0.04 x 0.04 m cantilever, E = 1e9 Pa, clamped at xmin, end shear traction -1e4 Pa, per nu.
#: Derived by `python -m benchmarks.bench_locking --reference` (NumPy assembly, scipy sparse direct solves,
#: 2026-12-16): incompatible-mode hexes (Wilson/Taylor, condensed) on 40x4x4, 80x8x8, 120x12x12, 160x16x16,
#: which converge monotonically from below; Richardson extrapolation d_inf + C h^p through the three finest
#: meshes, p fitted (1.1-1.4: the clamped edges are singular). Cross-checked by the coarsest three meshes and
#: by B-bar on the same meshes fitted as d_inf + a h^2 + b h^p: they agree to 0.7e-4 / 1.1e-4 / 2.3e-4 /
#: 6.2e-4 relative at nu 0.3 / 0.45 / 0.49 / 0.499 (benchmarks/RESULTS.md, locking-free element).
REFERENCE = {0.3: -2.03526e-04, 0.45: -2.00568e-04, 0.49: -1.99393e-04, 0.499: -1.99044e-04}


def _affine_hex(rng) -> np.ndarray:
    """A random parallelepiped (sheared, anisotropic, rotated): an affine image of the reference cube."""
    A = random_rotation(rng) @ np.diag([0.01, 0.007, 0.013]) @ np.array([[1.0, 0.3, -0.2], [0.0, 1.0, 0.25],
                                                                          [0.0, 0.0, 1.0]])
    return 0.5 * hex8.HEX_CORNERS @ A.T + rng.normal(size=3)


def _rigid_modes(X: np.ndarray) -> np.ndarray:
    """(6, 24) translations and infinitesimal rotations w x X about the centroid."""
    c = X - X.mean(axis=0)
    modes = [np.tile(e, (8, 1)) for e in np.eye(3)] + [np.cross(e, c) for e in np.eye(3)]
    return np.stack([m.ravel() for m in modes])


def test_unknown_element_is_refused_and_names_agree():
    from pipeline.scene import ELEMENTS

    assert ELEMENTS == hex8.ELEMENTS
    with pytest.raises(ValueError, match="hex8-bbar"):
        hex8.element_stiffness(hex8.HEX_CORNERS, 1e6, 0.3, "hex20")


def test_plain_hex8_is_bit_identical_to_full_integration(rng):
    X = _affine_hex(rng)
    pts, wts = hex8.gauss_2x2x2()
    G, detJ = hex8.physical_gradients(X, pts)
    B = hex8.strain_displacement(G)
    full = np.einsum("q,qji,jk,qkl->il", wts * detJ, B, hex8.isotropic_elasticity(1e6, 0.45), B)
    assert np.array_equal(hex8.element_stiffness(X, 1e6, 0.45), full)
    assert np.array_equal(hex8.element_stiffness(X, 1e6, 0.45, "hex8"), full)
    model = block_model(shape=(2, 1, 1), nu=0.45)
    assert model.element == "hex8"
    assert np.array_equal(model.reference_stiffness()[0],
                          hex8.stiffness_blocks(hex8.element_stiffness(model.mesh.reference_hex, 1e6, 0.45)))
    bbar = dataclasses.replace(model, element="hex8-bbar").reference_stiffness()[0]
    assert not np.allclose(bbar, model.reference_stiffness()[0])


@pytest.mark.parametrize("nu", [0.3, 0.499])
def test_bbar_constant_strain_patch_test_exact(rng, nu):
    # anisotropic voxels on a rotated grid; every boundary node gets the linear field u = A x + c
    Q = random_rotation(rng)
    model = block_model(shape=(4, 3, 3), spacing=(0.01, 0.007, 0.013), direction=Q, origin=(0.1, -0.2, 0.05), nu=nu)
    model = dataclasses.replace(model, element="hex8-bbar")
    A = rng.normal(scale=1e-3, size=(3, 3))
    c = rng.normal(scale=1e-4, size=3)
    exact = model.mesh.nodes @ A.T + c
    bc = prescribed_on_hull(model.mesh, exact)
    held = (bc.free_mask == 0).all(axis=1)
    assert 0 < held.sum() < model.mesh.n_nodes  # the patch has interior nodes
    sim = Simulation(model, bc, STATIC64, device="cpu")
    stats = sim.step()
    assert stats.converged
    u = sim.displacement()
    assert np.max(np.abs(u - exact)) <= 1e-10 * np.max(np.abs(exact))
    sigma = element_stress(model, u, corotational=False)
    want = constant_strain_stress(A, nu=nu)
    assert np.max(np.abs(sigma - want)) <= 1e-9 * np.max(np.abs(want))


def test_bbar_uniform_strain_energy_matches_continuum(rng):
    X = _affine_hex(rng)
    E, nu = 3e6, 0.49
    A = rng.normal(scale=1e-3, size=(3, 3))
    u = (X @ A.T).ravel()
    K = hex8.element_stiffness(X, E, nu, "hex8-bbar")
    eps = 0.5 * (A + A.T)
    voigt = np.array([eps[0, 0], eps[1, 1], eps[2, 2], 2 * eps[0, 1], 2 * eps[1, 2], 2 * eps[2, 0]])
    C = hex8.isotropic_elasticity(E, nu)
    assert np.isclose(0.5 * u @ K @ u, 0.5 * voigt @ C @ voigt * hex8.element_volume(X), rtol=1e-12)


@pytest.mark.parametrize("element", hex8.ELEMENTS)
def test_symmetric_semidefinite_with_exactly_six_rigid_zero_modes_at_nu_0499(rng, element):
    X = _affine_hex(rng)
    K = hex8.element_stiffness(X, 1e6, 0.499, element)
    assert np.allclose(K, K.T, rtol=0, atol=1e-13 * np.abs(K).max())
    w = np.linalg.eigvalsh(0.5 * (K + K.T))
    zero = np.abs(w) <= 1e-10 * w.max()
    assert zero.sum() == 6
    assert np.all(w > -1e-10 * w.max())
    assert w[~zero].min() > 1e-6 * w.max()  # no near-spurious mode either (the ratio is ~1e-3 here)
    R = _rigid_modes(X)
    assert np.abs(K @ R.T).max() <= 1e-12 * np.abs(K).max() * np.abs(R).max()


def test_bbar_has_one_volumetric_constraint_per_element(rng):
    """Locking in a nutshell: K = lam K_lam + mu K_mu; the lam part's rank is the number of
    incompressibility constraints an element imposes. Full integration imposes one per Gauss point
    (7 independent: the 8th is the hourglass-free combination), far more than the ~1 per element a
    mesh can satisfy; mean dilatation imposes exactly one, K_lam = V b b^T with b the mean divergence row."""
    X = _affine_hex(rng)
    mu = 1.0
    lams = (1.5, 9.0)  # nu = 0.3 and 0.45 at mu = 1
    for element, rank in (("hex8", 7), ("hex8-bbar", 1)):
        Ks = []
        for lam in lams:
            nu = lam / (2 * (lam + mu))
            Ks.append(hex8.element_stiffness(X, 2 * mu * (1 + nu), nu, element))
        K_lam = (Ks[1] - Ks[0]) / (lams[1] - lams[0])
        s = np.linalg.svd(K_lam, compute_uv=False)
        assert np.sum(s > 1e-9 * s[0]) == rank, element
    pts, wts = hex8.gauss_2x2x2()
    G, detJ = hex8.physical_gradients(X, pts)
    V = np.sum(wts * detJ)
    b = np.einsum("q,qai->ai", wts * detJ, G).ravel() / V  # mean of each DoF's divergence
    assert np.allclose(K_lam, V * np.outer(b, b), rtol=0, atol=1e-9 * np.abs(K_lam).max())


def test_corotated_forces_of_a_rigidly_rotated_bbar_element_vanish(rng):
    from test_corotation import warp_forces

    model = dataclasses.replace(block_model(shape=(3, 2, 2), spacing=(0.01, 0.007, 0.013), nu=0.499),
                                element="hex8-bbar")
    m = model.mesh
    Q = random_rotation(rng)
    u = m.nodes @ Q.T - m.nodes + rng.normal(size=3)  # a finite rigid rotation plus translation
    K_blocks = model.reference_stiffness()[0]
    X_e, x_e = m.nodes[m.hexes], (m.nodes + u)[m.hexes]
    R = corotation.polar_rotation(corotation.deformation_gradient(x_e, model.reference_center_gradients()))
    assert np.allclose(R, Q, atol=1e-12)
    f_e, energy = corotation.corotated_forces(X_e, x_e, R, K_blocks, m.scale)
    scale = np.abs(K_blocks).max() * np.abs(u).max()
    assert np.abs(f_e).max() <= 1e-10 * scale
    f, R_w, energy_w, _ = warp_forces(model, u)  # the Warp kernel with the B-bar table
    assert np.allclose(R_w, Q, atol=1e-12)
    assert np.abs(f).max() <= 1e-10 * scale
    # the same element deformed: forces are non-zero, so the check above is not vacuous
    u2 = u + rng.normal(scale=1e-4, size=u.shape)
    f2, _, _, _ = warp_forces(model, u2)
    assert np.abs(f2).max() > 1e-4 * scale


def test_centre_stress_is_the_bbar_stress_on_affine_hexes(rng):
    """stress.py evaluates C : eps at the element centre. For B-bar the element's strain there is
    B_bar(0) u = B(0) u + m/3 (mean dilatation - centre divergence); on an affine hex the two dilatations
    are equal (the gradients are J^-1 times functions whose mean is their centre value), so B_bar(0) = B(0)
    and the centre stress is the B-bar stress. On a distorted hex they differ (checked so the test can fail)."""
    X = _affine_hex(rng)
    pts, wts = hex8.gauss_2x2x2()

    def dilatations(X, u):
        G, detJ = hex8.physical_gradients(X, pts)
        mean = np.einsum("q,qai,ai->", wts * detJ, G, u) / np.sum(wts * detJ)
        return mean, np.einsum("ai,ai->", hex8.center_gradients(X), u)

    for _ in range(5):
        u = rng.normal(scale=1e-4, size=(8, 3))
        mean, centre = dilatations(X, u)
        assert abs(mean - centre) <= 1e-12 * abs(mean)
    distorted = X + rng.normal(scale=1e-3, size=X.shape)
    mean, centre = dilatations(distorted, u)
    assert abs(mean - centre) > 1e-4 * abs(mean)

    # through stress.py: a one-element B-bar model under a random (non-constant-strain) displacement
    Q = random_rotation(rng)
    model = dataclasses.replace(block_model(shape=(1, 1, 1), spacing=(0.01, 0.007, 0.013), direction=Q, nu=0.49),
                                element="hex8-bbar")
    Xm = model.mesh.nodes[model.mesh.hexes[0]]
    u = rng.normal(scale=1e-4, size=(8, 3))
    G, detJ = hex8.physical_gradients(Xm, np.vstack([pts, np.zeros((1, 3))]))  # Gauss points + centre
    Bb = hex8.mean_dilatation_bbar(hex8.strain_displacement(G), np.append(wts * detJ[:8], 0.0))
    s = hex8.isotropic_elasticity(1e6, 0.49) @ (Bb[8] @ u.ravel())
    want = np.array([[s[0], s[3], s[5]], [s[3], s[1], s[4]], [s[5], s[4], s[2]]])
    full = np.zeros_like(model.mesh.nodes)
    full[model.mesh.hexes[0]] = u
    sigma = element_stress(model, full, corotational=False)[0]
    assert np.max(np.abs(sigma - want)) <= 1e-10 * np.max(np.abs(want))


def test_model_h5_keeps_the_element(tmp_path):
    import h5py

    model = dataclasses.replace(block_model(shape=(2, 1, 1)), element="hex8-bbar")
    write_model(tmp_path / "model.h5", model)
    back = read_model(tmp_path / "model.h5")
    assert back.element == "hex8-bbar"
    assert "element" not in back.metadata
    assert np.array_equal(back.reference_stiffness(), model.reference_stiffness())
    with h5py.File(tmp_path / "model.h5", "a") as f:  # a model.h5 from before the key
        del f.attrs["element"]
    assert read_model(tmp_path / "model.h5").element == "hex8"


def _cantilever(nu, element, n=4, L=0.2, h=0.04, E=1e9, traction=-1e4):
    model = block_model(shape=(10 * n, n, n), spacing=(L / (10 * n), h / n, h / n), E=E, nu=nu)
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, traction)),))
    return dataclasses.replace(model, element=element), resolve(model.mesh, bc, model.lumped_mass())


def tip_deflection(rb, u) -> float:
    """Load-weighted mean u_z of the loaded face: compliance over total load."""
    fz = rb.forces_at(1.0)[:, 2]
    return float(fz @ u[:, 2] / fz.sum())


def test_cantilever_at_nu_0499_bbar_is_locking_free_and_hex8_locks():
    # float64 PCG at nu = 0.499 bottoms out near a 1e-9 true relative residual (cond ~ 1e7), so the
    # tolerance is 1e-9 here; a tip deflection to ~1e-6 relative needs no more
    settings = dataclasses.replace(STATIC64, tolerance=1e-9, max_iterations=20000)
    ref = REFERENCE[0.499]
    tips = {}
    for element in hex8.ELEMENTS:
        model, rb = _cantilever(0.499, element)
        sim = Simulation(model, rb, settings, device="cpu")
        stats = sim.step()
        assert stats.converged, (element, stats)
        tips[element] = tip_deflection(rb, sim.displacement())
    assert abs(tips["hex8-bbar"] / ref - 1.0) < 0.02
    assert tips["hex8"] / ref - 1.0 < -0.20  # volumetric locking: full integration is far too stiff


def test_mesh_stage_stores_the_element_and_notes_locking(tmp_path):
    from conftest import ROOT
    from pipeline.api import mesh_stage, preprocess_stage
    from pipeline.scene import load_scene

    text = (ROOT / "workflows" / "scenes" / "tiny.yaml").read_text().replace("nu: 0.3", "nu: 0.49")
    assert "nu: 0.49" in text
    notes = {}
    for element in ("hex8", "hex8-bbar"):
        scene_file = tmp_path / f"{element}.yaml"
        scene_file.write_text(text + (f"mesh:\n  element: {element}\n" if element != "hex8" else ""))
        scene = load_scene(scene_file)
        assert scene.mesh.element == element
        out = tmp_path / element
        out.mkdir()
        lines = []
        preprocess_stage(scene, out, log=lines.append)
        target = mesh_stage(scene, out, log=lines.append)
        assert read_model(target).element == element
        again = []
        mesh_stage(scene, out, log=again.append)
        assert any("up to date" in x for x in again)
        notes[element] = ([x for x in lines if "note:" in x], [x for x in again if "note:" in x])
    first, again = notes["hex8"]
    assert len(first) == 1 and len(again) == 1  # also when model.h5 is up to date
    assert "'rubber' has nu 0.49" in first[0] and "mesh.element: hex8-bbar" in first[0]
    assert notes["hex8-bbar"] == ([], [])
