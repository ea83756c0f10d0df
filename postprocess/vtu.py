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
