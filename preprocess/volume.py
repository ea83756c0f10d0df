"""A labelled voxel volume and its index-to-world map, and the readers for the formats users bring.

``world = origin + direction @ (spacing * index)`` for a voxel centre at integer ``index`` (i, j, k);
``labels[i, j, k]`` has i along the first image axis. World coordinates are the file's own physical
space (``Volume.space``: NIfTI is RAS, NRRD says, MetaImage/VTI are LPS by ITK/Slicer convention), kept
exactly, so outputs overlay the original image.

Readers: NIfTI through nibabel (sform, else qform, exactly as nibabel's ``affine``), NRRD and Slicer
``.seg.nrrd`` through pynrrd, VTI and MetaImage through VTK, NumPy and h5py. None parses image data by
hand; MetaImage and VTI payloads are checked against their headers because VTK reads a short or
lying file without complaint. Every failure is an :class:`InputError` naming the file.

A 3-D array with an axis of one voxel is a thin object (a 10x1x1 bar, a plate one voxel thick), valid
like any other; a 2-D image is refused only where the file says it is 2-D: a 2-D array (NumPy, HDF5),
NIfTI ``dim[0] = 2``, NRRD ``dimension: 2``, MetaImage ``NDims = 2``. VTI has no such declaration (its
extent always has 3 axes), so a one-slice VTI is a thin volume.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import hashlib
import os
import re
import stat
import tempfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

#: Default memory guard: 2 * 512^3 voxels (1 GiB of int32 labels). Override with HEXCUT_MAX_VOXELS.
DEFAULT_MAX_VOXELS = 2 * 512**3

NIFTI_SUFFIXES = (".nii", ".nii.gz")
NRRD_SUFFIXES = (".nrrd", ".nhdr")
VTK_SUFFIXES = {".vti": "vtkXMLImageDataReader", ".mha": "vtkMetaImageReader", ".mhd": "vtkMetaImageReader"}
NUMPY_SUFFIXES = (".npy", ".npz")
HDF5_SUFFIXES = (".h5", ".hdf5")


def max_voxels() -> int:
    value = os.environ.get("HEXCUT_MAX_VOXELS")
    return int(value) if value else DEFAULT_MAX_VOXELS


def memory_limit_bytes() -> int:
    """The memory guard in bytes: the voxel limit as int32 labels (1 GiB by default)."""
    return 4 * max_voxels()


def format_bytes(n: float) -> str:
    """``3.7 GiB``: a byte count for messages."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024.0:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024.0
    return f"{n:.1f} PiB" if n < 1e6 else f"{n:.3g} PiB"


