"""The Stanford Armadillo of the paper's Figure 12, voxelised into three materials: a label volume for cutting.

    python -m workflows.armadillo [--deb libcgal-demo_*.deb] [--out workflows/data/armadillo_labels.nii.gz]

The surface is ``data/meshes/armadillo.off`` inside ``/usr/share/doc/libcgal-dev/data.tar.gz`` of Debian's
``libcgal-demo`` package. It is read from the installed package, or from the ``.deb`` itself (``apt-get download
libcgal-demo`` needs no root; ``make armadillo`` does that). Nothing is fetched from anywhere else.

How the volume is made:
- meshio reads the OFF surface;
- it is scaled so the figure stands ``--height`` tall (20 cm) on z = 0;
- VTK voxelises it (vtkPolyDataToImageStencil, ``--voxel`` edge);
- ``--layout layers`` (default): the inside is split into three layers by the Euclidean distance to the
  outside (SciPy): 1 skin (within ``--skin`` of the surface), 2 flesh, 3 a core deeper than ``--core``. A soft
  shell over a stiffer core;
- ``--layout regions``: three regions by height, each a material through and through: 1 the legs (below
  ``REGION_HEIGHTS[0]`` of the height), 2 the torso, 3 the head and shoulders (above ``REGION_HEIGHTS[1]``).
  A cut inside the torso stays in one sub-domain: the paper's Figure 12 is "a large-scale cutting operation in
  a single FEM domain" of the three-material Armadillo (`armadillo_single_cut.yaml`).

Label 0 is outside.

    python -m workflows.armadillo --deb libcgal-demo.deb --layout regions --out workflows/data/armadillo_regions.nii.gz
"""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
import tarfile
from pathlib import Path

import numpy as np

INSTALLED = Path("/usr/share/doc/libcgal-dev/data.tar.gz")
MEMBER = "data/meshes/armadillo.off"
DEFAULT_OUT = Path(__file__).parent / "data" / "armadillo_labels.nii.gz"
LABELS = {1: "skin", 2: "flesh", 3: "core"}
REGION_LABELS = {1: "legs", 2: "torso", 3: "head"}
#: the regions' bounds, as fractions of the figure's height (the torso: from the hips to the shoulders)
REGION_HEIGHTS = (0.35, 0.66)
LAYOUTS = ("layers", "regions")


def off_from_package(deb: Path | None = None) -> bytes:
    """armadillo.off's bytes, from the installed libcgal-demo, or from its .deb (dpkg-deb --fsys-tarfile)."""
    if deb is None and INSTALLED.is_file():
        data = INSTALLED.read_bytes()
    elif deb is not None:
        fs = subprocess.run(["dpkg-deb", "--fsys-tarfile", str(deb)], check=True, capture_output=True).stdout
        with tarfile.open(fileobj=io.BytesIO(fs)) as t:
            data = t.extractfile("./usr/share/doc/libcgal-dev/data.tar.gz").read()
    else:
        raise FileNotFoundError(f"{INSTALLED} is not here: install libcgal-demo, or pass --deb "
                                "(apt-get download libcgal-demo)")
    with tarfile.open(fileobj=io.BytesIO(data)) as t:
        return t.extractfile(MEMBER).read()


def read_off(text: bytes) -> tuple[np.ndarray, np.ndarray]:
    """(points (P, 3), triangles (T, 3)) of an OFF surface (meshio)."""
    import tempfile

    import meshio

    with tempfile.NamedTemporaryFile(suffix=".off") as f:
        f.write(text)
        f.flush()
        mesh = meshio.read(f.name)
    return np.asarray(mesh.points, np.float64), np.asarray(mesh.cells_dict["triangle"], np.int64)


