"""Hard cases for the static solver: float32 against a float64 reference on the same mesh.

    python -m benchmarks.bench_hard_cases                                  # every case, CPU
    python -m benchmarks.bench_hard_cases --cases cantilever capped --max-n 80
    python -m benchmarks.bench_hard_cases --device cuda --out /tmp/hard.jsonl --md /tmp/hard.md

Cases (static; a 10 x 1 x 1 m beam, E = 1e6 Pa, nu = 0.3, clamped at xmin, a downward traction on xmax
ramped over the run so that the trapezoidal external work equals the elastic energy at convergence):

  cantilever     n x n/10 x n/10 elements, n = 10, 20, 40, 80, 160 (``--max-n``), small strain, 0.1 m tip
                 deflection. Beam reference: Timoshenko (Cowper's shear factor).
  two_material   40 x 4 x 4, the loaded half (x > 5 m) softer by 1e3 or 1e6 (traction scaled by the same
                 factor), small strain.
  stiff_layer    40 x 4 x 4 with one voxel layer 1e4 times stiffer: an x-layer at mid-span (x index 20),
                 and a skin layer (the top z layer), small strain.
  nu             40 x 4 x 4 at nu = 0.45, 0.49, 0.499, element hex8 and (when the Model has the field)
                 hex8-bbar, small strain; references: Timoshenko and a float64 solve on 80 x 8 x 8
                 (hex8-bbar when available, else hex8).
  capped         40 x 4 x 4 with max_iterations 5: must be reported not converged.
  corotational   40 x 4 x 4 co-rotational, dead tip traction of P L^2 / (E I) = 2.9 (elastica: 55.5 deg
                 tip rotation, tip 5.9 m down) in 10 static load steps (a LoadCurve ramp), with the default
                 10 and with 50 fixed-point iterations per load step, and with ``load_step_halving`` 4 too
                 when the settings have it.
  mni152         workflows/scenes/mni152.yaml (nilearn's MNI152 templates -> GM/WM/CSF) at 10 mm voxels,
                 static co-rotational 5 mm indentation in 2 steps, materials GM 5e4, WM 1e9, CSF 1e3 Pa.

float32 runs use the scene defaults (tolerance pipeline.scene.DEFAULT_TOLERANCE, 1e-4; max_iterations
SolverSettings().max_iterations, 1000) unless ``--tolerance`` / ``--max-iterations`` say; the float64
reference solves to 1e-10 with up to ``--ref-max-iterations``. Per run a record: CG iterations per step,
``converged`` / ``failure`` as the code reports them (None where StepStats has no such field), the last
PCG residual, the true residual ||P (f_ext - f_int(u))|| / ||P f_ext|| evaluated in float64 by the
harness, tip deflection error and ||u - u_ref|| / ||u_ref|| against the float64 reference, error against
the beam / fine reference, max |u| / body size, elastic energy / (external + prescribed work), median time
per step. A run that raises records the exception as its failure; the other runs go on. Records go to
``--out`` (default benchmarks/results.jsonl) in the schema of benchmarks/records.py, name "hard_cases"
(``iterations``: the run's CG iterations in all, ``cg_iterations_per_step`` per step, ``error``:
||u - u_ref|| / ||u_ref|| against the float64 reference); a Markdown table is printed (and written to ``--md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from benchmarks.records import append_records, command_line, git_commit, record, utc_now

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp-cache"))

import warp as wp  # noqa: E402

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING

from simulate.boundary import BoundaryConditions, Constraint, LoadCurve, Selection, Traction, resolve  # noqa: E402
from simulate.model import Material, Model  # noqa: E402
from simulate.settings import SolverSettings  # noqa: E402
from simulate.simulation import Simulation  # noqa: E402
from simulate.voxel_mesh import voxel_hex_mesh  # noqa: E402

try:
    from pipeline.scene import DEFAULT_TOLERANCE

    F32_TOLERANCE = float(DEFAULT_TOLERANCE["float32"])
except Exception:  # pragma: no cover - the pipeline is being changed
    F32_TOLERANCE = 1e-4

L, H, E, NU, RHO = 10.0, 1.0, 1e6, 0.3, 1000.0
REF_TOLERANCE = 1e-10
TIP_DEFLECTION = 0.1  #: small-strain cases: target tip deflection [m] of the homogeneous beam (sets the load)
COROT_ALPHA = 2.9  #: P L^2 / (E I) of the co-rotational case
ALL_CASES = ("cantilever", "two_material", "stiff_layer", "nu", "capped", "corotational", "mni152")


# ------------------------------------------------------------------------------------------ helpers
def has_field(cls, name: str) -> bool:
    return dataclasses.is_dataclass(cls) and name in {f.name for f in dataclasses.fields(cls)}


def with_element(model: Model, element: str) -> Model | None:
    """The model with this element formulation, or None when the code has no such choice (hex8 is the
    landed element and always available)."""
    if has_field(Model, "element"):
        return dataclasses.replace(model, element=element)
    return model if element == "hex8" else None


def make_settings(**kw) -> SolverSettings:
    """SolverSettings from the fields this code has; a non-converged solve is recorded, not raised."""
    if has_field(SolverSettings, "on_failure"):
        kw.setdefault("on_failure", "continue")
    known = {f.name for f in dataclasses.fields(SolverSettings)}
    dropped = sorted(set(kw) - known)
    return SolverSettings(**{k: v for k, v in kw.items() if k in known}), dropped


def beam_model(shape, E_of_cell=None, nu=NU, length=L, height=H) -> Model:
    """shape = (nx, ny, nz) elements over length x height x height; E_of_cell: (nx, ny, nz) material index
    array and the list of moduli, or None (homogeneous)."""
    nx, ny, nz = shape
    if E_of_cell is None:
        labels, moduli = np.ones(shape, dtype=np.int32), [E]
    else:
        index, moduli = E_of_cell
        labels = (np.asarray(index) + 1).astype(np.int32)
    mesh = voxel_hex_mesh(
        labels,
        np.array([length / nx, height / ny, height / nz]),
        np.zeros(3),
        np.eye(3),
        {i + 1: i for i in range(len(moduli))},
    )
    materials = tuple(Material(f"m{i}", i + 1, float(m), nu, RHO) for i, m in enumerate(moduli))
    return Model(mesh=mesh, materials=materials)


def cantilever_boundary(model: Model, traction: float, duration: float):
    bc = BoundaryConditions(
        constraints=(Constraint(Selection(face="xmin")),),
        tractions=(Traction(Selection(face="xmax"), (0.0, 0.0, traction), LoadCurve.ramp(duration)),),
    )
    return resolve(model.mesh, bc, model.lumped_mass())


def shear_factor(nu: float) -> float:
    return 10.0 * (1.0 + nu) / (12.0 + 11.0 * nu)  # Cowper, rectangular section


def timoshenko_tip(traction: float, E_: float = E, nu: float = NU) -> float:
    P = traction * H * H
    inertia = H**4 / 12.0
    G = E_ / (2.0 * (1.0 + nu))
    return P * L**3 / (3.0 * E_ * inertia) + P * L / (shear_factor(nu) * G * H * H)


def traction_for(deflection: float, E_: float = E, nu: float = NU) -> float:
    return -deflection / abs(timoshenko_tip(1.0, E_, nu))


def elastica(alpha: float) -> tuple[float, float, float]:
    """Inextensible elastica of a cantilever under a dead tip load, P L^2 / (E I) = alpha:
    (tip rotation [deg], x_tip / L, deflection / L)."""
    from scipy.integrate import solve_ivp
    from scipy.optimize import brentq

    def shoot(k):
        sol = solve_ivp(
            lambda s, y: [y[1], -alpha * np.cos(y[0]), np.cos(y[0]), np.sin(y[0])],
            (0.0, 1.0),
            [0.0, k, 0.0, 0.0],
            rtol=1e-10,
            atol=1e-12,
        )
        return sol.y[:, -1]

    y = shoot(brentq(lambda k: shoot(k)[1], 0.0, alpha + 1e-9))
    return float(np.degrees(y[0])), float(y[2]), float(y[3])


def tip_nodes(model: Model) -> np.ndarray:
    x = model.mesh.nodes[:, 0]
    return np.isclose(x, x.max())


def tip_rotation_deg(model: Model, u: np.ndarray) -> float:
    """Rotation of the tip face about y: the angle of its deformed z fibres to the z axis."""
    nodes = model.mesh.nodes
    tip = tip_nodes(model)
    z = nodes[tip, 2]
    top, bottom = tip & np.isclose(nodes[:, 2], z.max()), tip & np.isclose(nodes[:, 2], z.min())
    d = (nodes[top] + u[top]).mean(axis=0) - (nodes[bottom] + u[bottom]).mean(axis=0)
    return float(np.degrees(np.arctan2(abs(d[0]), d[2])))


# ------------------------------------------------------------------------------------------ runs
@dataclasses.dataclass
class Run:
    """One model + boundary, solved in float32 and in a float64 reference."""

    case: str
    model: Model
    boundary: object
    steps: int
    corotational: bool
    params: dict = dataclasses.field(default_factory=dict)
    element: str = "hex8"
    max_iterations: int | None = None  #: float32 (and float64 when ``cap_reference``) PCG cap
    cap_reference: bool = False
    beam_tip: float | None = None  #: beam-theory tip deflection (z) [m]
    fine: Run | None = None  #: a finer model whose float64 solve is the fine reference
    extra: dict = dataclasses.field(default_factory=dict)  #: more SolverSettings fields (e.g. halving)
    probe: str = "tip"  #: "tip": mean z displacement of the xmax face; None: no tip


def simulate(model, boundary, settings, steps: int, device: str) -> dict:
    """Run ``steps`` steps; per-step stats, the final displacement and the harness's own prescribed work."""
    sim = Simulation(model, boundary, settings, device=device)
    free = np.asarray(boundary.free_mask, dtype=np.float64)
    prescribed = free == 0.0
    track_reactions = len(boundary.target_curves) > 0
    stats, reaction_work = [], 0.0
    u_old = sim.displacement()
    r_old = np.zeros_like(u_old)
    t0 = time.perf_counter()
    for _ in range(steps):
        st = sim.step()
        stats.append(st)
        if track_reactions:
            u = sim.displacement()
            f_int = sim.f_int.numpy().astype(np.float64)
            r = np.where(prescribed, f_int - boundary.forces_at(st.time), 0.0)
            reaction_work += float(0.5 * np.sum((r_old + r) * (u - u_old) * prescribed))
            u_old, r_old = u, r
        if not (np.isfinite(st.elastic_energy) and np.isfinite(st.residual)):
            break
    wall = time.perf_counter() - t0
    return {
        "stats": stats,
        "u": sim.displacement(),
        "wall_s": wall,
        "reaction_work": reaction_work,
        "t_end": stats[-1].time if stats else 0.0,
    }