_FILE_KINDS = ((stat.S_ISFIFO, "a FIFO"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def check_regular_file(path, field_name: str = "volume.path", what: str = "file") -> None:
    """Refuse, before anything opens it, a path that is missing or is not a regular file (through symlinks):
    a FIFO would hang a reader, /dev/zero would be read until memory runs out. One check for every path a
    scene names (the scene file, the volume, a label table, a volume's detached data file)."""
    path = Path(path)
    shown = str(path) if len(str(path)) <= 200 else f"{str(path)[:197]}..."
    try:
        st = os.stat(path)  # follows symlinks: a link to a device is judged as the device
    except ValueError:  # os.stat's own check
        raise InputError(shown.replace("\0", "\\0"), field_name, "path contains a NUL character") from None
    except OSError as exc:
        if exc.errno == errno.ENOENT:
            if os.path.islink(path):
                raise InputError(shown, field_name, f"{what} not found (a symlink to {os.readlink(path)[:80]}, "
                                 "which does not exist)") from None
            raise InputError(shown, field_name, f"{what} not found") from None
        if exc.errno == errno.ELOOP:
            raise InputError(shown, field_name, "is a symlink loop (it never reaches a file)") from None
        if exc.errno == errno.ENOTDIR:
            raise InputError(shown, field_name, f"{what} not found (a folder on its path is a file)") from None
        if exc.errno == errno.ENAMETOOLONG:
            raise InputError(shown, field_name, f"path too long ({len(str(path))} characters)") from None
        raise InputError(shown, field_name, f"cannot be read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(shown, field_name, "is a directory, not a file")
    if not stat.S_ISREG(st.st_mode):
        kind = next((name for test, name in _FILE_KINDS if test(st.st_mode)), "not a plain file")
        via = f", through a symlink to {os.path.realpath(path)[:80]}" if os.path.islink(path) else ""
        raise InputError(shown, field_name, f"is not a regular file ({kind}{via}); give the path of a file")
    try:  # a regular file: opening it cannot block
        os.close(os.open(path, os.O_RDONLY))
    except OSError as exc:  # EACCES (chmod 000): the input's problem, exit 2, not a failing environment
        raise InputError(shown, field_name, f"{what} cannot be read: {exc.strerror or exc} "
                         f"(errno {exc.errno})") from None


def _short_data(path, shape, dtype, want: int, have: int, where: str = "") -> InputError:
    """The one-line error for a header that promises more data than the file holds."""
    where = f" {where}" if where else ""
    return InputError(path, "volume.path", f"the header says {'x'.join(map(str, shape))} voxels of {np.dtype(dtype)} "
                      f"= {want} bytes of data, but the file holds {have} bytes{where} (truncated, or a header "
                      "that lies about its size)")


#: bytes a compressed payload may decompress to beyond its header's count where the format tolerates more (a
#: NIfTI's trailing bytes, NRRD's ``byte skip: -1``) before it is refused as a bomb or a lying header
DECOMPRESS_SLACK = 1 << 16


def _decompressed_size(path, source: Path, start: int, codec: str, bound: int, line_skip: int = 0) -> int:
    """How many bytes the ``codec`` (gzip, bzip2) stream in ``source`` from byte ``start`` (after ``line_skip``
    lines) decompresses to, counted no further than ``bound + 1``: each call's output is capped, so a compression
    bomb costs neither memory nor time beyond ``bound``. gzip members that follow one another all count, as gzip
    reads them. Damaged data is an InputError naming ``path``."""
    import bz2

    have, chunk_size = 0, 1 << 20
    try:
        with open(source, "rb") as f:
            f.seek(start)
            for _ in range(line_skip):
                f.readline()
            if codec == "bzip2":
                d = bz2.BZ2Decompressor()
                while have <= bound and not d.eof:
                    data = f.read(chunk_size) if d.needs_input else b""
                    if d.needs_input and not data:
                        break
                    have += len(d.decompress(data, bound + 1 - have))
                return have
            d, pending = zlib.decompressobj(zlib.MAX_WBITS | 16), b""
            while have <= bound:
                if not pending:
                    pending = f.read(chunk_size)
                    if not pending:
                        break
                have += len(d.decompress(pending, bound + 1 - have))
                pending = d.unconsumed_tail
                if d.eof:  # another gzip member may follow
                    pending = d.unused_data + pending
                    while len(pending) < 2 and (more := f.read(chunk_size)):
                        pending += more
                    if pending[:2] != b"\x1f\x8b":
                        break
                    d = zlib.decompressobj(zlib.MAX_WBITS | 16)
    except (zlib.error, OSError, EOFError) as exc:
        raise InputError(path, "volume.path", f"the compressed data is corrupted: {_one_line(exc)}") from None
    return have


def _check_decompressed(path, shape, dtype, codec: str, source: Path, start: int, want: int, skip: int = 0,
                        slack: int = 0, line_skip: int = 0) -> None:
    """The compressed payload must decompress to ``skip + want`` bytes (up to ``slack`` more where the format
    allows it), checked before any reader decompresses it: more is a compression bomb or a lying header, and is
    refused after ``skip + want + slack + 1`` bytes; less is a truncated file or a lying header."""
    bound = skip + want + slack
    have = _decompressed_size(path, source, start, codec, bound, line_skip)
    if have > bound:
        parts = [f"{skip} before the data"] * bool(skip) + [f"{want} of data"] + [f"{slack} to spare"] * bool(slack)
        sum_of = f" ({' + '.join(parts)})" if len(parts) > 1 else ""
        raise InputError(path, "volume.path", f"the header says {'x'.join(map(str, shape))} voxels of "
                         f"{np.dtype(dtype)} = {want} bytes of data, but its {codec} data decompresses to more than "
                         f"{bound} bytes{sum_of}; decompression stopped there (a compression bomb, or a header that "
                         "lies about its size)")
    if have < skip + want:
        raise _short_data(path, shape, dtype, want, max(0, have - skip), "once decompressed")


@dataclass(frozen=True)
class Segment:
    """One segment of a Slicer segmentation (``.seg.nrrd``)."""

    name: str
    label: int  #: its value in the returned label map
    layer: int = 0  #: layer in the file (4-D files keep overlapping segments in separate layers)
    file_value: int = 0  #: its value within that layer in the file


@dataclass(frozen=True, eq=False)
class Volume:
    labels: np.ndarray  #: (nx, ny, nz) int32 label values
    spacing: np.ndarray  #: (3,) float64 voxel size along each image axis [m]
    origin: np.ndarray  #: (3,) float64 world position of voxel (0, 0, 0)'s centre [m]
    direction: np.ndarray  #: (3, 3) float64, columns are the image axes in world coordinates
    provenance: dict = field(default_factory=dict)
    segments: tuple[Segment, ...] = ()  #: named segments (Slicer), empty for plain label maps
    space: str = ""  #: the world frame's name when the file gives one ("RAS", "LPS")

    def index_to_world(self, index: np.ndarray) -> np.ndarray:
        return self.origin + (np.asarray(index, dtype=np.float64) * self.spacing) @ self.direction.T

    def affine(self) -> np.ndarray:
        """(4, 4) index-to-world matrix, as NIfTI/nibabel write it."""
        a = np.eye(4)
        a[:3, :3] = self.direction * self.spacing
        a[:3, 3] = self.origin
        return a


@dataclass(frozen=True, eq=False)
class Image:
    """What a reader returns before label checks: the voxel array in any dtype and its geometry."""

    array: np.ndarray
    spacing: np.ndarray | None
    origin: np.ndarray | None
    direction: np.ndarray | None
    space: str = ""
    segments: tuple[Segment, ...] = ()
    unit: str = ""  #: length unit the file declares ("mm", "m", "um"), "" when it declares none


#: metres per length unit; a volume's world coordinates are in metres once read
UNITS = {"m": 1.0, "mm": 1e-3, "um": 1e-6}
_UNIT_NAMES = {"mm": "mm", "millimeter": "mm", "millimetre": "mm", "m": "m", "meter": "m", "metre": "m",
               "um": "um", "micron": "um", "micrometer": "um", "µm": "um"}


def suffix_of(path: Path) -> str:
    name = path.name.lower()
    for double in (".nii.gz", ".seg.nrrd"):
        if name.endswith(double):
            return ".nrrd" if double == ".seg.nrrd" else double
    return path.suffix.lower()


def supported_suffixes() -> tuple[str, ...]:
    return NIFTI_SUFFIXES + NRRD_SUFFIXES + tuple(VTK_SUFFIXES) + NUMPY_SUFFIXES + HDF5_SUFFIXES


def file_sha256(path: Path) -> str:
    """The file's SHA-256, hashed once per process while its size, mtime and inode stay the same (every stage
    of a run asks for its source's digest; a CT volume takes seconds to hash)."""
    st = Path(path).stat()
    return _sha256_of(str(Path(path).resolve()), st.st_size, st.st_mtime_ns, st.st_ino)


@functools.lru_cache(maxsize=64)
def _sha256_of(path: str, size: int, mtime_ns: int, inode: int) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_image(path: Path, field_name: str = "volume.path") -> Image:
    """Read any supported image (labels or not) with its geometry. Raises InputError."""
    path = Path(path)
    check_regular_file(path, field_name)
    suffix = suffix_of(path)
    readers = {**dict.fromkeys(NIFTI_SUFFIXES, _read_nifti), **dict.fromkeys(NRRD_SUFFIXES, _read_nrrd),
               **dict.fromkeys(VTK_SUFFIXES, _read_vtk), **dict.fromkeys(NUMPY_SUFFIXES, _read_numpy),
               **dict.fromkeys(HDF5_SUFFIXES, _read_hdf5)}
    if suffix not in readers:
        known = ", ".join(supported_suffixes())
        raise InputError(path, field_name, f"unsupported format {suffix!r}; use one of {known}")
    if path.stat().st_size == 0:  # before a reader says "StopIteration" or "file signature not found"
        raise InputError(path, field_name, "the file is empty (0 bytes)")
    try:
        return readers[suffix](path)
    except InputError:
        raise
    except MemoryError:
        raise InputError(path, "labels", "not enough memory to read this volume") from None
    except Exception as exc:  # every library has its own errors for broken files
        raise InputError(path, field_name, f"cannot read as {suffix}: {_one_line(exc)}") from None


def segments_in(path: Path) -> tuple[Segment, ...]:
    """The named segments a file declares (Slicer .seg.nrrd, or a hexcut volume.h5), read from its header;
    empty for other files and for files that cannot be read (the reader reports those). A path that exists but
    is no regular file (a FIFO, a device, a directory, a symlink loop) is an InputError before it is opened."""
    path = Path(path)
    if not os.path.lexists(path):
        return ()  # the reader reports a missing file
    check_regular_file(path)  # the scene loader asks this first: a FIFO must not hang it
    try:
        if suffix_of(path) in NRRD_SUFFIXES:
            import nrrd

            header = nrrd.read_header(str(path))
            segments = _slicer_segments(path, header)
            if int(header.get("dimension", 3)) == 4 and segments:
                values = [s.file_value for s in segments]
                if len(set(values)) < len(values):  # as _flatten_layers renumbers them
                    segments = tuple(replace(s, label=k + 1) for k, s in enumerate(segments))
            return segments
        if suffix_of(path) in HDF5_SUFFIXES:
            import json

            import h5py

            with h5py.File(path, "r") as f:
                d = f.get("labels")
                if d is not None and "segments" in d.attrs:
                    return tuple(Segment(**s) for s in json.loads(d.attrs["segments"]))
    except InputError:
        raise
    except Exception:
        return ()
    return ()


def read_volume(path: Path, spacing=None, origin=None, direction=None, field_name: str = "volume.path",
                unit: str | None = None) -> Volume:
    """Read a label volume, its geometry in metres.

    ``spacing``/``origin``/``direction`` are for NumPy files (or HDF5 without them), in ``unit``.
    ``unit`` (m, mm, um) overrides the unit the file declares; with neither, metres.
    """
    path = Path(path)
    image = read_image(path, field_name)
    source = "volume.unit" if unit else "the file" if image.unit else "none: metres"
    unit = unit or image.unit or "m"
    scale = UNITS[unit]
    suffix = suffix_of(path)
    carries_geometry = suffix not in NUMPY_SUFFIXES + HDF5_SUFFIXES
    if carries_geometry and spacing is not None:
        raise InputError(path, "volume.spacing", f"{suffix} files carry their spacing; remove volume.spacing")
    sp = spacing if spacing is not None else image.spacing
    org = origin if origin is not None else image.origin
    dirn = direction if direction is not None else image.direction
    if sp is None:
        raise InputError(path, "volume.spacing", f"{suffix} files carry no voxel size: give volume.spacing")
    sp = _vector(sp, path, "spacing") * scale
    org = None if org is None else _vector(org, path, "origin") * scale
    return make_volume(image.array, sp, org, dirn, path=path, segments=image.segments, space=image.space,
                       provenance={"source": str(path), "format": suffix, "sha256": file_sha256(path),
                                   "unit": unit, "unit_declared_by_file": image.unit, "unit_source": source,
                                   "metres_per_unit": scale})


def make_volume(labels, spacing, origin=None, direction=None, path: Path | str = "<volume>",
                provenance: dict | None = None, segments=(), space: str = "") -> Volume:
    """Validate and normalise a label array and its geometry into a Volume."""
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise InputError(path, "labels", _not_3d(labels.shape))
    if labels.size == 0:
        raise InputError(path, "labels", f"the volume is empty (shape {labels.shape})")
    # an axis of one voxel is a thin 3-D object (a bar, a plate): only a file that says 2-D is an image
    _check_size(path, labels.shape)
    if labels.dtype.kind == "b":
        labels = labels.astype(np.int32)
    if labels.dtype.kind not in "iu":
        raise InputError(path, "labels", f"labels must be integers, got {labels.dtype} (a probability map?)")
    if labels.dtype.itemsize >= 4 and (labels.max() > np.iinfo(np.int32).max or labels.min() < np.iinfo(np.int32).min):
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
                  direction=direction, provenance=dict(provenance or {}), segments=tuple(segments), space=space)


def write_volume(path: Path, volume: Volume, attrs: dict | None = None) -> None:
    """hexcut's own volume file (``volume.h5``), readable by :func:`read_volume` with its geometry."""
    import json

    import h5py

    with h5py.File(path, "w") as f:
        d = f.create_dataset("labels", data=volume.labels, compression="gzip", compression_opts=1, shuffle=True,
                             chunks=True)
        d.attrs["spacing"] = volume.spacing
        d.attrs["origin"] = volume.origin
        d.attrs["direction"] = volume.direction
        d.attrs["index_to_world"] = volume.affine()
        d.attrs["space"] = volume.space
        d.attrs["axes"] = "labels[i, j, k]; world = origin + direction @ (spacing * [i, j, k])"
        seg = [{"name": s.name, "label": s.label, "layer": s.layer, "file_value": s.file_value}
               for s in volume.segments]
        d.attrs["segments"] = json.dumps(seg)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v


def _not_3d(shape, declared: str = "", ndim: int | None = None) -> str:
    """The message for an array, or a header (``declared`` names it), that is not 3-D."""
    shape = tuple(int(s) for s in shape)
    ndim = len(shape) if ndim is None else ndim
    what = f"{declared} declares" if declared else "got"
    if ndim == 2:
        thin = f", e.g. {shape + (1,)}" if len(shape) == 2 else ""
        return (f"{what} a 2-D image {shape} (one slice): give a 3-D label volume (a one-voxel-thick object is "
                f"3-D with an axis of size 1{thin})")
    return f"a label volume must be 3-D, {what} {ndim}-D shape {shape}"


def _check_size(path, shape, itemsize: int = 4) -> None:
    """Refuse, from the header and for any number of dimensions, more voxels than the memory guard allows."""
    n = 1
    for s in shape:
        n *= max(0, int(s))  # Python ints: a lying header cannot overflow the product
    if n > max_voxels():
        need = f"{format_bytes(n * itemsize)} to read" + (f" and {format_bytes(4 * n)} as int32 labels"
                                                          if itemsize != 4 else "")
        raise InputError(path, "labels", f"{'x'.join(map(str, shape))} = {n} voxels exceed the limit of "
                         f"{max_voxels()} (HEXCUT_MAX_VOXELS): it would need {need}; crop or downsample it first")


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


def _geometry_from_matrix(path, matrix: np.ndarray, origin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a (3, 3) matrix whose columns are one index step along each axis into spacing and direction."""
    matrix = np.asarray(matrix, dtype=np.float64)
    if not np.all(np.isfinite(matrix)):
        raise InputError(path, "direction", "the index-to-world matrix is not finite")
    spacing = np.linalg.norm(matrix, axis=0)
    if np.any(spacing <= 0.0):
        raise InputError(path, "spacing", f"voxel spacing must be positive, got {spacing.tolist()}")
    return spacing, np.asarray(origin, dtype=np.float64), matrix / spacing


# ----------------------------------------------------------------------------------------- NIfTI
def _read_nifti(path: Path) -> Image:
    import logging

    import nibabel as nib
    from nibabel.openers import ImageOpener

    quiet = logging.getLogger("hexcut.nifti")
    quiet.propagate = False
    quiet.addHandler(logging.NullHandler())
    logging.getLogger("nibabel").setLevel(logging.ERROR)  # its header fix-ups are reported here, as errors
    img = nib.load(str(path))
    header_class = type(img.header)
    with ImageOpener(str(path)) as f:
        raw = f.read(header_class.sizeof_hdr)
    try:  # nibabel repairs a damaged header on load; a damaged header is a damaged file here
        header_class(raw, check=False).check_fix(logger=quiet, error_level=30)
    except Exception as exc:
        raise InputError(path, "header", f"damaged NIfTI header: {_one_line(exc)}") from None
    shape = tuple(int(s) for s in img.shape)
    dtype = img.get_data_dtype()
    _check_size(path, shape, dtype.itemsize)  # any number of dimensions, before anything is read
    while len(shape) > 3 and shape[-1] == 1:  # (x, y, z, 1): a 3-D volume stored with a time axis
        shape = shape[:-1]
    if len(shape) != 3:  # dim[0] = 2: the file says it is a 2-D image
        raise InputError(path, "labels", _not_3d(img.shape, f"the header (dim[0] = {len(img.shape)})"))
    want = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    offset = int(getattr(img.dataobj, "offset", img.header["vox_offset"]))
    if suffix_of(path) == ".nii":
        have = path.stat().st_size - offset
        if have < want:
            raise _short_data(path, shape, dtype, want, max(0, have), f"after its {offset}-byte header")
    else:  # .nii.gz: the whole file is one gzip stream, header included; nibabel would read only `want` bytes
        _check_decompressed(path, shape, dtype, "gzip", path, 0, want, skip=offset, slack=DECOMPRESS_SLACK)
    try:
        data = np.asanyarray(img.dataobj).reshape(shape)
    except (OSError, ValueError, EOFError) as exc:  # a gzipped payload shorter than the header says
        m = re.search(r"Expected (\d+) bytes, got (\d+) bytes", str(exc))
        if m is None:
            raise
        raise _short_data(path, shape, dtype, int(m[1]), int(m[2]), "once decompressed") from None
    a = img.affine
    spacing, origin, direction = _geometry_from_matrix(path, a[:3, :3], a[:3, 3])
    unit = _UNIT_NAMES.get(str(img.header.get_xyzt_units()[0]), "")
    return Image(data, spacing, origin, direction, space="RAS", unit=unit)


# ------------------------------------------------------------------------------------------ NRRD
NRRD_SPACES = {"left-posterior-superior": "LPS", "right-anterior-superior": "RAS", "LPS": "LPS", "RAS": "RAS"}


def _read_nrrd(path: Path) -> Image:
    import nrrd

    from nrrd.reader import _determine_datatype

    with open(path, "rb") as fh:
        header = nrrd.read_header(fh)
        data_start = fh.tell()
    sizes = tuple(int(s) for s in header.get("sizes", ()))
    try:
        dtype = _determine_datatype(header)
    except Exception:  # a bad type or a missing endian: pynrrd names it below
        dtype = None
    _check_size(path, sizes, dtype.itemsize if dtype is not None else 1)  # any dimensions, before any read
    if int(header.get("dimension", len(sizes))) not in (3, 4) or len(sizes) not in (3, 4):
        declared = f"the header (dimension: {header.get('dimension', len(sizes))})"
        raise InputError(path, "labels", _not_3d(sizes, declared))
    data_file = header.get("datafile", header.get("data file"))
    if data_file is not None:  # a detached header (.nhdr): its data file is checked like the volume itself
        data_path = Path(data_file) if os.path.isabs(data_file) else path.parent / data_file
        check_regular_file(data_path, "data file")
    want = int(np.prod(sizes, dtype=np.int64)) * (dtype.itemsize if dtype is not None else 1)
    skips = int(header.get("byteskip", header.get("byte skip", 0))), int(header.get("lineskip",
                                                                              header.get("line skip", 0)))
    codec = {"gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2"}.get(str(header.get("encoding")))
    if dtype is not None and codec is not None and skips[0] >= -1 and skips[1] >= 0:
        # pynrrd decompresses all of it before comparing sizes: a bomb of 8^3 voxels filled memory
        source, start = (data_path, 0) if data_file is not None else (path, data_start)
        _check_decompressed(path, sizes, dtype, codec, source, start, want, skip=max(skips[0], 0),
                            slack=DECOMPRESS_SLACK if skips[0] == -1 else 0, line_skip=skips[1])
    if dtype is not None and header.get("encoding") == "raw" and skips == (0, 0):
        start = 0 if data_file is not None else data_start
        have = (data_path if data_file is not None else path).stat().st_size - start
        if have != want:  # pynrrd would read all of a longer file before saying so
            where = "in its data file" if data_file is not None else f"after its {start}-byte header"
            raise _short_data(path, sizes, dtype, want, have, where)
    try:
        data, header = nrrd.read(str(path), index_order="F")
    except nrrd.NRRDError as exc:  # a compressed payload shorter than the header says
        m = re.search(r"dimensions: (\d+)-(\d+)=", str(exc))
        if m is None or dtype is None:
            raise
        raise _short_data(path, sizes, dtype, int(m[1]) * dtype.itemsize, int(m[2]) * dtype.itemsize,
                          "once decompressed") from None
    if data.shape != sizes:
        raise InputError(path, "labels", f"header says sizes {list(sizes)} but the data has shape {data.shape}")
    segments = _slicer_segments(path, header)
    dirs = header.get("space directions")
    if data.ndim == 4:
        # Slicer writes overlapping segments as layers along a leading 'list' axis
        if not segments:
            raise InputError(path, "labels", f"4-D NRRD {data.shape} is not a Slicer segmentation")
        data, segments = _flatten_layers(path, data, segments)
        if dirs is not None:
            dirs = np.asarray(dirs, dtype=np.float64)[1:]
    if dirs is not None:
        dirs = np.asarray(dirs, dtype=np.float64)  # rows: world step of one index along each axis
        spacing, origin, direction = _geometry_from_matrix(path, dirs.T, header.get("space origin", np.zeros(3)))
    else:
        spacing = np.asarray(header.get("spacings", [1.0, 1.0, 1.0]), dtype=np.float64)[-3:]
        origin, direction = np.zeros(3), np.eye(3)
    units = {_UNIT_NAMES.get(str(u).strip().lower(), "?") for u in header.get("space units", [])}
    unit = units.pop() if len(units) == 1 else ""
    if unit == "?":
        raise InputError(path, "space units", f"unknown length unit {header.get('space units')}; use mm, m or um")
    return Image(data, spacing, origin, direction, space=NRRD_SPACES.get(str(header.get("space", "")), ""),
                 segments=segments, unit=unit)


def _slicer_segments(path: Path, header: dict) -> tuple[Segment, ...]:
    out = []
    k = 0
    while f"Segment{k}_Name" in header or f"Segment{k}_ID" in header:
        name = str(header.get(f"Segment{k}_Name") or header.get(f"Segment{k}_ID")).strip()
        try:
            value = int(str(header.get(f"Segment{k}_LabelValue", 1)).strip())
            layer = int(str(header.get(f"Segment{k}_Layer", k)).strip())
        except ValueError:
            raise InputError(path, f"Segment{k}_LabelValue", "Slicer segment label value/layer is not an integer") \
                from None
        out.append(Segment(name=name, label=value, layer=layer, file_value=value))
        k += 1
    return tuple(out)


def _flatten_layers(path, data: np.ndarray, segments: tuple[Segment, ...]):
    """One label map from Slicer's layers: segment k gets label k + 1 where the layers' values collide."""
    n_layers = data.shape[0]
    values = [(s.layer, s.file_value) for s in segments]
    labels_clash = len({v for _, v in values}) < len(values)
    out = np.zeros(data.shape[1:], dtype=np.int32)
    flat = []
    for k, s in enumerate(segments):
        if not 0 <= s.layer < n_layers:
            raise InputError(path, f"Segment{k}_Layer", f"layer {s.layer} outside the {n_layers} layers")
        label = k + 1 if labels_clash else s.file_value
        out[data[s.layer] == s.file_value] = label  # a voxel in two segments keeps the later one
        flat.append(Segment(name=s.name, label=label, layer=s.layer, file_value=s.file_value))
    return out, tuple(flat)


# ------------------------------------------------------------------------------- VTI and MetaImage
class _VtkErrors:
    """Collects VTK error events so a broken file becomes an InputError, not console noise."""

    def __init__(self):
        self.messages: list[str] = []

    def __call__(self, obj, event, *args):
        self.messages.append(event)


@contextlib.contextmanager
def _native_stderr_to(sink):
    """Send the C++ libraries' std::cerr (MetaIO prints there) to ``sink`` for the duration."""
    import sys

    sys.stderr.flush()
    saved = os.dup(2)
    try:
        os.dup2(sink.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def _read_vtk(path: Path) -> Image:
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    reader_name = VTK_SUFFIXES[suffix_of(path)]
    vtk.vtkObject.GlobalWarningDisplayOff()
    reader = getattr(vtk, reader_name)()
    errors = _VtkErrors()
    reader.AddObserver("ErrorEvent", errors)
    reader.AddObserver("WarningEvent", errors)
    if reader_name == "vtkXMLImageDataReader":
        _check_vti_complete(path)
    elif not reader.CanReadFile(str(path)):
        raise InputError(path, "volume.path", f"not a readable {path.suffix} file")
    else:
        fields = _metaimage_header(path)[0]
        missing = [k for k in ("NDims", "DimSize", "ElementType", "ElementDataFile") if k not in fields]
        if missing:
            raise InputError(path, missing[0], "MetaImage header lacks it (truncated or not a MetaImage file?)")
        declared = fields["DimSize"].split()
        if declared and all(v.isdigit() for v in declared):  # any number of dimensions, before anything is read
            _check_size(path, declared, _MET_SIZES.get(fields["ElementType"].strip().upper(), 1))
        if fields["NDims"].strip() != "3":  # VTK would read NDims = 2 as one slice of a 3-D volume
            sizes, ndim = fields["DimSize"].split(), fields["NDims"].strip()
            raise InputError(path, "NDims", _not_3d(sizes if all(v.isdigit() for v in sizes) else (),
                                                    f"the header (NDims = {ndim})",
                                                    int(ndim) if ndim.isdigit() else -1))
        for key in ("ElementSpacing", "ElementSize"):  # VTK silently takes |spacing|, losing a mirror
            try:
                values = [float(v) for v in fields.get(key, "1 1 1").split()]
            except ValueError:
                raise InputError(path, key, f"must be numbers, got {fields[key]!r}") from None
            if any(not v > 0 for v in values):
                raise InputError(path, key, f"voxel spacing must be positive, got {values}")
    reader.SetFileName(str(path))
    with tempfile.TemporaryFile(mode="w+") as native:
        with _native_stderr_to(native):
            reader.UpdateInformation()
            extent = reader.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.WHOLE_EXTENT())
            if errors.messages or extent is None or extent[1] < extent[0]:
                raise InputError(path, "volume.path", "cannot read the header (truncated or corrupted file?)")
            dims = tuple(int(extent[2 * a + 1] - extent[2 * a] + 1) for a in range(3))
            _check_size(path, dims)
            if reader_name == "vtkMetaImageReader":
                _check_metaimage_payload(path, dims, reader)
            reader.Update()
        native.seek(0)
        said = native.read().strip().splitlines()
    if errors.messages:
        detail = f": {said[0].strip()}" if said else ""
        raise InputError(path, "volume.path", f"VTK reader reported an error (truncated or corrupted?){detail}")
    img = reader.GetOutput()
    if img is None or img.GetPointData() is None or img.GetPointData().GetScalars() is None:
        raise InputError(path, "labels", "file holds no image scalars (truncated or corrupted?)")
    dims = img.GetDimensions()
    scalars = img.GetPointData().GetScalars()
    if scalars.GetNumberOfComponents() != 1:
        raise InputError(path, "labels", f"expected one label per voxel, got {scalars.GetNumberOfComponents()}")
    flat = vtk_to_numpy(scalars)
    if flat.size != dims[0] * dims[1] * dims[2]:
        raise InputError(path, "labels", f"header says {dims} voxels but the file holds {flat.size} values")
    data = flat.reshape(dims[2], dims[1], dims[0]).transpose(2, 1, 0).copy()
    m = img.GetDirectionMatrix()
    direction = np.array([[m.GetElement(i, j) for j in range(3)] for i in range(3)])
    spacing = np.array(img.GetSpacing(), dtype=np.float64)
    if np.any(spacing <= 0.0) or not np.all(np.isfinite(spacing)):
        raise InputError(path, "spacing", f"voxel spacing must be positive, got {spacing.tolist()}")
    return Image(data, spacing, np.array(img.GetOrigin(), dtype=np.float64), direction, space="LPS")


def _check_vti_complete(path: Path) -> None:
    # vtkXMLImageDataReader returns zeros for a truncated appended-data section without an error event
    with open(path, "rb") as f:
        head = f.read(64)
        f.seek(max(0, path.stat().st_size - 64))
        tail = f.read()
    if b"<VTKFile" not in head and b"<?xml" not in head:
        raise InputError(path, "volume.path", "not a VTK XML file")
    if not tail.rstrip().endswith(b"</VTKFile>"):
        raise InputError(path, "volume.path", "file ends before </VTKFile> (truncated?)")


#: bytes per MetaImage element type, for the size check before VTK reads anything
_MET_SIZES = {"MET_CHAR": 1, "MET_UCHAR": 1, "MET_SHORT": 2, "MET_USHORT": 2, "MET_INT": 4, "MET_UINT": 4,
              "MET_LONG": 4, "MET_ULONG": 4, "MET_LONG_LONG": 8, "MET_ULONG_LONG": 8, "MET_FLOAT": 4,
              "MET_DOUBLE": 8}


def _metaimage_header(path: Path) -> tuple[dict[str, str], int]:
    """MetaImage's ``Key = Value`` header lines up to ElementDataFile, and where the data starts."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    fields, offset = {}, 0
    for line in head.split(b"\n"):
        offset += len(line) + 1
        key, sep, value = line.decode("latin-1").partition("=")
        if sep:
            fields[key.strip()] = value.strip()
        if key.strip() == "ElementDataFile":
            break
    return fields, offset


def _check_metaimage_payload(path: Path, dims, reader) -> None:
    """MetaIO fills a compressed volume whose header promises more voxels than its data holds with
    whatever memory it had, without an error: check the decompressed size against the header."""
    import vtk

    fields, offset = _metaimage_header(path)
    element = vtk.vtkDataArray.CreateDataArray(reader.GetDataScalarType())
    want = int(np.prod(dims)) * element.GetDataTypeSize() * max(1, reader.GetNumberOfScalarComponents())
    source = fields.get("ElementDataFile", "")
    if source.upper() == "LOCAL":
        data_path, start = path, offset
    elif source and " " not in source and "%" not in source:
        data_path, start = path.parent / source, 0
    else:
        return  # file lists and patterns: MetaIO checks those itself
    try:
        check_regular_file(data_path, "ElementDataFile")
    except InputError as exc:  # name the header that points there (a truncated "LOCAL" reads as a file "L")
        if data_path == path:
            raise
        raise InputError(path, "ElementDataFile", f"the data file {str(data_path)[:200]!r} it names: {exc.message}") \
            from None
    compressed = fields.get("CompressedData", "False").lower() == "true"
    if not compressed:
        have = data_path.stat().st_size - start
        if have < want:
            raise InputError(path, "DimSize", f"header says {dims} voxels ({want} bytes) but the file holds {have}")
        return
    inflate, have = zlib.decompressobj(), 0
    with open(data_path, "rb") as f:
        f.seek(start)
        try:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                while chunk and have <= want:  # bounded output per call: a zip bomb costs no memory
                    have += len(inflate.decompress(chunk, 1 << 24))
                    chunk = inflate.unconsumed_tail
                if have > want or inflate.eof:
                    break
        except zlib.error as exc:
            raise InputError(path, "ElementDataFile", f"compressed data is corrupted: {exc}") from None
    if have != want:
        raise InputError(path, "DimSize", f"header says {dims} voxels ({want} bytes) but the compressed data "
                         f"holds {have} bytes")


# ----------------------------------------------------------------------------------- NumPy, HDF5
def _npy_header(path: Path, fp, what: str = "") -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, header length) from an .npy stream, reading nothing of its data."""
    fmt = np.lib.format
    try:
        version = fmt.read_magic(fp)
        if version == (1, 0):
            shape, _, dtype = fmt.read_array_header_1_0(fp)
        elif version == (2, 0):
            shape, _, dtype = fmt.read_array_header_2_0(fp)
        else:
            shape, _, dtype = fmt._read_array_header(fp, version)
    except ValueError as exc:
        raise InputError(path, "labels", f"not a NumPy array{what}: {_one_line(exc)}") from None
    return tuple(int(s) for s in shape), dtype, fp.tell()


def _refuse_objects(path: Path, dtype: np.dtype) -> None:
    """An array of Python objects is a pickle: never loaded (and never a label map)."""
    if dtype.hasobject:
        raise InputError(path, "labels", f"labels must be integers, got {_short_dtype(dtype)} (Python objects: "
                         "a pickled array, not read)")


def _short_dtype(dtype: np.dtype) -> str:
    text = str(dtype)
    return text if len(text) <= 80 else f"{text[:77]}..."


def _read_numpy(path: Path) -> Image:
    if path.suffix.lower() == ".npy":
        with open(path, "rb") as f:
            shape, dtype, offset = _npy_header(path, f)
        _refuse_objects(path, dtype)
        _check_size(path, shape, dtype.itemsize)  # any number of dimensions, before anything is read
        want = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        have = path.stat().st_size - offset
        if not dtype.hasobject and have < want:
            raise _short_data(path, shape, dtype, want, have, f"after its {offset}-byte header")
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
        return Image(np.array(arr), None, None, None)
    with np.load(path, allow_pickle=False) as data:
        keys = list(data.keys())
        key = "labels" if "labels" in keys else (keys[0] if len(keys) == 1 else None)
        if key is None:
            raise InputError(path, "labels", f"npz holds {keys}; name the label array 'labels'")
        info = data.zip.getinfo(key + ".npy")
        with data.zip.open(info) as member:
            shape, dtype, offset = _npy_header(path, member, f" (member {key}.npy)")
        _refuse_objects(path, dtype)
        _check_size(path, shape, dtype.itemsize)
        want = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        have = info.file_size - offset
        if not dtype.hasobject and have < want:
            raise _short_data(path, shape, dtype, want, have, f"in member {key}.npy")
        return Image(data[key], None, None, None)


def _read_hdf5(path: Path) -> Image:
    import json

    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:  # HDF5's superblock records the file's length: a short file says so
        m = re.search(r"eof = (\d+).*stored_eof = (\d+)", str(exc))
        if m is None:
            raise
        raise InputError(path, "volume.path", f"the file is truncated: its header says {int(m[2])} bytes, the "
                         f"file holds {int(m[1])} bytes") from None
    with f:
        if "labels" not in f:
            held = ", ".join(sorted(f)[:10]) or "nothing"
            raise InputError(path, "labels", f"HDF5 file has no 'labels' dataset (it holds: {held[:160]})")
        if not isinstance(f["labels"], h5py.Dataset):
            raise InputError(path, "labels", "'labels' is an HDF5 group, not a dataset: the label array goes there")
        d = f["labels"]
        _check_size(path, d.shape or (), d.dtype.itemsize)  # any number of dimensions, before anything is read
        labels = d[()]
        attrs = {k: d.attrs.get(k, f.attrs.get(k)) for k in ("spacing", "origin", "direction")}
        space = str(d.attrs.get("space", ""))
        segments = tuple(Segment(**s) for s in json.loads(d.attrs["segments"])) if "segments" in d.attrs else ()
    direction = attrs["direction"]
    if direction is not None:
        direction = np.asarray(direction, dtype=np.float64).reshape(3, 3)
    return Image(labels, attrs["spacing"], attrs["origin"], direction, space=space, segments=segments)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return (text[0] if text else type(exc).__name__)[:200]
