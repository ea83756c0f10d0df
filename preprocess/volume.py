"""A labelled voxel volume and its index-to-world map, and the readers for the formats users bring.

``world = origin + direction @ (spacing * index)`` for a voxel centre at integer ``index`` (i, j, k);
``labels[i, j, k]`` is indexed x-fastest-last (i along the first image axis). The readers use VTK's
image readers (VTI, MetaImage, NRRD, NIfTI), NumPy and h5py; none parses a format by hand.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

#: Refuse label volumes larger than this many voxels (memory guard; 512^3 * 4 = 2 GiB of int32).
MAX_VOXELS = 512**3 * 2

VTK_SUFFIXES = {".vti": "vtkXMLImageDataReader", ".mha": "vtkMetaImageReader", ".mhd": "vtkMetaImageReader",
                ".nii": "vtkNIFTIImageReader", ".nii.gz": "vtkNIFTIImageReader"}
#: vtkNrrdReader (VTK 9.7) reads a 3-D NRRD's first axis as vector components, so NRRD goes through pynrrd.
NRRD_SUFFIXES = (".nrrd", ".nhdr")
NUMPY_SUFFIXES = (".npy", ".npz")
HDF5_SUFFIXES = (".h5", ".hdf5")


@dataclass(frozen=True, eq=False)
class Volume:
    labels: np.ndarray  #: (nx, ny, nz) int32 label values
    spacing: np.ndarray  #: (3,) float64 voxel size along each image axis [m]
    origin: np.ndarray  #: (3,) float64 world position of voxel (0, 0, 0)'s centre [m]
    direction: np.ndarray  #: (3, 3) float64, columns are the image axes in world coordinates
    provenance: dict = field(default_factory=dict)

    def index_to_world(self, index: np.ndarray) -> np.ndarray:
        return self.origin + (np.asarray(index, dtype=np.float64) * self.spacing) @ self.direction.T


def suffix_of(path: Path) -> str:
    name = path.name.lower()
    return ".nii.gz" if name.endswith(".nii.gz") else path.suffix.lower()


def supported_suffixes() -> tuple[str, ...]:
    return tuple(VTK_SUFFIXES) + NRRD_SUFFIXES + NUMPY_SUFFIXES + HDF5_SUFFIXES


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_volume(path: Path, spacing=None, origin=None, direction=None, field_name: str = "volume.path") -> Volume:
    """Read a label volume. ``spacing``/``origin``/``direction`` are needed for NumPy files only.

    Raises InputError naming the file and what is wrong with it.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, field_name, "file not found")
    suffix = suffix_of(path)
    if suffix in NUMPY_SUFFIXES:
        labels = _read_numpy(path)
        geometry = (spacing, origin, direction)
    elif suffix in HDF5_SUFFIXES:
        labels, geometry = _read_hdf5(path)
        geometry = tuple(g if o is None else o for g, o in zip(geometry, (spacing, origin, direction), strict=False))
    elif suffix in VTK_SUFFIXES or suffix in NRRD_SUFFIXES:
        labels, geometry = _read_nrrd(path) if suffix in NRRD_SUFFIXES else _read_vtk(path, VTK_SUFFIXES[suffix])
        if spacing is not None:
            raise InputError(path, "volume.spacing", f"{suffix} files carry their spacing; remove volume.spacing")
    else:
        known = ", ".join(supported_suffixes())
        raise InputError(path, field_name, f"unsupported format {suffix!r}; use one of {known}")
    sp, org, dirn = geometry
    if sp is None:
        raise InputError(path, "volume.spacing", f"{suffix} files carry no voxel size: give volume.spacing")
    return make_volume(labels, sp, org, dirn, path=path,
                       provenance={"source": str(path), "format": suffix, "sha256": file_sha256(path)})


def make_volume(labels, spacing, origin=None, direction=None, path: Path | str = "<volume>",
                provenance: dict | None = None) -> Volume:
    """Validate and normalise a label array and its geometry into a Volume."""
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise InputError(path, "labels", f"a label volume must be 3-D, got {labels.ndim}-D shape {labels.shape}")
    if labels.size == 0:
        raise InputError(path, "labels", f"the volume is empty (shape {labels.shape})")
    if labels.size > MAX_VOXELS:
        raise InputError(path, "labels", f"{labels.size} voxels exceed the limit of {MAX_VOXELS}")
    if labels.dtype.kind == "b":
        labels = labels.astype(np.int32)
    if labels.dtype.kind not in "iu":
        raise InputError(path, "labels", f"labels must be integers, got {labels.dtype} (a probability map?)")
    if labels.dtype.kind == "u" and labels.dtype.itemsize >= 4 and labels.max() > np.iinfo(np.int32).max:
        raise InputError(path, "labels", "label values exceed int32")
    spacing = _vector(spacing, path, "spacing")
    if np.any(spacing <= 0.0):
        raise InputError(path, "spacing", f"voxel spacing must be positive, got {spacing.tolist()}")
    origin = np.zeros(3) if origin is None else _vector(origin, path, "origin")
    if direction is None:
        direction = np.eye(3)
    direction = np.asarray(direction, dtype=np.float64)
    if direction.shape != (3, 3) or not np.all(np.isfinite(direction)):
        raise InputError(path, "direction", "direction must be a finite 3x3 matrix")
    if abs(np.linalg.det(direction)) < 1e-9:
        raise InputError(path, "direction", "direction matrix is singular")
    return Volume(labels=np.ascontiguousarray(labels, dtype=np.int32), spacing=spacing, origin=origin,
                  direction=direction, provenance=dict(provenance or {}))