def voxelise(points: np.ndarray, triangles: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(inside mask (nx, ny, nz) bool, origin (3,)): voxel centres inside the closed surface (VTK stencil)."""
    import vtk
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy

    lo, hi = points.min(axis=0) - voxel, points.max(axis=0) + voxel
    dims = np.ceil((hi - lo) / voxel).astype(int) + 1
    poly = vtk.vtkPolyData()
    pts = vtk.vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(points), deep=True))
    poly.SetPoints(pts)
    cells = vtk.vtkCellArray()
    conn = np.hstack([np.full((len(triangles), 1), 3), triangles]).ravel()
    cells.ImportLegacyFormat(numpy_to_vtkIdTypeArray(np.ascontiguousarray(conn, dtype=np.int64), deep=True))
    poly.SetPolys(cells)
    image = vtk.vtkImageData()
    image.SetDimensions(*dims.tolist())
    image.SetSpacing(voxel, voxel, voxel)
    image.SetOrigin(*lo.tolist())
    image.AllocateScalars(vtk.VTK_UNSIGNED_CHAR, 1)
    image.GetPointData().GetScalars().Fill(1)
    stencil_source = vtk.vtkPolyDataToImageStencil()
    stencil_source.SetInputData(poly)
    stencil_source.SetOutputOrigin(*lo.tolist())
    stencil_source.SetOutputSpacing(voxel, voxel, voxel)
    stencil_source.SetOutputWholeExtent(image.GetExtent())
    stencil = vtk.vtkImageStencil()
    stencil.SetInputData(image)
    stencil.SetStencilConnection(stencil_source.GetOutputPort())
    stencil.ReverseStencilOff()
    stencil.SetBackgroundValue(0)
    stencil.Update()
    values = vtk_to_numpy(stencil.GetOutput().GetPointData().GetScalars())
    return values.reshape(dims[::-1]).transpose(2, 1, 0) > 0, lo


def layered_labels(inside: np.ndarray, voxel: float, skin: float, core: float) -> np.ndarray:
    """uint8 labels by depth below the surface: 1 within ``skin``, 3 deeper than ``core``, 2 between."""
    from scipy import ndimage

    depth = ndimage.distance_transform_edt(inside) * voxel  # to the nearest outside voxel centre
    labels = np.where(depth > core, 3, np.where(depth > skin, 2, 1)).astype(np.uint8)
    labels[~inside] = 0
    return labels


def region_labels(inside: np.ndarray, origin: np.ndarray, voxel: float, height: float,
                  bounds: tuple[float, float] = REGION_HEIGHTS) -> np.ndarray:
    """uint8 labels by the height of each voxel centre (z, the figure standing on z = 0): 1 below
    ``bounds[0] * height``, 3 from ``bounds[1] * height`` up, 2 between."""
    z = origin[2] + voxel * np.arange(inside.shape[2])
    band = np.where(z < bounds[0] * height, 1, np.where(z < bounds[1] * height, 2, 3)).astype(np.uint8)
    labels = np.broadcast_to(band, inside.shape).copy()
    labels[~inside] = 0
    return labels


def build(out: Path = DEFAULT_OUT, deb: Path | None = None, height: float = 0.2, voxel: float = 0.004,
          skin: float = 0.006, core: float = 0.016, layout: str = "layers") -> tuple[Path, np.ndarray]:
    if layout not in LAYOUTS:
        raise ValueError(f"layout: one of {', '.join(LAYOUTS)}, got {layout!r}")
    import nibabel as nib

    points, triangles = read_off(off_from_package(deb))
    # the figure stands along its largest extent's axis in the file (y); make that z, feet on z = 0
    extent = points.max(axis=0) - points.min(axis=0)
    up = int(np.argmax(extent))
    order = [a for a in range(3) if a != up] + [up]
    points = points[:, order]
    points = (points - points.min(axis=0)) * (height / extent[up])
    inside, origin = voxelise(points, triangles, voxel)
    labels = layered_labels(inside, voxel, skin, core) if layout == "layers" else \
        region_labels(inside, origin, voxel, height)
    affine = np.diag([voxel * 1000.0] * 3 + [1.0])  # millimetres, as NIfTI readers expect
    affine[:3, 3] = origin * 1000.0
    img = nib.Nifti1Image(labels, affine)
    img.header.set_xyzt_units("mm")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name("." + out.name + ".tmp.nii.gz")
    nib.save(img, str(tmp))
    tmp.replace(out)
    return out, labels


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--deb", type=Path, default=None, help="libcgal-demo's .deb (default: the installed package)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--height", type=float, default=0.2, help="the figure's height [m]")
    p.add_argument("--voxel", type=float, default=0.004, help="voxel edge [m]")
    p.add_argument("--layout", choices=LAYOUTS, default="layers",
                   help="three layers by depth (skin, flesh, core) or three regions by height (legs, torso, head)")
    args = p.parse_args(argv)
    try:
        path, labels = build(args.out, args.deb, args.height, args.voxel, layout=args.layout)
    except (FileNotFoundError, subprocess.CalledProcessError, KeyError) as exc:
        print(f"armadillo: error: {exc}", file=sys.stderr)
        return 2
    names = LABELS if args.layout == "layers" else REGION_LABELS
    counts = {names[k]: int((labels == k).sum()) for k in names}
    print(f"armadillo: {labels.shape} label map -> {path}; voxels {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
