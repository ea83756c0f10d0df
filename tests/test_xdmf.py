"""post/results.xdmf and results.xdmf2 (postprocess.xdmf) without ParaView: parsed with xml.etree, every DataItem's
file, dataset, shape and type resolved against results.h5, model.h5 and xdmf_arrays.h5 with h5py, and what each
step's grid resolves to is what that step's VTU holds (points, hexahedra, every array) at the PVD's times. For
a uniform grid, an octree, the hybrid coupling and a cutting run (a new grid per topology)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest

from tests.paraview.runs import run_scene, short_scene

#: scene -> (steps, every); the cut bar runs into its cuts (t = 0.1 .. 0.2 s)
RUNS = {"tiny": (4, 2), "steak_octree": (2, 1), "bar": (4, 2), "bar_cut": (25, 5)}
FILES = ("results.xdmf", "results.xdmf2")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("xdmf")
    return {name: run_scene(short_scene(name, base, *se), base / name) for name, se in RUNS.items()}


def _dims(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split())


def _dataset(folder: Path, ref: str, item: ET.Element) -> np.ndarray:
    """The whole dataset ``file:/path`` names, after checking the item's number type against it."""
    file, name = ref.strip().split(":", 1)
    assert not Path(file).is_absolute(), f"{ref}: not a relative path"
    with h5py.File(folder / file, "r") as f:
        assert name in f, f"{ref}: no such dataset"
        data = f[name][()]
    kind = {"Float": "f", "Int": "i", "UInt": "u", "Char": "i", "UChar": "u"}[item.get("NumberType", "Float")]
    assert (data.dtype.kind if data.dtype.kind != "b" else "u") == kind, f"{ref}: {data.dtype} vs {item.attrib}"
    assert data.dtype.itemsize == int(item.get("Precision", "4")), f"{ref}: {data.dtype} vs {item.attrib}"
    return data


def resolve(item: ET.Element, folder: Path) -> np.ndarray:
    """A DataItem's values: a whole HDF5 dataset, the Xdmf3 form ``file:/path|start:stride:count:dims`` or a
    HyperSlab of one, each checked for the shapes it declares."""
    declared = _dims(item.get("Dimensions"))
    if item.get("ItemType") == "HyperSlab":
        select, whole = list(item)
        data = _dataset(folder, whole.text, whole)
        assert data.shape == _dims(whole.get("Dimensions")), whole.text
        start, stride, count = np.array(select.text.split(), int).reshape(3, data.ndim)
        assert _dims(select.get("Dimensions")) == (3, data.ndim)
    else:
        assert item.get("Format") == "HDF", item.attrib
        ref, _, part = item.text.partition("|")
        data = _dataset(folder, ref, item)
        if not part:
            assert data.shape == declared, f"{ref}: {data.shape} declared {declared}"
            return data
        start, stride, count, dims = (np.array(p.split(), int) for p in part.split(":"))
        assert tuple(dims) == data.shape, f"{ref}: dims {dims} of a {data.shape} dataset"
    window = tuple(slice(b, b + s * c, s) for b, s, c in zip(start, stride, count, strict=True))
    values = data[window]
    assert values.size == np.prod(declared), f"{item.attrib}: {values.shape} into {declared}"
    return values.reshape(declared)


def _grids(path: Path) -> list[ET.Element]:
    root = ET.parse(path).getroot()
    assert root.tag == "Xdmf" and root.get("Version") == ("3.0" if path.suffix == ".xdmf" else "2.0")
    (series,) = root.find("Domain")
    assert (series.get("GridType"), series.get("CollectionType")) == ("Collection", "Temporal")
    return list(series)


def _pvd(post: Path) -> list[tuple[float, str]]:
    return [(float(d.get("timestep")), d.get("file")) for d in ET.parse(post / "results.pvd").getroot().iter("DataSet")]


@pytest.mark.parametrize("file", FILES)
@pytest.mark.parametrize("name", RUNS)
def test_every_step_of_the_xdmf_resolves_to_what_its_vtu_holds(runs, name, file):
    post = runs[name] / "post"
    grids, steps = _grids(post / file), _pvd(post)
    assert len(grids) == len(steps)
    for grid, (t, vtu_name) in zip(grids, steps, strict=True):
        assert float(grid.find("Time").get("Value")) == t
        assert f"{grid.get('Name')}.vtu" == vtu_name
        vtu = meshio.read(post / vtu_name)
        hexes = resolve(grid.find("Topology/DataItem"), post)
        assert grid.find("Topology").get("TopologyType") == "Hexahedron"
        np.testing.assert_array_equal(hexes, vtu.cells_dict["hexahedron"], err_msg=f"{vtu_name}: hexes")
        np.testing.assert_array_equal(resolve(grid.find("Geometry/DataItem"), post), vtu.points,
                                      err_msg=f"{vtu_name}: points")
        cell = {k: v[0] for k, v in vtu.cell_data.items()}
        for attr in grid.findall("Attribute"):
            field = attr.get("Name")
            held = vtu.point_data if attr.get("Center") == "Node" else cell
            if field not in held:  # results.h5 holds velocity whether or not output.fields names it
                assert field == "velocity", f"{vtu_name}: {field} is in the XDMF, not in the VTU"
                continue
            np.testing.assert_array_equal(resolve(attr.find("DataItem"), post), held[field],
                                          err_msg=f"{vtu_name}: {field}")
        names = {a.get("Name") for a in grid.findall("Attribute")}
        assert set(vtu.point_data) | set(cell) <= names, f"{vtu_name}: the XDMF misses {set(cell) - names}"


def test_a_cut_run_has_a_grid_per_topology_with_its_own_nodes(runs):
    post = runs["bar_cut"] / "post"
    with h5py.File(runs["bar_cut"] / "results.h5", "r") as f:
        topologies = [k for k in f["topologies"] if f["topologies"][k]["fields/step"].shape[0]]
    seen = set()
    for grid in _grids(post / "results.xdmf"):
        ref = grid.find("Topology/DataItem").text
        seen.add(ref.split(":", 1)[1])
    assert seen == {"/mesh/hexes", *(f"/topologies/{k}/hexes" for k in topologies)}, seen
    assert len(topologies) >= 1


def test_xdmf_paths_are_relative_so_a_moved_run_still_opens(runs, tmp_path):
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(runs["bar"], moved)
    grid = _grids(moved / "post" / "results.xdmf2")[-1]
    u = resolve(grid.find("Attribute[@Name='displacement']/DataItem"), moved / "post")
    with h5py.File(moved / "results.h5", "r") as f:
        np.testing.assert_array_equal(u, f["fields/displacement"][-1])