def true_residual(model, boundary, u: np.ndarray, t: float, corotational: bool, device: str) -> float | None:
    """||P (f_ext(t) - f_int(u))|| / ||P f_ext(t)|| in float64 (by the reaction norm when nothing is loaded)."""
    settings, _ = make_settings(
        analysis="static",
        corotational=corotational,
        dt=1.0,
        steps=1,
        precision="float64",
        tolerance=REF_TOLERANCE,
        max_iterations=1,
    )
    if not np.all(np.isfinite(u)):
        return None
    sim = Simulation(model, boundary, settings, device=device)
    sim.set_state(u=u)
    f_int = sim.f_int.numpy().astype(np.float64)
    f_ext = boundary.forces_at(t)
    free = np.asarray(boundary.free_mask, dtype=np.float64)
    r = free * (f_ext - f_int)
    scale = max(float(np.linalg.norm(free * f_ext)), float(np.linalg.norm((1.0 - free) * (f_int - f_ext))), 1e-300)
    return float(np.linalg.norm(r) / scale)


def rel(a, b) -> float | None:
    if a is None or b is None or not np.isfinite(a) or b == 0:
        return None
    return float((a - b) / b)  # signed: > 0 when a is larger in the direction of b


def summarise(run: Run, precision: str, out: dict, settings: SolverSettings, device: str) -> dict:
    model, stats, u = run.model, out["stats"], out["u"]
    nodes = model.mesh.nodes
    size = float(np.max(nodes.max(axis=0) - nodes.min(axis=0)))
    conv = [getattr(s, "converged", None) for s in stats]
    fails = [getattr(s, "failure", None) for s in stats]
    last = stats[-1]
    prescribed_code = getattr(last, "prescribed_work", None)
    work_total = last.external_work + (prescribed_code if prescribed_code is not None else out["reaction_work"])
    rec = {
        "case": run.case,
        **run.params,
        "precision": precision,
        "element": run.element,
        "elements": model.mesh.n_elements,
        "dofs": 3 * model.mesh.n_nodes,
        "free_dofs": int(np.asarray(run.boundary.free_mask).sum()),
        "steps": run.steps,
        "steps_done": len(stats),
        "corotational": run.corotational,
        "tolerance": settings.tolerance,
        "max_iterations": settings.max_iterations,
        "nonlinear_iterations_max": settings.nonlinear_iterations,
        "cg_iterations": [int(s.cg_iterations) for s in stats],
        "cg_iterations_total": int(sum(s.cg_iterations for s in stats)),
        "nonlinear_iterations": [int(s.nonlinear_iterations) for s in stats],
        "converged": None if any(c is None for c in conv) else bool(all(conv)),
        "converged_steps": None if any(c is None for c in conv) else [bool(c) for c in conv],
        "failure": next((f for f in fails if f), "") if all(f is not None for f in fails) else None,
        "residual": float(last.residual),
        "residual_max": float(max(s.residual for s in stats)),
        "residual_above_tolerance": bool(max(s.residual for s in stats) > settings.tolerance),
        "true_residual": true_residual(model, run.boundary, u, out["t_end"], run.corotational, device),
        "max_u_over_size": float(np.max(np.linalg.norm(u, axis=1)) / size) if np.all(np.isfinite(u)) else None,
        "elastic_energy": float(last.elastic_energy),
        "external_work": float(last.external_work),
        "prescribed_work": None if prescribed_code is None else float(prescribed_code),
        "prescribed_work_harness": out["reaction_work"],
        "energy_over_work": float(last.elastic_energy / work_total) if work_total else None,
        "time_per_step_s": float(np.median([s.wall_s for s in stats])),
        "wall_s": out["wall_s"],
    }
    if run.probe == "tip":
        tip = tip_nodes(model)
        rec["tip_deflection"] = float(u[tip, 2].mean())
        rec["tip_rotation_deg"] = tip_rotation_deg(model, u) if run.corotational else None
        rec["beam_tip_deflection"] = run.beam_tip
        rec["beam_tip_rel_error"] = rel(rec["tip_deflection"], run.beam_tip)
    return rec


