"""Thin objects: a volume with a one-voxel axis (a 10x1x1 bar, a plate one voxel thick) is a valid 3-D
object in every format and every stage; only a file that says it is 2-D is refused.

Beam check: a 10x1x1 cantilever (L = 0.1 m, h = 0.01 m, E = 1 GPa, nu = 0.3, tip load 1 N) has
Euler-Bernoulli tip deflection PL^3/(3EI) = 4.000e-4 m and Timoshenko 4.031e-4 m. One fully integrated
hex8 through the thickness locks in bending (parasitic shear): a cube's pure-bending stiffness is
20/13 = 1.538 times the exact one at nu = 0.3 (measured below from hex8.element_stiffness), so the mesh
should give 13/20 = 0.650 of Euler-Bernoulli. Measured: 2.591e-4 m = 0.648 of Euler-Bernoulli, 0.643 of
Timoshenko (0.4% from the locking prediction), and 0.869 / 0.957 of Timoshenko with 2 / 4 elements
through the thickness: the gap is the element's locking, converging away, not a thin-volume error.
The tolerance, 2% of the locking prediction, holds that 0.4% with room for solver tolerance.
"""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

import volume_files as vf
from conftest import block_model
from pipeline.errors import InputError
from preprocess.operations import Close, Crop, Open, Resample, apply_operations
from preprocess.volume import make_volume, read_volume
from simulate import hex8
from simulate.boundary import BoundaryConditions, Constraint, Selection, Traction, resolve
from simulate.octree import octree_hex_mesh
from simulate.settings import SolverSettings
from simulate.simulation import Simulation

ROOT = Path(__file__).resolve().parents[1]
E, NU, L, H, P = 1.0e9, 0.3, 0.1, 0.01, 1.0

BEAM = f"""\
name: beam
volume: {{phantom: block, size: [10, 1, 1], spacing: [{H}, {H}, {H}]}}
materials:
  1: {{name: steel_like, E: {E}, nu: {NU}, density: 7800.0}}
boundary:
  fixed:
    - {{face: xmin}}
loads:
  traction:
    - {{face: xmax, value: [0, 0, {-P / H**2}]}}
solver: {{analysis: static, corotational: false, dt: 1.0, steps: 1, precision: float64, tolerance: 1.0e-10,
          max_iterations: 5000}}
output: {{png: false}}
"""

PLATE = """\
name: plate
volume: {phantom: block, size: [20, 10, 1], spacing: [0.01, 0.01, 0.01]}
materials:
  1: {name: steel_like, E: 1.0e9, nu: 0.3, density: 7800.0}
mesh: {max_level: 2}
boundary:
  fixed:
    - {face: xmin}
loads:
  traction:
    - {face: zmax, value: [0, 0, -1.0e3]}
solver: {analysis: static, corotational: false, dt: 1.0, steps: 1, precision: float64, tolerance: 1.0e-10,
         max_iterations: 5000}
output: {png: false}
"""


def _cli(*args, cwd=None):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WARP_CACHE_PATH": str(ROOT / ".warp-cache")}
    return subprocess.run([sys.executable, "-m", "pipeline", *args], capture_output=True, text=True, env=env,
                          cwd=cwd or ROOT, timeout=600)


