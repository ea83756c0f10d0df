"""XDMF descriptions of ``results.h5`` and ``model.h5``, so ParaView opens the HDF5 outputs themselves.

One temporal collection, one uniform grid per output step (``<Time Value>``; hexahedra, whose node order is
VTK's, as XDMF's is). Every array is a DataItem that points into the two files by a path relative to the XDMF,
the per-step ones as row ``k`` of the ``(K, N, 3)``-style datasets of ``simulate.results``. A cutting run's
outputs after a cut belong to ``/topologies/<k>``: their grids take that topology's hexes, ids and fields.

The row of a step is written in two ways, one file each, because ParaView's readers take different ones:

- ``results.xdmf`` (XDMF 3; ParaView's default for ``.xdmf``, the Xdmf3 readers): the row as the Xdmf3
  library writes a part of a dataset, ``file.h5:/dataset|start:stride:count:dims``. ParaView 5.11's Xdmf3
  readers skip a ``HyperSlab`` DataItem ("Skipping unrecognized array type [None]": they ask its type before
  reading it).
- ``results.xdmf2`` (XDMF 2; ParaView opens ``.xdmf2`` with its "XDMF Reader", the Xdmf2 library): the row as
  the XDMF model's ``ItemType="HyperSlab"``, which the Xdmf2 library reads and does not take the other way.

Arrays neither HDF5 file holds as such go into ``xdmf_arrays.h5`` beside them: a hybrid run's overlap as a
per-element mark (results.h5 lists the overlap's elements), as the VTU has it, and, for a file written before
results.h5 kept each topology's rest positions, those (``/mesh/nodes[origin]``: XDMF has no gather by a 1-D
index).
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from pipeline.artifacts import named

XDMF3_NAME, XDMF2_NAME = "results.xdmf", "results.xdmf2"
#: the file beside the XDMF with the arrays it needs that results.h5 and model.h5 do not hold
ARRAYS_NAME = "xdmf_arrays.h5"
#: results.h5 per-step fields -> (XDMF attribute type, centre); which of them a run has depends on it
STEP_FIELDS = {
    "displacement": ("Vector", "Node"),
    "velocity": ("Vector", "Node"),
    "efg_correction": ("Vector", "Node"),
    "von_mises": ("Scalar", "Cell"),
    "stress": ("Tensor", "Cell"),
}


@dataclass(frozen=True)
class _Array:
    """One HDF5 dataset (or a row ``row`` of it) as the XDMF names it."""

    file: str  #: "results", "model" or "arrays"
    dataset: str
    shape: tuple  #: of the dataset
    dtype: np.dtype
    row: int | None = None  #: the step's row of a (K, ...) dataset


@dataclass(frozen=True)
class _Grid:
    name: str
    time: float
    hexes: _Array
    nodes: _Array
    cell: dict  #: name -> _Array, one value per element
    step: dict  #: name -> _Array with row, a per-step field


def _number_type(dtype) -> dict:
    dtype = np.dtype(dtype)
    kind = {"f": "Float", "i": "Int", "u": "UInt", "b": "UChar"}[dtype.kind]
    if dtype.itemsize == 1 and kind in ("Int", "UInt"):
        kind = "Char" if kind == "Int" else "UChar"
    return {"NumberType": kind, "Precision": str(dtype.itemsize)}


def _dims(shape) -> str:
    return " ".join(str(int(n)) for n in shape)


def _grids(results: h5py.File, model: h5py.File, extra: dict) -> list[_Grid]:
    """The output steps in time order; fills ``extra`` (xdmf_arrays.h5's datasets) with what they need."""

    def array(file, dataset, row=None):
        d = extra[dataset] if file == "arrays" else (results if file == "results" else model)[dataset]
        return _Array(file, dataset, tuple(d.shape), d.dtype, row)

    nodes = model["mesh/nodes"][()]
    overlap = results["overlap/elements"][()] if "overlap" in results else None
    tops = [(None, "/fields")] + [(f"/topologies/{k}", f"/topologies/{k}/fields")
                                  for k in sorted(results.get("topologies", {}), key=int)]
    grids = []
    for top, fields in tops:
        fg = results[fields]
        if fg["step"].shape[0] == 0:  # cut again before its first output
            continue
        if top is None:
            hexes, geometry = array("model", "/mesh/hexes"), array("model", "/mesh/nodes")
            cell = {"material_id": array("model", "/mesh/material"), "label": array("model", "/mesh/label"),
                    "level": array("model", "/mesh/level")}
            overlap_here = overlap
        else:
            if "nodes" in results[top]:  # the topology's own rest positions (a refinement adds nodes)
                geometry = array("results", f"{top}/nodes")
            else:  # a file written before they were kept: copies of /mesh's
                extra[f"{top}/nodes"] = nodes[results[f"{top}/origin"][()]]
                geometry = array("arrays", f"{top}/nodes")
            hexes = array("results", f"{top}/hexes")
            cell = {k: array("results", f"{top}/{k}") for k in ("material_id", "label", "level")}
            overlap_here = results[top]["overlap_elements"][()] if "overlap_elements" in results[top] else overlap
        if top is not None and "subdomain" in results[top]:  # the topology's own (a refinement splits elements)
            cell["subdomain"] = array("results", f"{top}/subdomain")
        elif "domains/subdomain" in model:  # a cut alone keeps the elements and their order
            cell["subdomain"] = array("model", "/domains/subdomain")
        if overlap_here is not None:
            mark = np.zeros(hexes.shape[0], np.int32)
            mark[overlap_here] = 1
            extra[f"{top or '/mesh'}/overlap"] = mark
            cell["overlap"] = array("arrays", f"{top or '/mesh'}/overlap")
        for k, (step, t) in enumerate(zip(fg["step"][()], fg["time"][()], strict=True)):
            per_step = {name: array("results", f"{fields}/{name}", k) for name in STEP_FIELDS if name in fg}
            grids.append(_Grid(f"step_{int(step):05d}", float(t), hexes, geometry, cell, per_step))
    return grids


def _document(grids: list[_Grid], refs: dict, version: str, title: str) -> ET.Element:
    """The XDMF tree; ``version`` "3.0" writes a step's row the Xdmf3 way, "2.0" as a HyperSlab."""

    def item(parent, a: _Array, shape=None):
        shape = a.shape if shape is None else shape
        ref = f"{refs[a.file]}:{a.dataset}"
        if a.row is None:
            e = ET.SubElement(parent, "DataItem", Format="HDF", Dimensions=_dims(shape), **_number_type(a.dtype))
            e.text = ref
            return
        start, stride, count = [a.row] + [0] * (len(a.shape) - 1), [1] * len(a.shape), [1, *a.shape[1:]]
        if version.startswith("3"):
            e = ET.SubElement(parent, "DataItem", Format="HDF", Dimensions=_dims(shape), **_number_type(a.dtype))
            e.text = f"{ref}|{_dims(start)}:{_dims(stride)}:{_dims(count)}:{_dims(a.shape)}"
            return
        slab = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Dimensions=_dims(shape),
                             **_number_type(a.dtype))
        select = ET.SubElement(slab, "DataItem", Format="XML", Dimensions=f"3 {len(a.shape)}", NumberType="Int")
        select.text = " ".join(_dims(v) for v in (start, stride, count))
        whole = ET.SubElement(slab, "DataItem", Format="HDF", Dimensions=_dims(a.shape), **_number_type(a.dtype))
        whole.text = ref

    root = ET.Element("Xdmf", Version=version)
    series = ET.SubElement(ET.SubElement(root, "Domain"), "Grid", Name=title, GridType="Collection",
                           CollectionType="Temporal")
    for g in grids:
        grid = ET.SubElement(series, "Grid", Name=g.name, GridType="Uniform")
        ET.SubElement(grid, "Time", Value=repr(g.time))
        topology = ET.SubElement(grid, "Topology", TopologyType="Hexahedron", NumberOfElements=str(g.hexes.shape[0]))
        item(topology, g.hexes)
        item(ET.SubElement(grid, "Geometry", GeometryType="XYZ"), g.nodes)
        for name, a in g.cell.items():
            item(ET.SubElement(grid, "Attribute", Name=name, AttributeType="Scalar", Center="Cell"), a)
        for name, a in g.step.items():
            kind, centre = STEP_FIELDS[name]
            shape = (a.shape[1], 9) if kind == "Tensor" else a.shape[1:]  # a 3x3 tensor as 9 components
            item(ET.SubElement(grid, "Attribute", Name=name, AttributeType=kind, Center=centre), a, shape)
    ET.indent(root)
    return root


