"""``hexcut preprocess|mesh|simulate|post|run SCENE.yaml``: one command per stage, plus ``run`` for all.

Exit codes: 0 ok, 1 a failed run (a solver failure, or an I/O failure of the environment: disk full,
read-only, no permission), 2 bad input (one line naming the file and field), 3 an internal error (a bug:
one line, the traceback in a log file it names), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM);
a stopped simulation keeps its checkpoint.
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import sys
import tempfile
import traceback
from pathlib import Path

from pipeline import stop

EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_INTERNAL = 0, 1, 2, 3
EXIT_INTERRUPTED, EXIT_TERMINATED = 130, 143  #: 128 + SIGINT, 128 + SIGTERM, as shells report them


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hexcut",
        description="Labelled voxel volume -> co-rotational hex FEM on Warp -> VTU/HDF5 stress and topology.",
        epilog="Outputs go to runs/<scene name>/ unless --out is given. Exit codes: 0 ok, 2 bad input, 1 failure.",
    )
    from pipeline import __version__

    p.add_argument("--version", action="version", version=f"hexcut {__version__} ({_commit()})")
    sub = p.add_subparsers(dest="stage", required=True, metavar="STAGE")
    helps = {
        "preprocess": "label file -> volume.h5 + preprocess.json (clean-up, label checks, provenance)",
        "mesh": "volume.h5 -> model.h5 (hexahedra, materials)",
        "simulate": "model.h5 -> results.h5 (time series of displacement, stress, energies)",
        "post": "results.h5 -> per-step VTU + PVD, PNG previews, report.json",
        "run": "all stages, each skipped when its output is up to date",
    }
    for name, text in helps.items():
        s = sub.add_parser(name, help=text, description=text)
        s.add_argument("scene", type=Path, help="scene file (YAML)")
        s.add_argument("--out", type=Path, default=None, help="output folder (default: runs/<scene name>)")
        s.add_argument("--force", action="store_true", help="redo the stage(s) even if up to date")
        if name in ("simulate", "run"):
            s.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None,
                           help="override solver.device")
            s.add_argument("--no-progress", action="store_true", help="no progress bar")
            s.add_argument("--resume", action="store_true",
                           help="continue an interrupted run from results.h5.partial's checkpoint")
    # Commands that are not one scene's stage add their parser here and set ``command`` (a function of
    # the parsed arguments, run under ``guarded``): e.g. s.set_defaults(command=_sweep).
    _add_sweep(sub)
    _add_view(sub)
    return p


def _add_view(sub) -> None:
    """``hexcut view RUN --png FILE``: a run's outputs in ParaView (postprocess/paraview/open_run.py)."""
    text = "a run in ParaView (pvpython; xvfb-run without a display): von Mises, materials, the cut"
    s = sub.add_parser("view", help=text, description=text)
    s.add_argument("run", type=Path, help="run folder (runs/<scene>)")
    s.add_argument("--png", type=Path, default=None, help="save a screenshot here (default: interactive)")
    s.add_argument("--step", type=int, default=None, help="simulation step of an output (default: the last)")
    s.add_argument("--source", choices=("auto", "pvd", "vtkhdf", "xdmf", "xdmf2"), default="auto",
                   help="which output ParaView opens (default: the PVD, else VTKHDF, else XDMF)")
    s.set_defaults(command=_view)


def _view(args) -> None:
    from postprocess.paraview import view

    code = view(args.run, args.png, args.step, args.source)
    if code:
        raise SystemExit(code)  # open_run.py's status (2: no such run or step); its message is on stderr


def _commit() -> str:
    from pipeline.api import git_commit

    return f"git {git_commit()}"


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    os.environ.setdefault("WARP_CACHE_PATH", str(Path(".warp-cache").resolve()))
    stop.install()
    command = getattr(args, "command", None) or _stage
    return guarded(lambda: command(args))


def _stage(args) -> None:
    """One stage (or ``run``) of one scene, under the run folder's lock."""
    from pipeline import api
    from pipeline.artifacts import remove_stale_temporaries, run_lock
    from pipeline.scene import load_scene

    scene = load_scene(args.scene)
    out = api.run_dir(scene, args.out)
    _quiet_warp()
    with run_lock(out):  # one process writes a run folder at a time
        remove_stale_temporaries(out)
        if args.stage == "preprocess":
            api.preprocess_stage(scene, out, args.force)
        elif args.stage == "mesh":
            api.mesh_stage(scene, out, args.force)
        elif args.stage == "simulate":
            api.simulate_stage(scene, out, args.force, args.device, not args.no_progress, resume=args.resume)
        elif args.stage == "post":
            api.post_stage(scene, out, args.force)
        else:
            report = api.run_all(scene, out, args.force, args.device, not args.no_progress, resume=args.resume)
            series = "results.vtkhdf" if scene.output.format == "vtkhdf" else "results.pvd"
            print(f"results: {out.resolve()}  (open {out.resolve() / 'post' / series} in ParaView; "
                  f"report {report.resolve()})")


