"""Hard cases: a solve that did not converge is a result (never a silent success), float32 gives float64's
answer, the static co-rotational fixed point is checked, and the supports' work enters the energy balance."""

import json

import h5py
import numpy as np
import pytest
import warp as wp

from simulate.boundary import BoundaryConditions, Constraint, LoadCurve, Selection, Traction, resolve
from simulate.kernels.pcg import BREAKDOWN, ITERATION_CAP, JacobiPCG
from simulate.model import Material, Model
from simulate.settings import SolverSettings
from simulate.simulation import ENERGY_GROWTH, NONLINEAR_CAP, NONLINEAR_DIVERGED, Simulation
from simulate.voxel_mesh import voxel_hex_mesh

L, H, E = 10.0, 1.0, 1e6


def _beam(shape=(40, 4, 4), E_of=None, nu=0.3):
    """An L x H x H cantilever of shape elements; E_of(labels) may paint label 2 (E_of returns its modulus)."""
    labels = np.ones(shape, np.int32)
    moduli = [E]
    if E_of is not None:
        moduli.append(E_of(labels))
    mats = tuple(Material(f"m{i}", i + 1, m, nu, 1000.0) for i, m in enumerate(moduli))
    mesh = voxel_hex_mesh(labels, np.array([L / shape[0], H / shape[1], H / shape[2]]), np.zeros(3), np.eye(3),
                          {i + 1: i for i in range(len(moduli))})
    return Model(mesh=mesh, materials=mats)


def _tip_load(model, traction=-1.0, curve: LoadCurve | None = None):
    bc = BoundaryConditions(constraints=(Constraint(Selection(face="xmin")),),
                            tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, traction), curve or LoadCurve()),))
    return resolve(model.mesh, bc, model.lumped_mass())


def _static(precision, tol, max_iterations=20000, **kw):
    return SolverSettings(analysis="static", corotational=False, dt=1.0, steps=1, tolerance=tol,
                          max_iterations=max_iterations, precision=precision, **kw)


def _solve(model, rb, settings):
    sim = Simulation(model, rb, settings, device="cpu")
    stats = sim.step()
    return sim.displacement(), stats


# ------------------------------------------------------------------------------------------ PCG results
def test_pcg_reports_the_iteration_cap_and_a_breakdown():
    rng = np.random.default_rng(1)
    n = 30
    vec = lambda a: wp.array(np.asarray(a, np.float64).reshape(n, 3), dtype=wp.vec3d, device="cpu")  # noqa: E731
    B = rng.normal(size=(3 * n, 3 * n))
    spd = B @ B.T + 3 * n * np.eye(3 * n)
    b = rng.normal(size=3 * n)
    pcg = JacobiPCG(n, wp.float64, "cpu")
    ones = vec(np.ones(3 * n))

    def apply(A):
        return lambda x, out: out.assign(vec(A @ x.numpy().reshape(-1)))

    res = pcg.solve(apply(spd), ones, vec(b), vec(np.zeros(3 * n)), 1e-12, 3)
    assert not res.converged and res.reason == ITERATION_CAP and res.iterations == 3
    # indefinite: p.Ap < 0 at once for a right-hand side along a negative eigenvector; stops, does not run on
    lam, V = np.linalg.eigh(spd)
    indefinite = spd - (lam[0] + 1.0) * np.outer(V[:, 0], V[:, 0]) * 2.0
    res = pcg.solve(apply(indefinite), ones, vec(V[:, 0]), vec(np.zeros(3 * n)), 1e-12, 500)
    assert res.reason == BREAKDOWN and res.iterations < 500


def test_a_capped_static_solve_is_not_converged():
    # the case: 40x4x4 cantilever, max_iterations 5 of Jacobi-PCG: 0.1% of the deflection, once reported
    # as success; multigrid gets closer in 5 iterations (3e-4) but still short of the tolerance
    model = _beam()
    rb = _tip_load(model)
    for precision in ("float64", "float32"):
        for preconditioner, residual_above in (("jacobi", 0.1), ("multigrid", 1e-5)):
            u, stats = _solve(model, rb, _static(precision, 1e-8, max_iterations=5, preconditioner=preconditioner))
            assert not stats.converged and stats.failure == ITERATION_CAP, (precision, preconditioner)
            assert stats.residual > residual_above