def _vector(value, path, name: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(path, name, f"must be 3 numbers, got {value!r}") from None
    if v.shape != (3,):
        raise InputError(path, name, f"must be 3 numbers, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise InputError(path, name, f"must be finite, got {v.tolist()}")
    return v


def _read_numpy(path: Path) -> np.ndarray:
    try:
        data = np.load(path, allow_pickle=False)
        if isinstance(data, np.lib.npyio.NpzFile):
            with data:
                keys = list(data.keys())
                key = "labels" if "labels" in keys else (keys[0] if len(keys) == 1 else None)
                if key is None:
                    raise InputError(path, "labels", f"npz holds {keys}; name the label array 'labels'")
                return data[key]
        return data
    except InputError:
        raise
    except Exception as exc:  # numpy raises ValueError/EOFError/OSError/BadZipFile on broken files
        raise InputError(path, "labels", f"cannot read as {path.suffix}: {_one_line(exc)}") from None


def _read_hdf5(path: Path):
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if "labels" not in f:
                raise InputError(path, "labels", "HDF5 file has no 'labels' dataset")
            d = f["labels"]
            labels = d[()]
            attrs = {k: d.attrs.get(k, f.attrs.get(k)) for k in ("spacing", "origin", "direction")}
    except InputError:
        raise
    except Exception as exc:
        raise InputError(path, "labels", f"cannot read HDF5: {_one_line(exc)}") from None
    direction = attrs["direction"]
    if direction is not None:
        direction = np.asarray(direction, dtype=np.float64).reshape(3, 3)
    return labels, (attrs["spacing"], attrs["origin"], direction)


def _read_nrrd(path: Path):
    import nrrd

    try:
        data, header = nrrd.read(str(path), index_order="F")
    except Exception as exc:  # pynrrd raises NRRDError, ValueError, OSError on broken files
        raise InputError(path, "volume.path", f"cannot read NRRD: {_one_line(exc)}") from None
    if data.ndim != 3:
        raise InputError(path, "labels", f"a label volume must be 3-D, got {data.ndim}-D shape {data.shape}")
    dirs = header.get("space directions")
    if dirs is not None:
        dirs = np.asarray(dirs, dtype=np.float64)  # rows: world vector of one index step per axis
        spacing = np.linalg.norm(dirs, axis=1)
        direction = (dirs / spacing[:, None]).T
    else:
        spacing = np.asarray(header.get("spacings", [1.0, 1.0, 1.0]), dtype=np.float64)
        direction = np.eye(3)
    origin = np.asarray(header.get("space origin", np.zeros(3)), dtype=np.float64)
    return data, (spacing, origin, direction)


class _VtkErrors:
    """Collects VTK error events so a broken file becomes an InputError, not console noise."""

    def __init__(self):
        self.messages: list[str] = []

    def __call__(self, obj, event, *args):
        self.messages.append(event)


def _read_vtk(path: Path, reader_name: str):
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    vtk.vtkObject.GlobalWarningDisplayOff()
    reader = getattr(vtk, reader_name)()
    errors = _VtkErrors()
    reader.AddObserver("ErrorEvent", errors)
    reader.AddObserver("WarningEvent", errors)
    if hasattr(reader, "CanReadFile") and reader_name != "vtkXMLImageDataReader" and not reader.CanReadFile(str(path)):
        raise InputError(path, "volume.path", f"not a readable {path.suffix} file")
    reader.SetFileName(str(path))
    try:
        reader.Update()
    except Exception as exc:
        raise InputError(path, "volume.path", f"cannot read: {_one_line(exc)}") from None
    img = reader.GetOutput()
    if img is None or img.GetPointData() is None or img.GetPointData().GetScalars() is None:
        raise InputError(path, "labels", "file holds no image scalars (truncated or corrupted?)")
    if errors.messages and reader.GetErrorCode() != 0:
        raise InputError(path, "volume.path", "VTK reader reported an error (truncated or corrupted file?)")
    dims = img.GetDimensions()
    scalars = img.GetPointData().GetScalars()
    if scalars.GetNumberOfComponents() != 1:
        raise InputError(path, "labels", f"expected one label per voxel, got {scalars.GetNumberOfComponents()}")
    flat = vtk_to_numpy(scalars)
    if flat.size != dims[0] * dims[1] * dims[2]:
        raise InputError(path, "labels", f"header says {dims} voxels but the file holds {flat.size} values")
    labels = flat.reshape(dims[2], dims[1], dims[0]).transpose(2, 1, 0).copy()
    spacing = np.array(img.GetSpacing(), dtype=np.float64)
    origin = np.array(img.GetOrigin(), dtype=np.float64)
    direction = np.array([[img.GetDirectionMatrix().GetElement(i, j) for j in range(3)] for i in range(3)])
    if reader_name == "vtkNIFTIImageReader":
        # VTK keeps the NIfTI sform (else qform) apart from the image: world = M (origin + spacing * index)
        m = reader.GetSFormMatrix() or reader.GetQFormMatrix()
        if m is not None:
            M = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
            origin = M[:3, :3] @ origin + M[:3, 3]
            direction = M[:3, :3] @ direction
    return labels, (spacing, origin, direction)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]