def _run(tmp_path, text, name):
    scene = tmp_path / f"{name}.yaml"
    scene.write_text(text)
    out = tmp_path / name
    r = _cli("run", str(scene), "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr[-3000:]
    with h5py.File(out / "model.h5", "r") as m, h5py.File(out / "results.h5", "r") as f:
        return m["mesh/nodes"][()], m["mesh/level"][()], f["fields/displacement"][-1], r


def _tip_deflection(x, u):
    tip = np.isclose(x[:, 0], x[:, 0].max())
    return -float(u[tip, 2].mean())


def pure_bending_stiffness_ratio(nu: float) -> float:
    """Energy of one cube hex8 (full 2x2x2 integration) bent by u_x = x z on its nodes, the other DoFs
    relaxed, over the exact beam energy E I kappa^2 / 2 * length."""
    X = (hex8.HEX_CORNERS + 1.0) / 2.0
    K = hex8.element_stiffness(X, 1.0, nu)
    u = np.zeros(24)
    u[0::3] = (X[:, 0] - 0.5) * (X[:, 2] - 0.5)
    fixed = np.zeros(24, bool)
    fixed[0::3] = True
    free = ~fixed
    u[free] = -np.linalg.lstsq(K[np.ix_(free, free)], K[np.ix_(free, fixed)] @ u[fixed], rcond=None)[0]
    return (0.5 * u @ K @ u) / (0.5 * (1.0 / 12.0))


def test_one_element_hex8_is_stiff_in_bending():
    assert pure_bending_stiffness_ratio(NU) == pytest.approx(20.0 / 13.0, rel=1e-9)


def test_10x1x1_cantilever_through_the_cli_matches_beam_theory_up_to_locking(tmp_path):
    x, _, u, r = _run(tmp_path, BEAM, "beam")
    assert x.shape == (44, 3)  # 11 x 2 x 2 nodes
    I = H**4 / 12.0
    euler_bernoulli = P * L**3 / (3.0 * E * I)
    timoshenko = euler_bernoulli + P * L / (5.0 / 6.0 * E / (2.0 * (1.0 + NU)) * H * H)
    delta = _tip_deflection(x, u)
    locked = euler_bernoulli / pure_bending_stiffness_ratio(NU)  # 0.650 of Euler-Bernoulli
    assert delta == pytest.approx(locked, rel=0.02), (delta, locked)
    assert 0.62 < delta / timoshenko < 0.66  # measured 0.643
    assert "1 connected piece: 1 held" in r.stdout


def test_more_elements_through_the_thickness_converge_to_timoshenko():
    # the same beam, 2 and 4 elements through the thickness: the one-element gap is locking
    settings = SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=1e-12,
                              max_iterations=20000, precision="float64")
    timoshenko = P * L**3 / (3.0 * E * H**4 / 12.0) + P * L / (5.0 / 6.0 * E / 2.6 * H * H)
    ratios = []
    for n in (1, 2, 4):
        model = block_model(shape=(10 * n, n, n), spacing=(H / n,) * 3, E=E, nu=NU)
        bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                                tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, -P / H**2)),))
        sim = Simulation(model, resolve(model.mesh, bc, model.lumped_mass()), settings, device="cpu")
        sim.step()
        ratios.append(_tip_deflection(model.mesh.nodes, sim.displacement()) / timoshenko)
    assert ratios[0] < ratios[1] < ratios[2] < 1.0
    assert ratios[0] == pytest.approx(0.643, abs=0.01)  # measured 0.643, 0.869, 0.957
    assert ratios[2] > 0.95


def test_one_voxel_thick_plate_with_octree_through_the_cli(tmp_path):
    # a 0.2 x 0.1 x 0.01 m plate clamped along x = 0 under 1 kPa: between a wide beam (EI) and cylindrical
    # bending (EI / (1 - nu^2)); with the one-element locking factor 13/20 it should lie in
    # [0.91, 1] * 0.65 of the beam value (measured 0.620)
    x, level, u, _ = _run(tmp_path, PLATE, "plate")
    assert x.shape == (21 * 11 * 2, 3) and np.all(level == 0)  # cube leaves cannot be coarser than 1 voxel
    b, h, length, q = 0.1, 0.01, 0.2, 1.0e3
    beam = q * b * length**4 / (8.0 * E * b * h**3 / 12.0)
    ratio = _tip_deflection(x, u) / beam
    locked = 1.0 / pure_bending_stiffness_ratio(NU)
    assert (1 - NU**2) * locked * 0.98 < ratio < locked * 1.02, ratio


@pytest.mark.parametrize("shape", [(10, 1, 1), (6, 5, 1), (1, 4, 3)])
@pytest.mark.parametrize("fmt", vf.FORMATS)
def test_thin_volumes_read_in_every_format(fmt, shape, tmp_path):
    labels = np.random.default_rng(1).integers(0, 3, shape).astype(np.int32)
    path = tmp_path / f"thin{fmt}"
    if fmt == ".mha":  # VTK's MetaImage writer declares a one-slice image NDims = 2 (refused); ITK's says 3
        vf.write_metaimage_3d(path, labels)
    else:
        vf.write_labels(path, labels)
    vol = read_volume(path, spacing=vf.SPACING if fmt in (".npy", ".npz") else None)
    assert vol.labels.shape == shape and np.array_equal(vol.labels, labels)
    np.testing.assert_allclose(vol.spacing, vf.SPACING)
    if fmt not in (".npy", ".npz"):
        np.testing.assert_allclose(vol.origin, vf.ORIGIN)