# ------------------------------------------------------------------------------- float32 = float64's answer
def _layer(labels):
    labels[labels.shape[0] // 2] = 2  # one voxel layer across the beam
    return 1e4 * E


def _half(contrast):
    def paint(labels):
        labels[: labels.shape[0] // 2] = 2  # the clamped half stiffer
        return contrast * E
    return paint


@pytest.mark.parametrize("case", ["contrast 1e3", "contrast 1e6", "stiff layer 1e4"])
def test_float32_matches_float64_to_the_tolerance_on_hard_cases(case):
    """The landed float32 solver: tip +1000x at contrast 1e3 (residual 24 -> 1e6), +8.6% at 1e6, -15% with
    the stiff layer. Now both precisions stop on the float64 residual, so they agree to what the tolerance
    allows (float32 falls back to float64 where its own iterations cannot resolve the operator, and says
    so). Measured against a float64 solve to 1e-14: 1e-12 .. 2e-9 apart, both precisions. The stiff layer at
    tol 1e-6: there Jacobi-PCG reaches a true residual of 1.3e-8 (float32) and 5.2e-8 (float64), not 1e-8,
    and says "stagnation"."""
    E_of = {"contrast 1e3": _half(1e3), "contrast 1e6": _half(1e6), "stiff layer 1e4": _layer}[case]
    model = _beam(E_of=E_of)
    rb = _tip_load(model)
    tol = 1e-6 if case == "stiff layer 1e4" else 1e-8
    u64, s64 = _solve(model, rb, _static("float64", tol))
    u32, s32 = _solve(model, rb, _static("float32", tol))
    assert s32.converged and s32.residual <= tol
    assert s64.converged and s64.residual <= tol
    assert np.linalg.norm(u32 - u64) <= 1e-7 * np.linalg.norm(u64)


def test_a_tolerance_below_what_jacobi_pcg_attains_is_a_failure_not_a_success():
    model = _beam(E_of=_layer)
    rb = _tip_load(model)
    for precision in ("float64", "float32"):
        _, stats = _solve(model, rb, _static(precision, 1e-9))
        assert not stats.converged and stats.failure == "stagnation" and stats.residual > 1e-9


@pytest.mark.parametrize("n", [1, 2, 4, 8])
def test_float32_cantilever_error_does_not_grow_with_the_mesh(n):
    """Landed: +0.054% at 20x2x2, +0.18% at 40x4x4, +0.72% at 80x8x8 (float32 default tolerance 1e-4, the
    error from rounding K to float32, not the tolerance). Now, at the float32 default (1e-6), below 1e-5 at
    every size and below 1e-4 at 40x4x4 as the issue asks (measured: 2e-8 .. 4e-7)."""
    from pipeline.scene import DEFAULT_TOLERANCE

    model = _beam((10 * n, n, n))
    rb = _tip_load(model)
    u64, s64 = _solve(model, rb, _static("float64", 1e-11))
    u32, s32 = _solve(model, rb, _static("float32", DEFAULT_TOLERANCE["float32"]))
    assert s32.converged
    tip = lambda u: u[:, 2].min()  # noqa: E731
    assert abs(tip(u32) / tip(u64) - 1.0) < 1e-5


def test_float32_dynamic_steps_match_float64():
    """A dynamic co-rotational run of the bench_step scene: float32 iterations with float64's answer
    (landed float32: 1.4e-5 whatever the tolerance; measured now 5e-8 at tol 1e-6, as float64)."""
    from benchmarks.bench_step import boundary, settings, steak_block

    model = steak_block(8)
    rb = boundary(model)
    runs = {}
    for precision in ("float32", "float64"):
        sim = Simulation(model, rb, settings(precision, 1e-8, 10000), device="cpu")
        stats = [sim.step() for _ in range(3)]
        assert all(s.converged for s in stats)
        runs[precision] = sim.displacement()
    u32, u64 = runs["float32"], runs["float64"]
    assert np.linalg.norm(u32 - u64) <= 1e-6 * np.linalg.norm(u64)


# ------------------------------------------------------------------------ static co-rotational fixed point
def _corotational_beam(nonlinear_iterations, halving=0, precision="float64"):
    """The issue's case: a 40x4x4 cantilever loaded to ~55 degrees of tip rotation in 10 static load steps
    (P L^2 / (E I) = 2.9; landed: the tip ends 22 m down on the 10 m beam, energy 3,500x the work, exit 0)."""
    model = _beam()
    P = 2.9 * E * (H**4 / 12.0) / L**2
    rb = _tip_load(model, -P / (H * H), LoadCurve.ramp(1.0))
    settings = SolverSettings(analysis="static", corotational=True, dt=0.1, steps=10,
                              tolerance=1e-8 if precision == "float64" else 1e-6, max_iterations=20000,
                              precision=precision, nonlinear_iterations=nonlinear_iterations,
                              load_step_halving=halving)
    return Simulation(model, rb, settings, device="cpu")


def test_anderson_mixing_accelerates_a_linear_fixed_point_and_tames_a_divergent_one(rng):
    from simulate.anderson import AndersonMixing

    n = 12
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    c = rng.normal(size=n)

    def iterate(rho, mixing, steps):
        M = Q @ np.diag(np.linspace(0.1, rho, n)) @ Q.T  # u <- M u + c, spectral radius rho
        fixed = np.linalg.solve(np.eye(n) - M, c)
        u = np.zeros(n)
        for k in range(steps):
            f = M @ u + c - u
            if np.linalg.norm(f) < 1e-10 * np.linalg.norm(fixed):
                return k
            u = mixing.step(u, f)
        return steps

    assert iterate(0.95, AndersonMixing(0), 2000) > 300  # plain iteration: linear at rate 0.95
    assert iterate(0.95, AndersonMixing(n), 2000) <= n + 2  # with the whole history it is GMRES
    assert iterate(1.5, AndersonMixing(0), 200) == 200  # diverges
    assert iterate(1.5, AndersonMixing(n), 200) <= n + 2


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_static_corotational_cantilever_at_55_degrees_converges_and_matches_the_elastica(precision):
    """The issue's case with the default settings: every load step settles within the default 10 (6-7
    mixed fixed-point iterations in float64, up to 9 in float32 at tol 1e-6; 30 plain ones did not from
    the eighth load step on), the tip face comes down 5.884 m against the
    inextensible elastica's 5.947 m (-1.1%: shear and stretch of the 40x4x4 hex8 beam; the elastica
    for P L^2 / (E I) = 2.9 from benchmarks.bench_hard_cases.elastica), and the elastic energy stays
    under the work done (ramped dead load)."""
    from benchmarks.bench_hard_cases import elastica

    sim = _corotational_beam(SolverSettings().nonlinear_iterations, precision=precision)
    steps = [sim.step() for _ in range(10)]
    assert all(s.converged for s in steps), [s.failure for s in steps]
    nodes = sim.model.mesh.nodes
    tip = sim.displacement()[nodes[:, 0] >= nodes[:, 0].max() - 1e-9, 2].mean()
    _, _, drop = elastica(2.9)
    assert abs(-tip / (drop * L) - 1.0) < 0.02
    last = steps[-1]
    assert 0.99 < last.elastic_energy / last.external_work <= 1.0


def test_static_corotational_run_that_cannot_converge_says_so():
    # 3 fixed-point iterations a load step are too few even mixed; without mixing, 10 are (landed: exit 0)
    sim = _corotational_beam(nonlinear_iterations=3)
    failures = [s.failure for s in (sim.step() for _ in range(10)) if not s.converged]
    assert failures and set(failures) <= {NONLINEAR_CAP, NONLINEAR_DIVERGED, ENERGY_GROWTH}


# ---------------------------------------------------------------------------- work of prescribed motion
def test_the_work_of_prescribed_motion_enters_the_energy_balance():
    """A bar stretched by a prescribed end displacement, linear static: the supports' work (reactions times
    increments, trapezoid) is the elastic energy; the landed code reported zero external work."""
    model = _beam((8, 2, 2))
    bc = BoundaryConditions(constraints=(
        Constraint(Selection(face="xmin")),
        Constraint(Selection(face="xmax"), value=(0.01, 0.0, 0.0), components=(True, False, False),
                   curve=LoadCurve.ramp(1.0))))
    rb = resolve(model.mesh, bc, model.lumped_mass())
    settings = SolverSettings(analysis="static", corotational=False, dt=0.25, steps=4, tolerance=1e-12,
                              max_iterations=5000, precision="float64")
    sim = Simulation(model, rb, settings, device="cpu")
    for _ in range(4):
        stats = sim.step()
    assert stats.converged and stats.external_work == 0.0
    assert stats.elastic_energy > 0
    assert abs(stats.prescribed_work / stats.elastic_energy - 1.0) < 1e-9


# -------------------------------------------------------------------------------- the on_failure policy
SCENE = """name: capped
volume: {{phantom: block, size: [20, 2, 2], spacing: [0.05, 0.05, 0.05]}}
materials:
  1: {{name: m, E: 1.0e6, nu: 0.3, density: 1000.0}}
boundary: {{fixed: [{{face: xmin}}]}}
loads: {{traction: [{{face: xmax, value: [0, 0, -10.0]}}]}}
solver: {{analysis: static, corotational: false, dt: 0.5, steps: 2, max_iterations: {cap}, precision: float64{extra}}}
output: {{png: false}}
"""


def _scene(tmp_path, cap=5, extra=""):
    path = tmp_path / "capped.yaml"
    path.write_text(SCENE.format(cap=cap, extra=extra))
    return path


def test_on_failure_error_stops_with_one_line_and_keeps_a_resumable_partial(tmp_path, capsys):
    from pipeline.cli import main

    scene, out = _scene(tmp_path), tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "step 1" in err[0] and "max_iterations (5)" in err[0] and "residual" in err[0]
    assert "Traceback" not in err[0]
    assert not (out / "results.h5").exists()
    with h5py.File(out / "results.h5.partial") as f, h5py.File(out / "results.checkpoint.h5") as c:
        assert f.attrs["complete"] == False  # noqa: E712
        assert c["checkpoint"].attrs["step"] == 0  # the last good state: before the failed step
        assert not f["series/converged"][0]
    # the user raises the cap and continues from the partial
    scene.write_text(SCENE.format(cap=5000, extra=""))
    assert main(["simulate", str(scene), "--out", str(out), "--no-progress", "--resume"]) == 0
    assert "resuming results.h5.partial at step 0" in capsys.readouterr().out
    with h5py.File(out / "results.h5") as f:
        assert f.attrs["complete"] == True  # noqa: E712
        assert list(f["series/converged"][()]) == [True, True]
    assert not (out / "results.h5.partial").exists()


@pytest.mark.parametrize("policy", ["warn", "continue"])
def test_on_failure_warn_and_continue_mark_every_failed_step(tmp_path, capsys, policy):
    from pipeline.cli import main

    scene, out = _scene(tmp_path, extra=f", on_failure: {policy}"), tmp_path / "out"
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert ("warning: step 1" in captured.err) == (policy == "warn")
    assert "2 of 2 steps did not converge" in captured.out
    with h5py.File(out / "results.h5") as f:
        assert f.attrs["complete"] == True and f.attrs["failed_steps"] == 2  # noqa: E712
        assert list(f["series/converged"][()]) == [False, False]
        assert [x.decode() for x in f["series/failure"][()]] == ["iteration_cap"] * 2
    report = json.loads((out / "report.json").read_text())
    assert report["summary"]["failed_steps"] == 2 and report["converged"] == [False, False]
    assert report["summary"]["failures"][0]["reason"] == "iteration_cap"


def test_a_material_float32_cannot_hold_is_refused_at_load(tmp_path):
    from pipeline.errors import InputError
    from pipeline.scene import load_scene

    path = tmp_path / "e39.yaml"
    path.write_text(SCENE.format(cap=10, extra="").replace("E: 1.0e6", "E: 1.0e39").replace(
        "precision: float64", "precision: float32"))
    with pytest.raises(InputError, match=r"materials\.1\.E: 1e\+39 is outside what the float32 operator"):
        load_scene(path)
    path.write_text(path.read_text().replace("precision: float32", "precision: float64"))
    assert load_scene(path).materials[0].E == 1e39


def test_load_step_halving_redoes_a_failed_load_step_in_halves():
    """With 5 fixed-point iterations the first load step of the 55-degree cantilever does not settle;
    halved twice (four quarter steps at most) it does, and the run's notes say it was halved. (Measured:
    the later, larger-rotation steps still fail at 5 even halved: they then say so.)"""
    plain = _corotational_beam(5, halving=0).step()
    assert not plain.converged and plain.failure == NONLINEAR_CAP
    sim = _corotational_beam(5, halving=2)
    halved = sim.step()
    assert halved.converged and halved.time == pytest.approx(0.1)
    assert any("halved" in note for note in sim.notes)
    assert halved.nonlinear_iterations > plain.nonlinear_iterations  # the sub-steps' iterations add up


def test_a_static_corotational_failure_is_the_one_line_error_exit_1(tmp_path, capsys):
    from pipeline.cli import main

    scene = tmp_path / "bend.yaml"
    scene.write_text(  # P L^2 / (E I) = 2.9 on a 1 m, 0.1 m square beam: 55 degrees of tip rotation
        "volume: {phantom: block, size: [20, 2, 2], spacing: [0.05, 0.05, 0.05]}\n"
        "materials: {1: {name: m, E: 1.0e6, nu: 0.3, density: 1000.0}}\n"
        "boundary: {fixed: [{face: xmin}]}\n"
        "loads: {traction: [{face: xmax, value: [0, 0, -2417.0], curve: {ramp: 1.0}}]}\n"
        "solver: {analysis: static, corotational: true, dt: 0.5, steps: 2, nonlinear_iterations: 2,\n"
        "         precision: float64}\noutput: {png: false}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did not settle in solver.nonlinear_iterations (2)" in err[0], err
    assert (tmp_path / "o" / "results.h5.partial").is_file() and not (tmp_path / "o" / "results.h5").exists()


CONTRAST_1E5 = """
name: stiff_band
volume: {phantom: bar, size: [40, 4, 4], spacing: [0.005, 0.005, 0.005]}
materials:
  1: {name: soft,   E: 1.0e7, nu: 0.3, density: 1000.0}
  2: {name: stiff,  E: 1.0e12, nu: 0.3, density: 1000.0}
  3: {name: medium, E: 5.0e7, nu: 0.3, density: 1000.0}
boundary: {fixed: [{face: xmin}]}
loads: {gravity: {acceleration: [0, 0, -9.81]}}
solver: {dt: 0.01, steps: 1, rayleigh: {alpha: 0.0, beta: 0.001}, precision: float64, device: cpu}
"""


def test_a_tolerance_below_the_float64_floor_stops_with_one_line_that_says_so(tmp_path, capsys):
    """A stiffness contrast of 1e5 (bar_cut's bar, its stiff band at E 1e12): a direct float64 solve of the first
    step reaches only |b - A y| / |b| = 4.3e-7 (python -m benchmarks.residual_floor, benchmarks/RESULTS.md), so the
    float64 default tolerance 1e-8 cannot be met. The run stops on stagnation, in one line that names the
    tolerance to raise, and keeps a resumable partial; at 1e-6 it runs."""
    from pipeline.cli import main

    scene, out = tmp_path / "stiff_band.yaml", tmp_path / "out"
    scene.write_text(CONTRAST_1E5)
    assert main(["run", str(scene), "--out", str(out), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stagnated" in err[0] and "raise solver.tolerance" in err[0], err
    assert "solver.tolerance 1e-08" in err[0] and not (out / "results.h5").exists()
    scene.write_text(CONTRAST_1E5.replace("precision: float64,", "precision: float64, tolerance: 1.0e-6,"))
    assert main(["simulate", str(scene), "--out", str(out), "--no-progress", "--resume"]) == 0
    with h5py.File(out / "results.h5") as f:
        assert list(f["series/converged"][()]) == [True]
