"""Per-step VTU files (meshio) and the ParaView collection (.pvd) that strings them in time."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import meshio
import numpy as np


def write_step_vtu(path: Path, nodes: np.ndarray, hexes: np.ndarray, point_data: dict, cell_data: dict) -> None:
    """One VTU: hexahedra (VTK type 12) at rest positions; displacement as point data (use Warp By Vector).

    Tensors go out as 9 components (row-major), which ParaView shows as a tensor.
    """
    cells = [("hexahedron", np.asarray(hexes, dtype=np.int64))]
    cd = {}
    for name, value in cell_data.items():
        v = np.asarray(value)
        if v.ndim == 3:
            v = v.reshape(len(v), 9)
        cd[name] = [v]
    mesh = meshio.Mesh(points=np.asarray(nodes, dtype=np.float64), cells=cells,
                       point_data={k: np.asarray(v) for k, v in point_data.items()}, cell_data=cd)
    meshio.write(path, mesh, file_format="vtu", binary=True, compression="zlib")


def write_pvd(path: Path, entries: list[tuple[float, str]]) -> None:
    """ParaView data collection: (time, relative file name) per step."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, name in entries:
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0", file=name)
    ET.ElementTree(root).write(path, xml_declaration=True, encoding="utf-8")


def write_polygons_vtp(path: Path, points: np.ndarray, polygons: np.ndarray, point_data: dict | None = None,
                       cell_data: dict | None = None, compact: bool = False) -> None:
    """A VTP of polygons (each row of ``polygons`` the point ids of one, all of one size) with point data and
    cell data (one value per polygon) (pyvista; meshio writes no PolyData). ``compact``: only the points the
    polygons use, with point data ``node_id``, each one's index in ``points`` (a crack's faces use a few hundred
    of a mesh's nodes; merging points by position instead would glue a crack's two walls back together)."""
    import pyvista as pv

    polygons = np.asarray(polygons, dtype=np.int64)
    if compact:
        used, inverse = np.unique(polygons, return_inverse=True)
        polygons = inverse.reshape(polygons.shape)
        points = np.asarray(points).reshape(-1, 3)[used]
        point_data = {"node_id": used, **{k: np.asarray(v)[used] for k, v in (point_data or {}).items()}} \
            if used.size else {}  # no crack yet: an empty file (VTK keeps no arrays of no points)
    if polygons.size:
        faces = np.hstack([np.full((len(polygons), 1), polygons.shape[1]), polygons]).ravel()
        mesh = pv.PolyData(np.asarray(points, dtype=np.float64), faces)
    else:  # the points alone (PolyData(points) would make a vertex cell of each)
        mesh = pv.PolyData()
        mesh.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    for name, value in (point_data or {}).items():
        mesh.point_data[name] = np.asarray(value)
    for name, value in (cell_data or {}).items():
        value = np.asarray(value)
        if value.shape[0] != len(polygons):
            raise ValueError(f"cell data {name!r}: {value.shape[0]} values for {len(polygons)} polygons")
        mesh.cell_data[name] = value
    mesh.save(path, binary=True)
