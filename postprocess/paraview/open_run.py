"""A ParaView view of one hexcut run: ``pvpython open_run.py RUN [--png FILE] [--step N] [--source S]``.

Opens the run's mesh series with ParaView's own reader (``post/results.pvd``, else ``post/results.vtkhdf``,
else ``post/results.xdmf``; ``--source`` picks one, ``xdmf2`` the XDMF 2 file through the "XDMF Reader"), warps
it by ``displacement`` (1, 2, 5 x 10^k, so the largest displacement is about 5% of the body, as von_mises.png
does; ``--scale`` overrides) and shows two views side by side: von Mises stress (cell data) and the materials
(``material_id``, named from report.json). A cutting run adds the crack, ``post/cut_NNNNN.vtp`` (warped by its
own displacement), in both, and the surface the blades swept, ``post/blade_NNNNN.vtp``. ``--step N`` is the
simulation step of an output (as in step_NNNNN.vtu; default the last). ``--png`` saves the screenshot;
without it the view opens interactively. One line on stdout says what was shown.

Run it with ParaView's pvpython (under ``xvfb-run -a`` without a display); ``hexcut view RUN --png FILE`` does.
Exit codes: 0 ok, 2 a run or step that is not there.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the repository: postprocess.render
from postprocess.render import warp_factor  # noqa: E402

#: --source -> (file in post/, ParaView reader, its file-name property)
SOURCES = {
    "pvd": ("results.pvd", "PVDReader", "FileName"),
    "vtkhdf": ("results.vtkhdf", "VTKHDFReader", "FileName"),
    "xdmf": ("results.xdmf", "Xdmf3ReaderS", "FileName"),
    "xdmf2": ("results.xdmf2", "XDMFReader", "FileNames"),
}
#: categorical colours of materials 0, 1, ... (Tableau 10)
MATERIAL_COLOURS = ["#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f", "#edc948", "#b07aa1", "#ff9da7",
                    "#9c755f", "#bab0ac"]


class RunError(Exception):
    """A run, file or step that is not there: one line, exit 2."""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", type=Path, help="run folder (runs/<scene>) or one of its post/results.* files")
    p.add_argument("--png", type=Path, default=None, help="save the screenshot here (default: interactive)")
    p.add_argument("--step", type=int, default=None, help="simulation step of an output (default: the last)")
    p.add_argument("--source", choices=("auto", *SOURCES), default="auto", help="which output to open")
    p.add_argument("--scale", type=float, default=None, help="deformation scale (default: 1, 2, 5 x 10^k)")
    p.add_argument("--size", default="1600x700", help="screenshot size WIDTHxHEIGHT (default 1600x700)")
    args = p.parse_args(argv)
    try:
        print(show_run(args), flush=True)
        return 0
    except RunError as exc:
        print(f"open_run: error: {exc}", file=sys.stderr)
        return 2
    finally:
        from paraview import simple

        # the session ends before the interpreter does: ParaView 5.11 tearing its render views down at exit
        # under Xvfb fails (GLXBadContext, exit 1) after the screenshot was saved
        simple.Disconnect()


def _paraview_version() -> tuple[int, int]:
    from paraview import servermanager

    return servermanager.vtkSMProxyManager.GetVersionMajor(), servermanager.vtkSMProxyManager.GetVersionMinor()


def find_source(run: Path, source: str) -> tuple[Path, Path, str]:
    """(run folder, file, source name) for ``run`` (a folder or a post/results.* file) and ``--source``."""
    run = run.resolve()
    if run.is_file():
        name = next((k for k, (f, *_) in SOURCES.items() if f == run.name), None)
        if name is None:
            raise RunError(f"{run}: not a run's output ({', '.join(f for f, *_ in SOURCES.values())})")
        return (run.parent.parent if run.parent.name == "post" else run.parent), run, name
    post = run / "post"
    if not post.is_dir():
        raise RunError(f"{run}: no post/ folder: not a finished run (hexcut run or hexcut post makes it)")
    if source != "auto":
        path = post / SOURCES[source][0]
        if not path.is_file():
            raise RunError(f"{path}: missing (this run's output.format, or a post stage before it)")
        return run, path, source
    for name in ("pvd", "vtkhdf", "xdmf"):
        path = post / SOURCES[name][0]
        if name == "vtkhdf" and _paraview_version() < (5, 12):
            continue  # transient VTKHDF (2.x) needs ParaView 5.12+; the XDMF shows the same series
        if path.is_file():
            return run, path, name
    raise RunError(f"{post}: none of results.pvd, results.vtkhdf, results.xdmf")


def _report(run: Path) -> dict:
    try:
        return json.loads((run / "report.json").read_text())
    except (OSError, ValueError):
        return {}


def _output_steps(report: dict, times: list[float]) -> list[int | None]:
    """The simulation step of each reader time (report.json's per-step times; step 0 is t = 0)."""
    step_time = {0: 0.0, **{int(s["step"]): float(s["time"]) for s in report.get("steps", [])}}
    out = []
    for t in times:
        best = min(step_time, key=lambda s: abs(step_time[s] - t)) if step_time else None
        close = best is not None and abs(step_time[best] - t) <= 1e-6 * max(1.0, abs(t))
        out.append(best if close else None)
    return out


def show_run(args) -> str:
    from paraview import simple as pv

    run, path, source = find_source(args.run, args.source)
    if source == "vtkhdf" and _paraview_version() < (5, 12):
        raise RunError(f"{path}: ParaView {'.'.join(map(str, _paraview_version()))} reads VTKHDF 1.0 only (no "
                       "time steps); open the same series with --source xdmf, or use ParaView 5.12+")
    _, reader_name, file_property = SOURCES[source]
    reader = getattr(pv, reader_name)(registrationName=path.name,
                                      **{file_property: [str(path)] if file_property == "FileNames" or
                                         reader_name.startswith("Xdmf3") else str(path)})
    times = list(reader.TimestepValues) if reader.TimestepValues else [0.0]
    report = _report(run)
    steps = _output_steps(report, times)
    if args.step is None:
        k = len(times) - 1
    elif args.step in steps:
        k = steps.index(args.step)
    else:
        shown = ", ".join(str(s) for s in steps if s is not None)
        raise RunError(f"{run}: step {args.step} is not an output step (these are: {shown})")
    t, step = times[k], steps[k]
    width, height = (int(v) for v in args.size.lower().split("x"))

    body = pv.MergeBlocks(Input=reader)  # XDMF readers may hand a multiblock; one grid either way
    body.UpdatePipeline(t)
    info = body.GetDataInformation()
    bounds = info.GetBounds()
    size = math.dist(bounds[0::2], bounds[1::2])
    u = body.PointData["displacement"]
    umax = u.GetRange(-1)[1]
    scale = args.scale if args.scale is not None else warp_factor(size, umax)
    warped = pv.WarpByVector(Input=body, Vectors=["POINTS", "displacement"], ScaleFactor=scale)
    von_mises_range = body.CellData["von_mises"].GetRange(0)

    layers = []  # (source, colour, opacity): the crack and the blades' sweep of a cutting run
    if step is not None:
        cut = run / "post" / f"cut_{step:05d}.vtp"
        if cut.is_file():
            crack = pv.XMLPolyDataReader(registrationName=cut.name, FileName=[str(cut)])
            crack.UpdatePipeline()
            if crack.GetDataInformation().GetNumberOfCells():
                layers.append((pv.WarpByVector(Input=crack, Vectors=["POINTS", "displacement"], ScaleFactor=scale),
                               [1.0, 0.0, 1.0], 1.0))
        blade = run / "post" / f"blade_{step:05d}.vtp"
        if blade.is_file():
            sweep = pv.XMLPolyDataReader(registrationName=blade.name, FileName=[str(blade)])
            sweep.UpdatePipeline()
            if sweep.GetDataInformation().GetNumberOfCells():
                layers.append((sweep, [0.3, 0.3, 0.3], 0.35))

    scene = report.get("scene", run.name)
    when = f"t = {t:.4g} s" + (f", step {step}" if step is not None else "")
    stress_view = _view(pv, width // 2, height)
    shown = pv.Show(warped, stress_view)
    pv.ColorBy(shown, ("CELLS", "von_mises"))
    lut = pv.GetColorTransferFunction("von_mises")
    lut.ApplyPreset("Viridis (matplotlib)", True)
    lut.RescaleTransferFunction(*von_mises_range)
    shown.SetScalarBarVisibility(stress_view, True)
    _scalar_bar(pv.GetScalarBar(lut, stress_view), "von Mises [Pa]")
    _title(pv, stress_view, f"{scene}: von Mises, {when} (deformation x{scale:g})")

    material_view = _view(pv, width // 2, height)
    shown_m = pv.Show(warped, material_view)
    pv.ColorBy(shown_m, ("CELLS", "material_id"))
    if info.GetNumberOfCells() <= 20000:  # the elements, an octree's sizes among them (as von_mises.png)
        shown_m.Representation = "Surface With Edges"
        shown_m.EdgeColor = [0.2, 0.2, 0.2]
    mlut = pv.GetColorTransferFunction("material_id")
    names = report.get("problem", {}).get("materials") or []
    ids = range(max(len(names), int(body.CellData["material_id"].GetRange(0)[1]) + 1))
    mlut.InterpretValuesAsCategories = 1
    mlut.Annotations = [x for i in ids for x in (str(i), names[i] if i < len(names) else str(i))]
    mlut.IndexedColors = [c for i in ids for c in _rgb(MATERIAL_COLOURS[i % len(MATERIAL_COLOURS)])]
    shown_m.SetScalarBarVisibility(material_view, True)
    _scalar_bar(pv.GetScalarBar(mlut, material_view), "material")
    _title(pv, material_view, "materials" + (" and the cut (magenta)" if layers else ""))

    for view in (stress_view, material_view):
        for layer, colour, opacity in layers:
            d = pv.Show(layer, view)
            d.ColorArrayName = ["POINTS", ""]  # a solid colour
            d.AmbientColor = d.DiffuseColor = colour
            d.Opacity = opacity
        _camera(view)
    pv.AddCameraLink(stress_view, material_view, "hexcut_views")

    layout = pv.CreateLayout("hexcut")
    layout.SplitHorizontal(0, 0.5)
    pv.AssignViewToLayout(view=stress_view, layout=layout, hint=1)
    pv.AssignViewToLayout(view=material_view, layout=layout, hint=2)
    for view in (stress_view, material_view):
        view.ViewTime = t
        pv.Render(view)
    line = (f"open_run: {path} ({reader_name}): {len(times)} time steps, shown {when}, deformation x{scale:g}, "
            f"max |displacement| {umax:.4g} m, von Mises {von_mises_range[0]:.4g} .. {von_mises_range[1]:.4g} Pa, "
            f"{info.GetNumberOfPoints()} points, {info.GetNumberOfCells()} cells"
            + (f", cut {len(layers)} layer(s)" if layers else ""))
    if args.png is not None:
        args.png.parent.mkdir(parents=True, exist_ok=True)
        pv.SaveScreenshot(str(args.png), layout, ImageResolution=[width, height])
        return f"{line}; screenshot {args.png}"
    pv.Interact(stress_view)
    return line


def _view(pv, width: int, height: int):
    view = pv.CreateRenderView()
    view.ViewSize = [width, height]
    view.Background = [1.0, 1.0, 1.0]
    try:  # ParaView 5.10+: the background is the palette's unless told to use its own
        view.UseColorPaletteForBackground = 0
    except AttributeError:
        pass
    view.OrientationAxesVisibility = 1
    return view


def _scalar_bar(bar, title: str) -> None:
    bar.Title, bar.ComponentTitle, bar.RangeLabelFormat = title, "", "%.3g"
    bar.TitleColor = bar.LabelColor = [0.0, 0.0, 0.0]  # on the white background


def _title(pv, view, text: str) -> None:
    label = pv.Text(Text=text)
    shown = pv.Show(label, view)
    shown.Color = [0.0, 0.0, 0.0]
    shown.FontSize = 14
    shown.WindowLocation = "Upper Center"


def _camera(view) -> None:
    """Isometric from (1, -1, 1), z up, the body filling the view."""
    view.CameraPosition = [1.0, -1.0, 1.0]
    view.CameraFocalPoint = [0.0, 0.0, 0.0]
    view.CameraViewUp = [0.0, 0.0, 1.0]
    view.ResetCamera(False)
    view.GetActiveCamera().Dolly(0.85)  # a margin: the titles and scalar bars stay off the body


def _rgb(hex_colour: str) -> list[float]:
    return [int(hex_colour[i:i + 2], 16) / 255.0 for i in (1, 3, 5)]


if __name__ == "__main__":
    sys.exit(main())