_FINE: dict = {}  #: id(fine Run) -> its float64 tip deflection (shared by the runs that name it)


def solve_run(run: Run, device: str, f32_tol: float, f32_maxit: int, ref_maxit: int, log) -> list[dict]:
    """The float64 reference, then float32; one record each (a raising solve records its exception)."""
    records, ref_u = [], None
    model = with_element(run.model, run.element)
    if model is None:
        return [
            dict(
                case=run.case,
                **run.params,
                precision=p,
                element=run.element,
                converged=None,
                failure=f"skipped: no element '{run.element}' in this code (Model has no element field)",
                elements=run.model.mesh.n_elements,
                dofs=3 * run.model.mesh.n_nodes,
            )
            for p in ("float64", "float32")
        ]
    run = dataclasses.replace(run, model=model)
    fine_tip = _FINE.get(id(run.fine))
    if run.fine is not None and id(run.fine) not in _FINE:
        _FINE[id(run.fine)] = None
        try:
            fm = with_element(run.fine.model, run.fine.element) or run.fine.model
            fs, _ = make_settings(
                analysis="static",
                corotational=run.corotational,
                dt=1.0 / run.steps,
                steps=run.steps,
                precision="float64",
                tolerance=REF_TOLERANCE,
                max_iterations=ref_maxit,
                device=device,
            )
            fo = simulate(fm, run.fine.boundary, fs, run.steps, device)
            fine_tip = _FINE[id(run.fine)] = float(fo["u"][tip_nodes(fm), 2].mean())
            log(
                f"    fine reference {run.fine.element} {fm.mesh.n_elements} elements: "
                f"{[s.cg_iterations for s in fo['stats']]} CG, {fo['wall_s']:.1f} s, residual "
                f"{fo['stats'][-1].residual:.1e}"
            )
        except Exception as exc:
            log(f"    fine reference failed: {type(exc).__name__}: {exc}")
    for precision in ("float64", "float32"):
        t0 = time.perf_counter()
        ref = precision == "float64"
        maxit = (
            run.max_iterations
            if run.max_iterations is not None and (not ref or run.cap_reference)
            else (ref_maxit if ref else f32_maxit)
        )
        settings, dropped = make_settings(
            analysis="static",
            corotational=run.corotational,
            dt=1.0 / run.steps,
            steps=run.steps,
            precision=precision,
            tolerance=REF_TOLERANCE if ref else f32_tol,
            max_iterations=maxit,
            device=device,
            **run.extra,
        )
        try:
            out = simulate(model, run.boundary, settings, run.steps, device)
            rec = summarise(run, precision, out, settings, device)
            if dropped:
                rec["settings_not_in_code"] = dropped
            if ref:
                ref_u = out["u"]
                rec["tip_rel_error"], rec["rel_l2_error"] = 0.0, 0.0
            elif ref_u is not None:
                u = out["u"]
                rec["rel_l2_error"] = float(np.linalg.norm(u - ref_u) / np.linalg.norm(ref_u))
                if run.probe == "tip":
                    rec["tip_rel_error"] = rel(rec["tip_deflection"], float(ref_u[tip_nodes(model), 2].mean()))
            if run.probe == "tip":
                rec["fine_tip_deflection"] = fine_tip
                rec["fine_tip_rel_error"] = rel(rec["tip_deflection"], fine_tip)
                rec["fine_reference"] = (
                    f"float64 {run.fine.element} {run.fine.model.mesh.n_elements} elements"
                    if run.fine is not None
                    else None
                )
        except Exception as exc:
            rec = dict(
                case=run.case,
                **run.params,
                precision=precision,
                element=run.element,
                elements=model.mesh.n_elements,
                dofs=3 * model.mesh.n_nodes,
                converged=None,
                failure=f"exception: {type(exc).__name__}: {exc}",
            )
            log(traceback.format_exc(limit=3))
        rec["run_wall_s"] = time.perf_counter() - t0
        records.append(rec)
        log(
            f"  {run.case} {run.params} {precision} {run.element}: {rec.get('cg_iterations')} CG, "
            f"converged {rec.get('converged')}, tip err {fmt(rec.get('tip_rel_error'), '%')}, "
            f"{rec['run_wall_s']:.1f} s"
        )
    return records


