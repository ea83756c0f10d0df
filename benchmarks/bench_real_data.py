"""Real data: the MNI152 tissue segmentation (GM / WM / CSF) at stiffness contrast 1e6, octree, static
co-rotational indentation, solved with each preconditioner in float32 and float64 (issue 13, target
"Real data").

    python -m benchmarks.bench_real_data --mesh-only --spacing-mm 3 2.5 2      # element counts only
    python -m benchmarks.bench_real_data --spacing-mm 3 --preconditioner multigrid
    timeout 1200 python -m benchmarks.bench_real_data --spacing-mm 3 --preconditioner jacobi \\
        --run-time-limit-s 550

The model is built through the pipeline's own stages (as bench_hard_cases' mni152 case: load_scene,
api.preprocess_stage, api.mesh_stage, read_model, resolve) from workflows/scenes/mni152.yaml with:
the material table GM 5e4, WM 1e9, CSF 1e3 Pa (contrast 1e6; nu 0.45), ``mesh: {max_level: L, element:
hex8-bbar}`` (``--max-level``), and ``resample: {spacing: S, unit: mm}`` (``--spacing-mm``; the templates are
1 mm). Its boundary conditions and solver section are the scene's: base fixed, a 5 mm indenter on the vertex,
static co-rotational, 2 load steps; the tolerance is the scene default of each precision
(pipeline.scene.DEFAULT_TOLERANCE: float32 1e-6, float64 1e-8), ``max_iterations`` ``--max-iterations``
(20000), ``on_failure: continue`` (a failed step is recorded and the run goes on).

Runs: every ``--preconditioner`` (default: each of simulate.settings.PRECONDITIONERS, multigrid first)
times every ``--precision`` (default float64, float32). The float64 multigrid run is the reference. Every
run's displacement after its last finished load step is saved in ``--u-dir`` (default
<tmp>/hexcut_real_data), so that runs in another process (e.g. the Jacobi runs in the background) compare
against the same reference; ``--collect A.jsonl B.jsonl`` fills in the error of records written before the
reference existed and appends them to ``--out``.

Per run one record (benchmarks/records.py, name "real_data"): elements, dofs, the multigrid hierarchy's
nodes per level, per load step converged / failure / CG iterations / fixed-point iterations / PCG residual
/ wall time, every linear solve's (iterations, residual, reason) (the bench watches ``_solve_linear`` and
``PCG._advance`` from outside; the solver code is unchanged), the setup time (Simulation construction, the
hierarchy included), steps/s (1 / the median step time), ``iterations`` (CG iterations of the run in all),
``error`` = ||u - u_ref|| / ||u_ref|| against the float64 multigrid run (None where the two did not finish
the same number of load steps). A run stopped by ``--run-time-limit-s`` (SIGALRM) or by SIGTERM (e.g.
``timeout``) is recorded with the load steps it finished, the solves of the unfinished one, and failure
"time_limit: ..." / "terminated: ...". A Markdown table is printed (and written to ``--md``).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from benchmarks.records import append_records, command_line, git_commit, load_records, record, utc_now

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
os.environ.setdefault("WARP_CACHE_PATH", str(ROOT / ".warp-cache"))

import warp as wp  # noqa: E402

wp.config.quiet = True
wp.config.log_level = wp.LOG_WARNING

from pipeline import api  # noqa: E402
from pipeline.scene import DEFAULT_TOLERANCE, load_scene  # noqa: E402
from simulate.boundary import resolve  # noqa: E402
from simulate.kernels import pcg as pcg_module  # noqa: E402
from simulate.model import read_model  # noqa: E402
from simulate.settings import PRECISIONS, PRECONDITIONERS  # noqa: E402

try:
    from simulate.settings import MULTIGRID_SMOOTHING
except ImportError:  # older code: no choice
    MULTIGRID_SMOOTHING = ("auto",)
try:
    from simulate.settings import MULTIGRID_COARSE
except ImportError:  # older code: Galerkin only
    MULTIGRID_COARSE = ("galerkin",)
from simulate.simulation import Simulation, init_warp  # noqa: E402

SCENE = ROOT / "workflows" / "scenes" / "mni152.yaml"
TISSUES = ROOT / "workflows" / "data" / "mni152_tissues.nii.gz"
#: contrast 1e6 (bench_hard_cases.MNI_TABLE): white matter stands in for bone among soft tissue
TABLE = (
    "label,name,E,nu,density,role\n1,grey matter,5.0e4,0.45,1040,\n2,white matter,1.0e9,0.45,1040,\n"
    "3,CSF,1.0e3,0.45,1007,\n"
)
MATERIALS = "GM 5e4, WM 1e9, CSF 1e3 Pa (nu 0.45)"
REFERENCE = ("multigrid", "float64")
WARM_UP_SPACING_MM = 8.0


class Stopped(Exception):
    """A run stopped from outside: its time limit (SIGALRM) or SIGTERM."""

    def __init__(self, kind: str):
        super().__init__(kind)
        self.kind = kind


class Progress:
    """Watches the PCG from outside (the bench wraps ``PCG._advance`` and the run's ``_solve_linear``; the
    solver code is unchanged): CG iterations so far, a line every ``every_s`` seconds, and every linear solve's
    iterations, residual and reason (one per fixed-point iteration of a static co-rotational load step)."""

    def __init__(self, every_s: float, log):
        self.every_s, self.log = every_s, log
        self.iterations = 0
        self.solves: list[tuple[int, float, str]] = []
        self.t0 = self.last = time.perf_counter()

    def reset(self) -> None:
        self.iterations = 0
        self.solves = []
        self.t0 = self.last = time.perf_counter()

    def install(self) -> None:
        advance = pcg_module.PCG._advance
        progress = self

        def watched(pcg, apply, precond, x, count, replay):
            advance(pcg, apply, precond, x, count, replay)
            progress.iterations += count
            now = time.perf_counter()
            if progress.every_s > 0 and now - progress.last >= progress.every_s:
                progress.last = now
                st = pcg.state.numpy()
                rr, bb = float(st[pcg_module._RR]), float(st[pcg_module._BB])
                shown = np.sqrt(rr / bb) if bb > 0 else np.sqrt(rr)  # solve_reliable: |r| / |r at its start|
                progress.log(
                    f"      ... {progress.iterations} CG iterations in this run, {now - progress.t0:.0f} s, "
                    f"PCG's |r| {shown:.1e} ({getattr(pcg.k.vec3._wp_scalar_type_, '__name__', '?')})"
                )

        pcg_module.PCG._advance = watched

    def watch(self, sim) -> None:
        solve = sim._solve_linear
        progress = self

        def watched(b, y):
            res = solve(b, y)
            progress.solves.append((int(res.iterations), float(res.residual), str(res.reason)))
            progress.log(
                f"      solve {len(progress.solves)}: {res.iterations} CG, residual {res.residual:.2e}, {res.reason} "
                f"({time.perf_counter() - progress.t0:.0f} s into the run)"
            )
            return res

        sim._solve_linear = watched


def _on_alarm(signum, frame):
    raise Stopped("time_limit")


def _on_term(signum, frame):
    raise Stopped("terminated")


# ------------------------------------------------------------------------------------------ model
def build(spacing_mm: float, max_level: int, work: Path, log):
    """(model, resolved boundary, scene, seconds per stage) of the MNI152 scene at this spacing and level,
    through the pipeline's stages in ``work``."""
    tissues = TISSUES
    if not tissues.is_file():
        from workflows import mni152

        tissues = mni152.build(work / "mni152_tissues.nii.gz")
    (work / "tissues.csv").write_text(TABLE)
    data = yaml.safe_load(SCENE.read_text())
    data["volume"]["path"] = str(tissues)
    data["materials"] = str(work / "tissues.csv")
    ops = []
    for op in data["preprocess"]:
        if isinstance(op, dict) and "resample" in op:
            op = {"resample": {"spacing": float(spacing_mm), "unit": "mm"}}
        ops.append(op)
    data["preprocess"] = ops
    data["mesh"] = {**(data.get("mesh") or {}), "max_level": int(max_level), "element": "hex8-bbar"}
    (work / "scene.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    scene = load_scene(work / "scene.yaml")
    quiet = lambda s: None  # noqa: E731
    times = {}
    t0 = time.perf_counter()
    api.preprocess_stage(scene, work, log=quiet)
    times["preprocess_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    api.mesh_stage(scene, work, log=quiet)
    times["mesh_s"] = time.perf_counter() - t0
    model = read_model(work / "model.h5")
    rb = resolve(model.mesh, scene.boundary, model.lumped_mass())
    return model, rb, scene, times


def model_dir(models: Path, spacing_mm: float, max_level: int) -> Path:
    return models / f"mni152_{spacing_mm:g}mm_L{max_level}"


def built(spacing_mm: float, max_level: int, models: Path | None, log):
    """build()'s answer, from ``models`` when given: built there once (model.h5 and scene.yaml of the stages),
    read back afterwards, so that a machine without the preprocessing packages (the GPU machine) runs the
    models built here (``--models DIR --mesh-only`` builds them)."""
    if models is None:
        with tempfile.TemporaryDirectory(prefix="real_data_") as tmp:
            return build(spacing_mm, max_level, Path(tmp), log)
    work = model_dir(models, spacing_mm, max_level).resolve()
    if not (work / "model.h5").is_file():
        work.mkdir(parents=True, exist_ok=True)
        return build(spacing_mm, max_level, work, log)
    # the scene as built, its paths moved to this machine's (the volume is not read again: model.h5 holds the mesh)
    data = yaml.safe_load((work / "scene.yaml").read_text())
    data["materials"] = str(work / "tissues.csv")
    data["volume"]["path"] = str(TISSUES if TISSUES.is_file() else work / "volume.h5")
    (work / "scene_here.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    scene = load_scene(work / "scene_here.yaml")
    model = read_model(work / "model.h5")
    return model, resolve(model.mesh, scene.boundary, model.lumped_mass()), scene, {"mesh_s": 0.0}


def settings_for(scene, preconditioner: str, precision: str, max_iterations: int, device: str, smoothing=None,
                 coarse=None):
    extra = {}
    fields = {f.name for f in dataclasses.fields(scene.solver)}
    if smoothing is not None and "multigrid_smoothing" in fields:
        extra["multigrid_smoothing"] = smoothing
    if coarse is not None and "multigrid_coarse" in fields:
        extra["multigrid_coarse"] = coarse
    return dataclasses.replace(
        scene.solver,
        precision=precision,
        tolerance=DEFAULT_TOLERANCE[precision],
        preconditioner=preconditioner,
        max_iterations=max_iterations,
        on_failure="continue",
        device=device,
        **extra,
    )


def peak_rss_bytes() -> int:
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024  # Linux: kB


# ------------------------------------------------------------------------------------------ runs
def run_one(model, rb, settings, steps: int, device: str, time_limit_s: float, progress: Progress, log) -> dict:
    """One run: Simulation construction (timed), ``steps`` steps; what it did, and its displacement."""
    out = {"stats": [], "setup_s": None, "stopped": "", "levels": None, "notes": [], "u": None, "solves": []}
    progress.reset()
    t_start = time.perf_counter()
    if time_limit_s > 0:
        signal.setitimer(signal.ITIMER_REAL, time_limit_s)
    sim = None
    try:
        t0 = time.perf_counter()
        sim = Simulation(model, rb, settings, device=device)
        wp.synchronize_device(device)
        out["setup_s"] = time.perf_counter() - t0
        if sim.hierarchy is not None:
            out["levels"] = [int(n) for n in sim.hierarchy.level_nodes()]
            smoothing = getattr(sim.hierarchy, "smoothing", None)  # geometric multigrid: omega per transfer
            out["smoothing"] = None if smoothing is None else [float(w) for w in smoothing]
        log(f"    setup {out['setup_s']:.2f} s" + (f", hierarchy nodes {out['levels']}" if out["levels"] else ""))
        progress.watch(sim)
        for _ in range(steps):
            first = len(progress.solves)
            st = sim.step()
            out["stats"].append(st)
            out["solves"].append(progress.solves[first:])
            out["u"] = sim.displacement().astype(np.float64)  # the state after the last finished step
            log(f"      solves (iterations, residual, reason): {out['solves'][-1]}")
            log(
                f"    step {st.step}: {st.cg_iterations} CG, {st.nonlinear_iterations} fixed-point, "
                f"{st.wall_s:.2f} s, residual {st.residual:.2e}, "
                + ("converged" if st.converged else f"FAILED ({st.failure})")
            )
    except Stopped as exc:
        elapsed = time.perf_counter() - t_start
        where = "in set-up" if out["setup_s"] is None else f"in load step {len(out['stats']) + 1}"
        done = sum(int(s.cg_iterations) for s in out["stats"])
        out["stopped"] = f"{exc.kind}: stopped {where} after {elapsed:.0f} s" + (
            f", {progress.iterations - done} CG iterations into it" if out["setup_s"] is not None else ""
        )
        out["solves_unfinished_step"] = progress.solves[sum(len(x) for x in out["solves"]) :]
        log(f"    {out['stopped']}")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
    if sim is not None:
        out["notes"] = list(sim.notes)
    out["total_s"] = time.perf_counter() - t_start
    return out


def summarise(out: dict, model, rb, settings, spacing_mm, max_level, build_times, steps) -> dict:
    stats = out["stats"]
    u = out["u"]
    times = [float(s.wall_s) for s in stats]
    conv = [bool(s.converged) for s in stats]
    fails = [s.failure for s in stats]
    done = len(stats) == steps and not out["stopped"]
    failure = next((f for f in fails if f), "") or out["stopped"]
    return {
        "elements": int(model.mesh.n_elements),
        "dofs": 3 * int(model.mesh.n_nodes),
        "free_dofs": int(np.asarray(rb.free_mask).sum()),
        "hanging_nodes": int(model.constraints.count),
        "spacing_mm": float(spacing_mm),
        "max_level": int(max_level),
        "element": "hex8-bbar",
        "materials": MATERIALS,
        "contrast": 1e6,
        "preconditioner": settings.preconditioner,
        "precision": settings.precision,
        "tolerance": float(settings.tolerance),
        "max_iterations": int(settings.max_iterations),
        "nonlinear_iterations_max": int(settings.nonlinear_iterations),
        "steps": steps,
        "steps_done": len(stats),
        "converged": bool(done and all(conv)),
        "failure": failure,
        "stopped": out["stopped"],
        "converged_per_step": conv,
        "failure_per_step": fails,
        "cg_iterations_per_step": [int(s.cg_iterations) for s in stats],
        "nonlinear_iterations_per_step": [int(s.nonlinear_iterations) for s in stats],
        "residual_per_step": [float(s.residual) for s in stats],
        "refinements_per_step": [int(s.refinements) for s in stats],
        "solves_per_step": [[list(x) for x in step] for step in out["solves"]],
        "solves_unfinished_step": [list(x) for x in out.get("solves_unfinished_step", [])],
        "wall_s_per_step": times,
        "time_per_step_s": float(np.median(times)) if times else None,
        "cg_iterations_total": int(sum(s.cg_iterations for s in stats)),
        "setup_s": out["setup_s"],
        "run_s": out["total_s"],
        "multigrid_level_nodes": out["levels"],
        "multigrid_levels": len(out["levels"]) if out["levels"] else None,
        "multigrid_smoothing": getattr(settings, "multigrid_smoothing", None),
        "prolongation_smoothing": out.get("smoothing"),  #: omega per transfer (0: trilinear), as built
        "max_u_mm": float(1e3 * np.max(np.linalg.norm(u, axis=1))) if u is not None else None,
        "notes": out["notes"],
        **build_times,
    }


def to_record(r: dict, device: str, command: str, date: str, commit) -> dict:
    t = r.get("time_per_step_s")
    r = dict(r)
    return record(
        "real_data",
        device=device,
        elements=r.pop("elements"),
        dofs=r.pop("dofs"),
        steps_per_s=1.0 / t if t else None,
        iterations=r.pop("cg_iterations_total") if r["steps_done"] else None,
        error=r.pop("rel_l2_error", None),
        error_measure="rel_l2_u_vs_float64_multigrid",
        peak_memory_bytes=r.pop("peak_memory_bytes", None),
        command=command,
        date=date,
        commit=commit,
        case="mni152",
        **r,
    )


# ------------------------------------------------------------------------------------------ output
def _g(x, spec="{:.3g}") -> str:
    return "-" if x is None else spec.format(x)


def markdown(records: list[dict]) -> str:
    head = (
        "| spacing | elements | DoFs | preconditioner | precision | MG levels (nodes) | converged | failure "
        "| CG iterations per step | fixed-point its per step | s per step | setup s | steps/s "
        "| ‖u−u_ref‖/‖u_ref‖ |"
    )
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in records:
        levels = r.get("multigrid_level_nodes")
        lv = f"{len(levels)} ({', '.join(str(n) for n in levels)})" if levels else "-"
        its = " + ".join(str(i) for i in r["cg_iterations_per_step"]) or "-"
        nl = " + ".join(str(i) for i in r["nonlinear_iterations_per_step"]) or "-"
        per_step = " / ".join(f"{t:.2f}" for t in r["wall_s_per_step"]) or "-"
        fail = r.get("failure") or ""
        conv = "yes" if r["converged"] else ("no" if r["steps_done"] else "-")
        ref = r.get("reference", False)
        pc = r["preconditioner"]
        omegas = r.get("prolongation_smoothing")
        if omegas is not None:
            pc += " (smoothed P)" if any(w > 0 for w in omegas) else " (trilinear P)"
        lines.append(
            f"| {r['spacing_mm']:g} mm, L{r['max_level']} | {r['elements']:,} | {r['dofs']:,} "
            f"| {pc} | {r['precision']} | {lv} | {conv} | {fail.replace('|', '/') or '-'} "
            f"| {its} | {nl} | {per_step} | {_g(r.get('setup_s'), '{:.2f}')} | {_g(r.get('steps_per_s'))} "
            f"| {'(reference)' if ref else _g(r.get('error'), '{:.1e}')} |"
        )
    return "\n".join(lines)


def warm_up(max_level: int, device: str, preconditioners, precisions, log) -> None:
    """Load every kernel the runs use on a coarse copy of the scene, so that no timed run compiles."""
    with tempfile.TemporaryDirectory(prefix="real_data_warm_") as tmp:
        model, rb, scene, _ = build(WARM_UP_SPACING_MM, max_level, Path(tmp), log)
        for pc in preconditioners:
            for precision in precisions:
                s = settings_for(scene, pc, precision, 200, device)
                sim = Simulation(model, rb, s, device=device)
                sim.step()


def u_path(u_dir: Path, spacing_mm, max_level, preconditioner, precision, smoothing=None, coarse=None) -> Path:
    """Where a run's displacement goes; a geometric-multigrid run with smoothing forced on or off, or with
    rediscretised coarse operators, is named so."""
    tail = f"_smoothing-{smoothing}" if preconditioner == "multigrid" and smoothing not in (None, "auto") else ""
    tail += "_rediscretised" if preconditioner == "multigrid" and coarse == "rediscretised" else ""
    return Path(u_dir) / f"u_{float(spacing_mm):g}mm_L{int(max_level)}_{preconditioner}_{precision}{tail}.npz"


def compare(u_dir: Path, spacing_mm, max_level, preconditioner, precision, smoothing=None,
            coarse=None) -> tuple[float | None, dict]:
    """||u - u_ref|| / ||u_ref|| of this run's saved displacement against the float64 multigrid one (None
    where either is missing, not finite, or they stopped after different numbers of load steps)."""
    ref_file = u_path(u_dir, spacing_mm, max_level, *REFERENCE)
    own_file = u_path(u_dir, spacing_mm, max_level, preconditioner, precision, smoothing, coarse)
    if not ref_file.is_file():
        return None, {"reference_steps_done": None, "reference_converged": None}
    ref = np.load(ref_file)
    info = {"reference_steps_done": int(ref["steps_done"]), "reference_converged": bool(ref["converged"])}
    if not own_file.is_file():
        return None, info
    own = np.load(own_file)
    u, u_ref = own["u"], ref["u"]
    if u.shape != u_ref.shape or int(own["steps_done"]) != int(ref["steps_done"]) or not np.all(np.isfinite(u)):
        return None, info
    return float(np.linalg.norm(u - u_ref) / max(float(np.linalg.norm(u_ref)), 1e-300)), info


def run_all(args, device, command, date, commit, progress, records, log) -> None:
    runs = [(pc, pr) for pc in args.preconditioner for pr in args.precision]
    if REFERENCE in runs:  # the reference first: the others compare against it
        runs.remove(REFERENCE)
        runs.insert(0, REFERENCE)
    if not args.no_warm_up:
        t0 = time.perf_counter()
        warm_up(args.max_level, device, args.preconditioner, args.precision, log)
        log(f"warm-up: {time.perf_counter() - t0:.1f} s")
    for sp in args.spacing_mm:
        model, rb, scene, build_times = built(sp, args.max_level, args.models, log)
        log(
            f"mni152 at {sp:g} mm, octree L{args.max_level}: {model.mesh.n_elements} elements, "
            f"{model.mesh.n_nodes} nodes ({model.constraints.count} hanging), mesh {build_times['mesh_s']:.1f} s"
        )
        steps = scene.solver.steps
        for pc, pr in runs:
            settings = settings_for(scene, pc, pr, args.max_iterations, device, args.multigrid_smoothing,
                                    args.multigrid_coarse)
            log(f"  {pc} {pr} (tolerance {settings.tolerance:g}, max_iterations {settings.max_iterations})")
            own_file = u_path(args.u_dir, sp, args.max_level, pc, pr, args.multigrid_smoothing, args.multigrid_coarse)
            own_file.parent.mkdir(parents=True, exist_ok=True)
            own_file.unlink(missing_ok=True)  # nothing compares against an earlier process's state of this run
            out = run_one(model, rb, settings, steps, device, args.run_time_limit_s, progress, log)
            r = summarise(out, model, rb, settings, sp, args.max_level, build_times, steps)
            if out["u"] is not None:
                np.savez(own_file, u=out["u"], steps_done=r["steps_done"], converged=r["converged"])
            r["rel_l2_error"], ref_info = compare(args.u_dir, sp, args.max_level, pc, pr, args.multigrid_smoothing,
                                                  args.multigrid_coarse)
            r.update(ref_info)
            r["multigrid_smoothing_asked"] = args.multigrid_smoothing
            r["multigrid_coarse_asked"] = args.multigrid_coarse
            r["reference"] = ((pc, pr) == REFERENCE and args.multigrid_smoothing in (None, "auto")
                              and args.multigrid_coarse in (None, "galerkin"))
            r["peak_memory_bytes"] = peak_rss_bytes() if device == "cpu" else None
            rec = to_record(r, device, command, date, commit)
            append_records(args.out, [rec])
            records.append(rec)
            if out["stopped"].startswith("terminated"):
                return


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument(
        "--spacing-mm", type=float, nargs="+", default=[3.0], help="resample spacing(s) [mm] (3: 65,722 elements)"
    )
    p.add_argument("--max-level", type=int, default=2, help="octree: leaves of up to 2^L voxels a side")
    p.add_argument(
        "--preconditioner",
        nargs="+",
        default=sorted(PRECONDITIONERS, key=lambda x: (x != "multigrid", x)),
        choices=PRECONDITIONERS,
    )
    p.add_argument("--precision", nargs="+", default=["float64", "float32"], choices=PRECISIONS)
    p.add_argument(
        "--multigrid-smoothing",
        default=None,
        choices=MULTIGRID_SMOOTHING,
        help="solver.multigrid_smoothing (default: the settings' own, auto); on/off runs are saved apart and "
        "compared against the auto float64 multigrid reference",
    )
    p.add_argument("--multigrid-coarse", default=None, choices=MULTIGRID_COARSE,
                   help="solver.multigrid_coarse (default: the settings' own, galerkin)")
    p.add_argument("--max-iterations", type=int, default=20000, help="PCG iterations per solve")
    p.add_argument("--run-time-limit-s", type=float, default=0.0, help="stop a run after this long (0: never)")
    p.add_argument("--progress-s", type=float, default=60.0, help="log the CG count this often (0: never)")
    p.add_argument("--mesh-only", action="store_true", help="only build the meshes and print their sizes")
    p.add_argument("--models", type=Path, default=None,
                   help="keep the built models here (mni152_<spacing>mm_L<level>/model.h5) and use them when there")
    p.add_argument("--no-warm-up", action="store_true")
    p.add_argument(
        "--u-dir",
        type=Path,
        default=Path(tempfile.gettempdir()) / "hexcut_real_data",
        help="every run's final displacement goes here (u_<spacing>mm_L<level>_<preconditioner>_<precision>.npz); "
        "the float64 multigrid one is the reference, also for runs in another process",
    )
    p.add_argument(
        "--collect",
        type=Path,
        nargs="+",
        default=None,
        help="only: read the real_data records of these JSONL files, fill in their error against the reference "
        "in --u-dir, append them to --out and print the table",
    )
    p.add_argument("--out", type=Path, default=HERE / "results.jsonl")
    p.add_argument("--md", type=Path, default=None, help="also write the Markdown table here")
    args = p.parse_args(argv)
    driver_warning = init_warp()  # Warp's no-CUDA-driver line only where it matters
    if args.device == "cuda" and not wp.is_cuda_available():
        print(f"bench_real_data: no CUDA device here {driver_warning}".rstrip(), file=sys.stderr)
        return 2
    command = command_line("benchmarks.bench_real_data", argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    progress = Progress(args.progress_s, log)
    progress.install()
    signal.signal(signal.SIGALRM, _on_alarm)
    signal.signal(signal.SIGTERM, _on_term)
    if args.mesh_only:
        rows = [
            "| spacing | max_level | voxels (after resample) | elements | nodes | hanging nodes | DoFs | mesh s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for sp in args.spacing_mm:
            with tempfile.TemporaryDirectory(prefix="real_data_") as tmp:
                work = model_dir(args.models, sp, args.max_level) if args.models else Path(tmp)
                work.mkdir(parents=True, exist_ok=True)
                model, rb, scene, times = build(sp, args.max_level, work, log)
                import h5py

                with h5py.File(work / "volume.h5", "r") as f:
                    labels = f["labels"][...]
                rows.append(
                    f"| {sp:g} mm | {args.max_level} | {int(np.count_nonzero(labels)):,} "
                    f"| {model.mesh.n_elements:,} | {model.mesh.n_nodes:,} | {model.constraints.count:,} "
                    f"| {3 * model.mesh.n_nodes:,} | {times['mesh_s']:.1f} |"
                )
                log(rows[-1])
        print("\n".join(rows))
        return 0

    if args.collect:
        records = []
        for path in args.collect:
            for rec in load_records(path):
                if rec.get("name") == "real_data":
                    rec = dict(rec)
                    err, ref = compare(
                        args.u_dir,
                        rec["spacing_mm"],
                        rec["max_level"],
                        rec["preconditioner"],
                        rec["precision"],
                        rec.get("multigrid_smoothing_asked"),
                    )
                    rec.update(error=err, **ref)
                    records.append(rec)
        append_records(args.out, records)
        commit, date, device = records[0]["commit"], records[0]["date"], records[0]["device"]
    else:
        records = []
        device = "cuda:0" if args.device == "cuda" else "cpu"
        commit, date = git_commit(), utc_now()
        run_all(args, device, command, date, commit, progress, records, log)
    text = (
        f"real data (MNI152, {MATERIALS}), commit {commit}, {device} "
        f"({records[0]['device_name'] if records else '-'}), {date}\n\n{markdown(records)}\n"
    )
    print(text)
    if args.md:
        args.md.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