def write_xdmf(folder: Path, results_path: Path, model_path: Path, final_folder: Path | None = None,
               title: str = "results") -> list[str]:
    """``results.xdmf``, ``results.xdmf2`` (and ``xdmf_arrays.h5`` when a run needs it) into ``folder``, with
    paths relative to ``final_folder`` (where ``folder`` ends up; default: ``folder``). Returns the names."""
    folder = Path(folder)
    final_folder = Path(final_folder) if final_folder is not None else folder
    extra: dict[str, np.ndarray] = {}
    with h5py.File(results_path, "r") as results, h5py.File(model_path, "r") as model:
        grids = _grids(results, model, extra)
    refs = {"results": os.path.relpath(Path(results_path).resolve(), final_folder.resolve()),
            "model": os.path.relpath(Path(model_path).resolve(), final_folder.resolve()), "arrays": ARRAYS_NAME}
    written = []
    if extra:
        with named(folder / ARRAYS_NAME), h5py.File(folder / ARRAYS_NAME, "w") as f:
            for name, value in extra.items():
                f.create_dataset(name, data=value)
        written.append(ARRAYS_NAME)
    for name, version in ((XDMF3_NAME, "3.0"), (XDMF2_NAME, "2.0")):
        text = ET.tostring(_document(grids, refs, version, title), encoding="unicode")
        with named(folder / name):
            (folder / name).write_text(f'<?xml version="1.0" encoding="utf-8"?>\n{text}\n', encoding="utf-8")
        written.append(name)
    return written