# ------------------------------------------------------------------------------------------ cases
def case_cantilever(args) -> list[Run]:
    runs = []
    for n in (10, 20, 40, 80, 160):
        if n > args.max_n:
            continue
        m = beam_model((n, max(n // 10, 1), max(n // 10, 1)))
        t = traction_for(TIP_DEFLECTION)
        runs.append(
            Run(
                "cantilever",
                m,
                cantilever_boundary(m, t, 1.0),
                1,
                False,
                params={"shape": f"{n}x{max(n // 10, 1)}x{max(n // 10, 1)}"},
                beam_tip=timoshenko_tip(t),
            )
        )
    return runs


def case_two_material(args) -> list[Run]:
    runs = []
    for contrast in (1e3, 1e6):
        index = np.zeros((40, 4, 4), dtype=np.int32)
        index[20:] = 1  # the loaded half is soft
        m = beam_model((40, 4, 4), (index, [E, E / contrast]))
        t = traction_for(TIP_DEFLECTION) / contrast
        runs.append(
            Run(
                "two_material",
                m,
                cantilever_boundary(m, t, 1.0),
                1,
                False,
                params={"contrast": contrast, "layout": "tip half soft"},
            )
        )
    return runs


def case_stiff_layer(args) -> list[Run]:
    runs = []
    for layout in ("x-layer at mid-span", "top skin"):
        index = np.zeros((40, 4, 4), dtype=np.int32)
        if layout.startswith("x"):
            index[20] = 1
        else:
            index[:, :, -1] = 1
        m = beam_model((40, 4, 4), (index, [E, 1e4 * E]))
        t = traction_for(TIP_DEFLECTION) * (1e2 if layout == "top skin" else 1.0)
        runs.append(
            Run("stiff_layer", m, cantilever_boundary(m, t, 1.0), 1, False, params={"contrast": 1e4, "layout": layout})
        )
    return runs


def case_nu(args) -> list[Run]:
    runs = []
    bbar = has_field(Model, "element")
    for nu in (0.45, 0.49, 0.499):
        t = traction_for(TIP_DEFLECTION, nu=nu)
        fine = None
        if not args.no_fine:
            fm = beam_model((80, 8, 8), nu=nu)
            fine = Run(
                "nu-fine", fm, cantilever_boundary(fm, t, 1.0), 1, False, element="hex8-bbar" if bbar else "hex8"
            )
        for element in ("hex8", "hex8-bbar"):
            m = beam_model((40, 4, 4), nu=nu)
            runs.append(
                Run(
                    "nu",
                    m,
                    cantilever_boundary(m, t, 1.0),
                    1,
                    False,
                    params={"nu": nu},
                    element=element,
                    beam_tip=timoshenko_tip(t, nu=nu),
                    fine=fine,
                )
            )
    return runs


def case_capped(args) -> list[Run]:
    m = beam_model((40, 4, 4))
    t = traction_for(TIP_DEFLECTION)
    return [
        Run(
            "capped",
            m,
            cantilever_boundary(m, t, 1.0),
            1,
            False,
            params={"cap": 5},
            max_iterations=5,
            cap_reference=True,
            beam_tip=timoshenko_tip(t),
        )
    ]


def case_corotational(args) -> list[Run]:
    m = beam_model((40, 4, 4))
    P = COROT_ALPHA * E * (H**4 / 12.0) / L**2
    steps = 10
    rb = cantilever_boundary(m, -P / (H * H), 1.0)  # dt = 1 / steps: the ramp reaches full load at step 10
    angle, _, drop = elastica(COROT_ALPHA)
    # the default fixed-point budget (10 per load step), a larger one, and load-step halving where the code has it
    variants = [{"nonlinear_iterations": SolverSettings().nonlinear_iterations}, {"nonlinear_iterations": 50}]
    if has_field(SolverSettings, "load_step_halving"):
        variants.append({"nonlinear_iterations": SolverSettings().nonlinear_iterations, "load_step_halving": 4})
    if has_field(SolverSettings, "anderson_depth"):  # the plain fixed point, for comparison
        variants = [dict(v, anderson_depth=0) for v in variants] + [
            {"nonlinear_iterations": SolverSettings().nonlinear_iterations}
        ]
    return [
        Run(
            "corotational",
            m,
            rb,
            steps,
            True,
            params={
                "alpha": COROT_ALPHA,
                "elastica_deg": round(angle, 2),
                "nonlinear_iterations_max": v["nonlinear_iterations"],
                **{k: x for k, x in v.items() if k != "nonlinear_iterations"},
            },
            beam_tip=-drop * L,
            extra=v,
        )
        for v in variants
    ]


MNI_TABLE = (
    "label,name,E,nu,density,role\n1,grey matter,5.0e4,0.45,1040,\n2,white matter,1.0e9,0.45,1040,\n"
    "3,CSF,1.0e3,0.45,1007,\n"
)


def case_mni152(args) -> list[Run]:
    from pipeline import api
    from pipeline.scene import load_scene
    from simulate.model import read_model
    from workflows import mni152

    with tempfile.TemporaryDirectory(prefix="hard_cases_mni152_") as tmp:
        return _mni152_runs(args, Path(tmp), api, load_scene, read_model, mni152)


def _mni152_runs(args, work: Path, api, load_scene, read_model, mni152) -> list[Run]:
    tissues = ROOT / "workflows" / "data" / "mni152_tissues.nii.gz"
    if not tissues.is_file():
        tissues = mni152.build(work / "mni152_tissues.nii.gz")
    (work / "tissues.csv").write_text(MNI_TABLE)
    text = (ROOT / "workflows" / "scenes" / "mni152.yaml").read_text()
    spacing = args.mni_spacing
    text = (
        text.replace("../data/mni152_tissues.nii.gz", str(tissues))
        .replace("../tables/mni152_tissues.csv", str(work / "tissues.csv"))
        .replace("spacing: 4}", f"spacing: {spacing}, unit: m}}")
        .replace("device: auto", f"device: {args.device}")
    )
    (work / "scene.yaml").write_text(text)
    scene = load_scene(work / "scene.yaml")
    quiet = lambda s: None  # noqa: E731
    api.preprocess_stage(scene, work, log=quiet)
    api.mesh_stage(scene, work, log=quiet)
    model = read_model(work / "model.h5")
    rb = resolve(model.mesh, scene.boundary, model.lumped_mass())
    s = scene.solver
    return [
        Run(
            "mni152",
            model,
            rb,
            s.steps,
            s.corotational,
            params={"spacing_m": spacing, "materials": "GM 5e4, WM 1e9, CSF 1e3 Pa"},
            probe=None,
        )
    ]


CASES = {
    "cantilever": case_cantilever,
    "two_material": case_two_material,
    "stiff_layer": case_stiff_layer,
    "nu": case_nu,
    "capped": case_capped,
    "corotational": case_corotational,
    "mni152": case_mni152,
}


# ------------------------------------------------------------------------------------------ output
def fmt(x, kind="g") -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return str(x)
    if kind == "%":
        return f"{100 * x:+.3g}%"
    if kind == "e":
        return f"{x:.1e}"
    if kind == "ms":
        return f"{1e3 * x:.1f}"
    return f"{x:.3g}"


def describe(rec: dict) -> str:
    keys = [
        k
        for k in (
            "shape",
            "contrast",
            "layout",
            "nu",
            "cap",
            "alpha",
            "nonlinear_iterations_max",
            "load_step_halving",
            "anderson_depth",
            "spacing_m",
        )
        if k in rec and (k != "nonlinear_iterations_max" or rec["case"] == "corotational")
    ]
    return rec["case"] + (" " + ", ".join(f"{k}={rec[k]}" for k in keys) if keys else "")


def harness_flags(r: dict) -> str:
    """What the harness sees wrong whatever the code reports: a PCG residual above its tolerance, a static
    fixed point stopped by its iteration cap, a true residual 10x the tolerance, energy and work apart by
    more than 1%, a displacement larger than the body."""
    if "cg_iterations_per_step" not in r:
        return "-"
    flags = []
    if r.get("residual_above_tolerance"):
        flags.append("PCG res>tol")
    if r.get("corotational") and any(n >= r["nonlinear_iterations_max"] for n in r["nonlinear_iterations"]):
        flags.append("fixed-point cap")
    if r.get("true_residual") is None or r["true_residual"] > 10 * r["tolerance"]:
        flags.append(f"true res {fmt(r.get('true_residual'), 'e')}")
    ew = r.get("energy_over_work")
    if ew is not None and abs(ew - 1.0) > 0.01:
        flags.append(f"energy/work {ew:.3g}")
    if r.get("max_u_over_size") is None or r["max_u_over_size"] > 1.0:
        flags.append("max|u|>size")
    return ", ".join(flags) or "ok"


def iterations_text(its) -> str:
    if not its:
        return "-"
    return str(its[0]) if len(its) == 1 else f"{sum(its)} ({min(its)}-{max(its)}/step)"


def markdown(records: list[dict]) -> str:
    head = (
        "| case | precision | element | elements | CG iterations | converged | failure | harness flags "
        "| residual (PCG / true) "
        "| tip err vs f64 | ‖u−u64‖/‖u64‖ | tip err vs beam / fine | max‖u‖/size | energy/work | ms/step |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in records:
        ref_err = (
            r.get("fine_tip_rel_error") if r.get("fine_tip_rel_error") is not None else r.get("beam_tip_rel_error")
        )
        ref_kind = "fine" if r.get("fine_tip_rel_error") is not None else ("beam" if ref_err is not None else "")
        fail = r.get("failure") or ""
        fail = fail if len(fail) <= 60 else fail[:57] + "..."
        lines.append(
            f"| {describe(r)} | {r['precision']} | {r.get('element', '')} | {r.get('elements', '-')} "
            f"| {iterations_text(r.get('cg_iterations_per_step'))} | {fmt(r.get('converged'))} "
            f"| {fail.replace('|', '/')} "
            f"| {harness_flags(r)} "
            f"| {fmt(r.get('residual'), 'e')} / {fmt(r.get('true_residual'), 'e')} "
            f"| {fmt(r.get('tip_rel_error'), '%')} | {fmt(r.get('error'), 'e')} "
            f"| {fmt(ref_err, '%')}{' ' + ref_kind if ref_kind else ''} | {fmt(r.get('max_u_over_size'))} "
            f"| {fmt(r.get('energy_over_work'))} | {fmt(r.get('time_per_step_s'), 'ms')} |"
        )
    return "\n".join(lines)


def to_record(r: dict, device: str, command: str, date: str, commit: str | None) -> dict:
    """A run's harness record in the schema of benchmarks/records.py: its CG iterations per step as
    ``cg_iterations_per_step``, their total as ``iterations``, ||u - u64|| / ||u64|| as ``error``, 1 / the
    median time per step as ``steps_per_s``; then the harness flags."""
    r = dict(r)
    per_step = r.pop("cg_iterations", None)
    t = r.get("time_per_step_s")
    rec = record(
        "hard_cases",
        device=device,
        elements=r.pop("elements", None),
        dofs=r.pop("dofs", None),
        steps_per_s=1.0 / t if t else None,
        iterations=r.pop("cg_iterations_total", None),
        error=r.pop("rel_l2_error", None),
        error_measure="rel_l2_u_vs_float64_ref",
        peak_memory_bytes=None,
        command=command,
        date=date,
        commit=commit,
        **({} if per_step is None else {"cg_iterations_per_step": per_step}),
        **r,
    )
    rec["harness_flags"] = harness_flags(rec)
    return rec


def warm_up(device: str) -> None:
    """Load every kernel of both precisions once, so that the first timed step compiles nothing."""
    m = beam_model((2, 1, 1))
    rb = cantilever_boundary(m, -1.0, 1.0)
    for precision in ("float32", "float64"):
        for corot in (False, True):
            s, _ = make_settings(
                analysis="static", corotational=corot, dt=1.0, steps=1, precision=precision, device=device
            )
            Simulation(m, rb, s, device=device).step()
    true_residual(m, rb, np.zeros((m.mesh.n_nodes, 3)), 1.0, True, device)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="*", default=list(ALL_CASES), choices=ALL_CASES)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--max-n", type=int, default=160, help="cantilever: largest n (n x n/10 x n/10)")
    p.add_argument("--tolerance", type=float, default=F32_TOLERANCE, help="float32 PCG tolerance")
    p.add_argument(
        "--max-iterations", type=int, default=SolverSettings().max_iterations, help="float32 PCG iterations per solve"
    )
    p.add_argument("--ref-max-iterations", type=int, default=50000, help="float64 reference PCG iterations")
    p.add_argument("--no-fine", action="store_true", help="nu: skip the 80 x 8 x 8 float64 fine reference")
    p.add_argument("--mni-spacing", type=float, default=0.010, help="mni152: resample spacing [m]")
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    p.add_argument("--md", type=Path, default=None, help="also write the Markdown table here")
    p.add_argument(
        "--table-from",
        type=Path,
        default=None,
        help="only print the Markdown table of the hard_cases records in this JSONL file",
    )
    args = p.parse_args(argv)
    if args.table_from:
        import json

        from benchmarks.convert_records import convert

        rows = [convert(json.loads(line)) for line in args.table_from.read_text().splitlines() if line.strip()]
        print(markdown([r for r in rows if r["name"] == "hard_cases"]))
        return 0
    if args.device == "cuda" and not wp.is_cuda_available():
        print("bench_hard_cases: no CUDA device here", file=sys.stderr)
        return 2
    device = "cuda:0" if args.device == "cuda" else "cpu"
    command = command_line("benchmarks.bench_hard_cases", argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    warm_up(device)
    date, commit = utc_now(), git_commit()
    stamp = dict(device=device, command=command, date=date, commit=commit)
    records, case_times = [], {}
    for name in args.cases:
        t0 = time.perf_counter()
        log(f"case {name}")
        try:
            runs = CASES[name](args)
        except Exception as exc:
            log(traceback.format_exc(limit=4))
            runs = []
            rec = {
                "case": name,
                "precision": "-",
                "element": "-",
                "converged": None,
                "failure": f"case set-up raised {type(exc).__name__}: {exc}",
            }
            rec = to_record(rec, **stamp)
            records.append(rec)
            append_records(args.out, [rec])
        for run in runs:
            recs = solve_run(run, device, args.tolerance, args.max_iterations, args.ref_max_iterations, log)
            recs = [to_record(r, **stamp) for r in recs]
            append_records(args.out, recs)
            records.extend(recs)
        case_times[name] = time.perf_counter() - t0
        log(f"case {name}: {case_times[name]:.1f} s")
    table = markdown(records)
    timing = "\n".join(f"- {k}: {v:.1f} s" for k, v in case_times.items())
    text = (
        f"hard cases, commit {commit}, {device} ({records[0]['device_name'] if records else '-'}), {date}; "
        f"float32 tolerance {args.tolerance:g}, max_iterations {args.max_iterations}; float64 reference "
        f"tolerance {REF_TOLERANCE:g}\n\n{table}\n\nwall time per case:\n{timing}\n"
    )
    print(text)
    if args.md:
        args.md.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
