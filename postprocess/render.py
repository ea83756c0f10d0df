"""PNG previews: the deformed body coloured by von Mises (pyvista, off-screen) and run plots (matplotlib)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def deformation_scale(nodes: np.ndarray, displacement: np.ndarray, visible: float = 0.05) -> float:
    """Warp factor that makes the largest displacement about ``visible`` of the body's size (1, 2, 5 x 10^k; >= 1)."""
    size = float(np.linalg.norm(nodes.max(0) - nodes.min(0)))
    umax = float(np.linalg.norm(displacement, axis=1).max()) if len(displacement) else 0.0
    return warp_factor(size, umax, visible)


def warp_factor(size: float, umax: float, visible: float = 0.05) -> float:
    """:func:`deformation_scale` from the body's diagonal ``size`` and largest displacement ``umax`` (ParaView's
    view, postprocess/paraview/open_run.py, has these two from its data information)."""
    if umax <= 0.0 or umax >= visible * size:
        return 1.0
    raw = visible * size / umax
    k = 10.0 ** np.floor(np.log10(raw))
    return float(max(m * k for m in (1.0, 2.0, 5.0) if m * k <= raw))


def render_von_mises(path: Path, nodes, hexes, displacement, von_mises, title: str, window=(1200, 800)) -> float:
    """Write the PNG; returns the deformation scale used (stated in the picture's title)."""
    import pyvista as pv
    import vtk

    vtk.vtkObject.GlobalWarningDisplayOff()
    scale = deformation_scale(nodes, displacement)
    grid = pv.UnstructuredGrid({pv.CellType.HEXAHEDRON: np.asarray(hexes, dtype=np.int64)},
                               np.asarray(nodes + scale * displacement, dtype=np.float64))
    grid.cell_data["von Mises [Pa]"] = np.asarray(von_mises, dtype=np.float64)
    surface = grid.extract_surface(algorithm="dataset_surface")
    plotter = pv.Plotter(off_screen=True, window_size=list(window))
    plotter.set_background("white")
    plotter.add_mesh(surface, scalars="von Mises [Pa]", cmap="viridis", show_edges=grid.n_cells <= 20000,
                     edge_color="#333333", line_width=0.3,
                     scalar_bar_args={"title": "von Mises [Pa]", "color": "black", "fmt": "%.3g"})
    plotter.add_text(f"{title} (deformation x{scale:g})", font_size=10, color="black")
    plotter.view_isometric()
    plotter.screenshot(str(path))
    plotter.close()
    return scale


def plot_series(path: Path, series: dict, title: str) -> None:
    """Energies and CG iterations over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = series["time"]
    fig, (a, b) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    a.plot(t, series["kinetic_energy"], label="kinetic")
    a.plot(t, series["elastic_energy"], label="elastic")
    a.plot(t, series["kinetic_energy"] + series["elastic_energy"], label="kinetic + elastic", lw=2)
    a.plot(t, series["external_work"], "--", label="work of external forces")
    a.set_ylabel("energy [J]")
    a.legend(fontsize=8)
    a.set_title(title)
    b.plot(t, series["cg_iterations"], ".-")
    b.set_ylabel("PCG iterations")
    b.set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