@pytest.mark.parametrize("fmt", [".npy", ".nii", ".nii.gz"])
def test_a_2d_npy_or_nifti_is_one_line_error(fmt, tmp_path):
    vf.write_labels(tmp_path / f"slice{fmt}", np.ones((6, 5), np.int32))
    spacing = ", spacing: [0.01, 0.01, 0.01]" if fmt == ".npy" else ""
    scene = tmp_path / "slice.yaml"
    scene.write_text(f"name: slice\nvolume: {{path: slice{fmt}{spacing}}}\nmaterials:\n"
                     "  1: {E: 1.0e5, nu: 0.3, density: 1000}\nsolver: {dt: 0.01, steps: 1, device: cpu}\n")
    r = _cli("preprocess", str(scene), "--out", str(tmp_path / "out"))
    err = [line for line in r.stderr.strip().splitlines() if not line.startswith("Warp CUDA")]
    assert r.returncode == 2, r.stderr
    assert len(err) == 1 and "Traceback" not in r.stderr, err
    assert f"slice{fmt}: labels: " in err[0] and "2-D image" in err[0], err
    with pytest.raises(InputError, match="2-D image"):
        make_volume(np.ones((6, 5), np.int32), np.ones(3))


def test_preprocess_operations_on_a_one_voxel_thick_volume():
    labels = np.zeros((12, 10, 1), np.int32)
    labels[1:11, 1:6, 0] = 1  # a plate one voxel thick, the whole volume's thickness
    labels[5, 3, 0] = 0  # a one-voxel hole in it
    labels[1:11, 7, 0] = 1  # and a strip one voxel wide beside it
    vol = make_volume(labels, [0.001, 0.001, 0.002], origin=[0.1, 0.2, 0.3])
    out, records = apply_operations(vol, (Crop(margin=0),), frozenset({0}), "s.yaml", log=lambda s: None)
    assert out.labels.shape == (10, 7, 1) and out.origin.tolist() == pytest.approx([0.101, 0.201, 0.3])
    out, _ = apply_operations(vol, (Close(radius=1),), frozenset({0}), "s.yaml", log=lambda s: None)
    assert out.labels[5, 3, 0] == 1 and out.labels.shape == (12, 10, 1)  # the hole closes in the plate's plane
    out, _ = apply_operations(vol, (Open(radius=1),), frozenset({0}), "s.yaml", log=lambda s: None)
    # the strip is thinner than the ball in the plane and goes; the plate is not thin across the volume's
    # own border (the border is no edge of the object), so it stays
    assert not out.labels[:, 7].any() and out.labels[2:10, 2:5].sum() == 8 * 3 - 1  # all but the hole
    out, _ = apply_operations(vol, (Resample(spacing=0.001),), frozenset({0}), "s.yaml", log=lambda s: None)
    assert out.labels.shape == (12, 10, 2) and np.array_equal(out.labels[..., 0], out.labels[..., 1])
    # the same slab of space: the first new voxel's centre is a quarter of the old thickness lower
    assert out.origin[2] == pytest.approx(0.3 - 0.0005)
    assert [r["operation"] for r in records] == ["crop"]


def test_faces_and_octree_on_one_element_thick_meshes():
    model = block_model(shape=(10, 1, 1))
    mesh = model.mesh
    for face, count in (("xmin", 4), ("xmax", 4), ("zmin", 22), ("zmax", 22)):
        mask = Selection(face=face).node_mask(mesh)
        assert mask.sum() == count, face
    zmin, zmax = Selection(face="zmin").node_mask(mesh), Selection(face="zmax").node_mask(mesh)
    assert not np.any(zmin & zmax)  # the two faces of a one-element-thick bar are distinct
    labels = np.ones((16, 8, 1), np.int32)
    om = octree_hex_mesh(np.zeros_like(labels), labels, np.full(3, 0.01), np.zeros(3), np.eye(3), 3)
    assert om.mesh.n_elements == 128 and om.constraints.count == 0


def test_a_thin_object_coarsened_away_is_a_one_line_error(tmp_path, capsys):
    """coarsen 2 on a 10x1x1 bar: every 2^3 block is mostly void, so nothing is left to mesh."""
    from pipeline.cli import main

    scene = tmp_path / "thin.yaml"
    scene.write_text("volume: {phantom: block, size: [10, 1, 1], spacing: [0.01, 0.01, 0.01]}\n"
                     "materials: {1: {name: x, E: 1.0e6, nu: 0.3, density: 1000.0}}\n"
                     "mesh: {coarsen: 2}\nboundary: {fixed: [{face: xmin}]}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].endswith("(blocks take their majority label)") and "mesh.coarsen" in err[-1]
    assert not any("Traceback" in line for line in err)