def _add_sweep(sub) -> None:
    """``hexcut sweep plan|run|report|case``: parameter sweeps of one base scene (pipeline.sweep)."""
    text = "parameter sweeps: one scene per combination under runs/<sweep>/<case>/, run by make or Snakemake"
    s = sub.add_parser("sweep", help=text, description=text)
    actions = s.add_subparsers(dest="sweep_action", required=True, metavar="ACTION")
    helps = {"plan": "write <case>/scene.yaml, manifest.json and cases.mk (only what changed)",
             "run": "plan, then run the out-of-date cases with `make sweep` (-j N jobs), then report",
             "report": "report.csv, report.md and a plot of every case's parameters and results"}
    for name, help_text in helps.items():
        a = actions.add_parser(name, help=help_text, description=help_text)
        a.add_argument("sweep", type=Path, help="sweep file (YAML)")
        a.add_argument("--out", type=Path, default=None, help="the sweep's folder (default: runs/<sweep name>)")
    actions.choices["plan"].add_argument("--print-cases-mk", action="store_true",
                                         help="print only cases.mk's path on stdout (for the Makefile)")
    run = actions.choices["run"]
    run.add_argument("-j", "--jobs", type=int, default=None, help="cases at a time (make -j)")
    run.add_argument("-k", "--keep-going", action="store_true", help="run the other cases when one fails (make -k)")
    report = actions.choices["report"]
    report.add_argument("--result", default=None, help="the plot's y: a result column (default: the sweep's report:)")
    report.add_argument("--against", default=None, help="the plot's x: a parameter's key path")
    case = actions.add_parser("case", help="run one planned case (what make and Snakemake call); a failure "
                              "leaves <case>/failed.json")
    case.add_argument("case", type=Path, help="the case's folder (runs/<sweep>/<case>)")
    for a in (run, case):
        a.add_argument("--gpus", default=None, help="devices to spread the cases over, e.g. '0 1': "
                       "CUDA_VISIBLE_DEVICES by case index, round-robin (default: the scene's solver.device)")
    s.set_defaults(command=_sweep)


def _sweep(args) -> None:
    from pipeline import sweep

    if args.sweep_action == "plan":
        sweep.plan_command(args.sweep, args.out, args.print_cases_mk)
    elif args.sweep_action == "report":
        sweep.report_command(args.sweep, args.out, args.result, args.against)
    elif args.sweep_action == "run":
        sweep.load_sweep(args.sweep)  # a bad sweep file is one line here, not make's error
        code = sweep.run_with_make(args.sweep, args.out, args.jobs, args.keep_going, args.gpus)
        if code:
            raise SystemExit(code)  # make's status: 2 when a case failed
    else:
        code = sweep.run_case(args.case, sweep.parse_gpus(args.gpus))
        if code:
            raise SystemExit(code)  # the case's own exit code, for make -k and Snakemake


def guarded(action) -> int:
    """Run ``action()`` and turn what it raises into the exit codes of the module docstring (one line each)."""
    from pipeline.artifacts import FolderInUse
    from pipeline.errors import InputError

    try:
        action()
        return EXIT_OK
    except InputError as exc:
        print(f"hexcut: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except FolderInUse as exc:
        print(f"hexcut: error: {exc}", file=sys.stderr)
        return EXIT_INPUT
    except stop.Terminated:
        print("hexcut: terminated (SIGTERM); a simulation keeps its checkpoint: continue with --resume",
              file=sys.stderr)
        return EXIT_TERMINATED
    except KeyboardInterrupt:
        print("hexcut: interrupted; a simulation keeps its checkpoint: continue with --resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as exc:
        from pipeline.api import SimulationFailed

        if isinstance(exc, SimulationFailed):
            print(f"hexcut: {exc}", file=sys.stderr)
            return EXIT_FAILED
        io = io_failure(exc)
        if io is not None:
            print(f"hexcut: I/O error: {io}; finished stages and a simulation's last checkpoint are kept",
                  file=sys.stderr)
            return EXIT_FAILED
        log = _keep_traceback()
        first = " ".join(str(exc).split())[:200]
        print(f"hexcut: internal error (a bug, please report it): {type(exc).__name__}: {first}"
              f"{f'; traceback in {log}' if log else ''}", file=sys.stderr)
        return EXIT_INTERNAL


#: errno values that are the environment's doing (disk full, read-only, no permission, device error)
_IO_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO, errno.EDQUOT}
_HDF5_ERRNO = re.compile(r"filename = '([^']*)'.*?errno = (\d+)", re.S)


def _final_name(path: str) -> str:
    """The file a temporary ``.NAME.tmp-PID`` (or a file in such a folder) was to become (what the user knows)."""
    parts = [re.sub(r"^\.(.+?)(\.old)?\.tmp-\d+$", r"\1", p) for p in path.split(os.sep)]
    return os.sep.join(parts)


def io_failure(exc: BaseException) -> str | None:
    """``path: what the system said (errno N)`` when ``exc`` (or what caused it) is an I/O failure of the
    environment, including HDF5's, which arrives as a RuntimeError naming the errno in its text."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        m = _HDF5_ERRNO.search(str(exc))
        if isinstance(exc, OSError) and exc.errno in _IO_ERRNOS and (exc.filename or not m):
            where = _final_name(str(exc.filename)) if exc.filename else "?"
            if exc.filename2 and _final_name(str(exc.filename2)) != where:  # a rename: both names
                where = f"{where} -> {_final_name(str(exc.filename2))}"
            return f"{where}: {os.strerror(exc.errno)} (errno {exc.errno})"
        if m and int(m.group(2)) in _IO_ERRNOS:
            return f"{_final_name(m.group(1))}: {os.strerror(int(m.group(2)))} (errno {m.group(2)})"
        exc = exc.__cause__ or exc.__context__
    return None


def _keep_traceback() -> str | None:
    """Write the current traceback to a log file (a bug report needs it; the console gets one line)."""
    try:
        fd, path = tempfile.mkstemp(prefix="hexcut-traceback-", suffix=".log")
        with os.fdopen(fd, "w") as f:
            traceback.print_exc(file=f)
        return path
    except OSError:
        traceback.print_exc()
        return None


def _quiet_warp() -> None:
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING  # no per-module load lines


if __name__ == "__main__":
    sys.exit(main())
