"""Writers of small label files in every supported format (test helpers), each with a known geometry,
and the byte-level corruptions the bad-volume tests apply to them."""

from __future__ import annotations

import gzip
import struct
from pathlib import Path

import h5py
import numpy as np

SPACING = np.array([0.5, 0.75, 1.25])
ORIGIN = np.array([10.0, -4.0, 2.5])
FORMATS = (".npy", ".npz", ".h5", ".vti", ".mha", ".nii", ".nii.gz", ".nrrd")


def vtk_image(labels, spacing, origin, direction=None):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    img = vtk.vtkImageData()
    img.SetDimensions(*labels.shape)
    img.SetSpacing(*spacing)
    img.SetOrigin(*origin)
    if direction is not None:
        img.SetDirectionMatrix(np.asarray(direction).ravel().tolist())
    kind = labels.dtype if labels.dtype.kind == "f" else np.int16
    arr = numpy_to_vtk(labels.transpose(2, 1, 0).ravel().astype(kind), deep=True)
    arr.SetName("labels")
    img.GetPointData().SetScalars(arr)
    return img


def write_labels(path: Path, labels: np.ndarray, spacing=SPACING, origin=ORIGIN, direction=None,
                 compress: bool = True) -> Path:
    """Write ``labels`` to ``path`` in the format its suffix names, with this geometry."""
    import vtk

    direction = np.eye(3) if direction is None else np.asarray(direction)
    name = path.name
    if name.endswith(".npy"):
        np.save(path, labels)
    elif name.endswith(".npz"):
        np.savez_compressed(path, labels=labels)
    elif name.endswith(".h5"):
        with h5py.File(path, "w") as f:
            d = f.create_dataset("labels", data=labels)
            d.attrs["spacing"], d.attrs["origin"], d.attrs["direction"] = spacing, origin, direction
    elif name.endswith(".vti") or name.endswith(".mha"):
        w = vtk.vtkXMLImageDataWriter() if name.endswith(".vti") else vtk.vtkMetaImageWriter()
        w.SetFileName(str(path))
        w.SetInputData(vtk_image(labels, spacing, origin, direction))
        if name.endswith(".mha"):
            w.SetCompression(compress)
        elif not compress:
            w.SetCompressorTypeToNone()
        w.Write()
    elif name.endswith(".nii") or name.endswith(".nii.gz"):
        import nibabel as nib

        affine = np.eye(4)
        affine[:3, :3] = direction * spacing
        affine[:3, 3] = origin
        data = labels if labels.dtype.kind == "f" else labels.astype(np.int16)
        nib.save(nib.Nifti1Image(data, affine), str(path))
    elif name.endswith(".nrrd"):
        import nrrd

        header = {"space": "left-posterior-superior", "space directions": (direction * spacing).T[: labels.ndim],
                  "space origin": origin, "kinds": ["domain"] * labels.ndim,
                  "encoding": "gzip" if compress else "raw"}
        data = labels if labels.dtype.kind == "f" else labels.astype(np.int16)
        nrrd.write(str(path), data, header, index_order="F")
    else:
        raise ValueError(path)
    return path


def write_metaimage_3d(path: Path, labels: np.ndarray, spacing=SPACING, origin=ORIGIN) -> Path:
    """A MetaImage that declares NDims = 3 whatever the shape (VTK's writer says NDims = 2 for one slice,
    ITK's keeps 3): uncompressed, LOCAL data, x fastest."""
    nx, ny, nz = labels.shape
    header = (f"ObjectType = Image\nNDims = 3\nBinaryData = True\nBinaryDataByteOrderMSB = False\n"
              f"CompressedData = False\nTransformMatrix = 1 0 0 0 1 0 0 0 1\n"
              f"Offset = {' '.join(map(str, origin))}\nElementSpacing = {' '.join(map(str, spacing))}\n"
              f"DimSize = {nx} {ny} {nz}\nElementType = MET_SHORT\nElementDataFile = LOCAL\n")
    path.write_bytes(header.encode() + labels.astype("<i2").transpose(2, 1, 0).tobytes())
    return path


def truncate(path: Path, fraction: float = 0.6) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def clobber_header(path: Path) -> None:
    """Overwrite the first bytes (magic numbers, header start) with noise."""
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(0)
    data[:24] = rng.integers(0, 256, 24, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))


def lie_about_size(path: Path, shape) -> bool:
    """Make the header claim a 10x larger first axis than the data holds; False if the format can't."""
    nx, ny, nz = shape
    data = path.read_bytes()
    name = path.name
    if name.endswith(".npy"):
        new = data.replace(f"'shape': ({nx}, {ny}, {nz})".encode(), f"'shape': ({10 * nx}, {ny}, {nz})".encode())
    elif name.endswith(".mha"):
        new = data.replace(f"DimSize = {nx} {ny} {nz}".encode(), f"DimSize = {10 * nx} {ny} {nz}".encode())
    elif name.endswith(".nrrd"):
        new = data.replace(f"sizes: {nx} {ny} {nz}".encode(), f"sizes: {10 * nx} {ny} {nz}".encode())
    elif name.endswith(".vti"):
        new = data.replace(f'WholeExtent="0 {nx - 1} '.encode(), f'WholeExtent="0 {10 * nx - 1} '.encode())
        new = new.replace(f'Extent="0 {nx - 1} '.encode(), f'Extent="0 {10 * nx - 1} '.encode())
    elif name.endswith(".nii"):
        new = data[:42] + struct.pack("<h", 10 * nx) + data[44:]
    elif name.endswith(".nii.gz"):
        raw = gzip.decompress(data)
        new = gzip.compress(raw[:42] + struct.pack("<h", 10 * nx) + raw[44:])
    else:
        return False
    if new == data:
        raise AssertionError(f"could not find the size in {path.name}'s header")
    path.write_bytes(new)
    return True


def write_slicer_segmentation(path: Path, layers: np.ndarray, segments, spacing=SPACING, origin=ORIGIN,
                              direction=None) -> Path:
    """A Slicer-style ``.seg.nrrd``: ``layers`` is (nx, ny, nz) for one layer or (L, nx, ny, nz);
    ``segments`` is [(name, label_value, layer)]. Header keys as Slicer 5 writes them."""
    import nrrd

    direction = np.eye(3) if direction is None else np.asarray(direction)
    dirs = (direction * spacing).T
    header = {"space": "left-posterior-superior", "space origin": origin, "encoding": "gzip"}
    if layers.ndim == 4:
        header["space directions"] = np.vstack([np.full((1, 3), np.nan), dirs])
        header["kinds"] = ["list", "domain", "domain", "domain"]
    else:
        header["space directions"] = dirs
        header["kinds"] = ["domain"] * 3
    for k, (name, value, layer) in enumerate(segments):
        header[f"Segment{k}_ID"] = f"Segment_{k + 1}"
        header[f"Segment{k}_Name"] = name
        header[f"Segment{k}_LabelValue"] = str(value)
        header[f"Segment{k}_Layer"] = str(layer)
        header[f"Segment{k}_Color"] = "0.5 0.5 0.5"
    header["Segmentation_MasterRepresentation"] = "Binary labelmap"
    nrrd.write(str(path), layers.astype(np.uint8), header, index_order="F")
    return path
