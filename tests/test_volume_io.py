"""Label volumes: each reader returns the labels and index-to-world map that were written."""

import h5py
import numpy as np
import pytest

from conftest import random_rotation
from pipeline.errors import InputError
from preprocess.volume import make_volume, read_volume

SPACING = np.array([0.5, 0.75, 1.25])
ORIGIN = np.array([10.0, -4.0, 2.5])


@pytest.fixture
def labels(rng):
    return rng.integers(0, 5, size=(5, 4, 3)).astype(np.int32)


def _vtk_image(labels, spacing, origin, direction=None, vtk_type=None):
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk

    img = vtk.vtkImageData()
    img.SetDimensions(*labels.shape)
    img.SetSpacing(*spacing)
    img.SetOrigin(*origin)
    if direction is not None:
        img.SetDirectionMatrix(direction.ravel().tolist())
    arr = numpy_to_vtk(labels.transpose(2, 1, 0).ravel().astype(np.int16), deep=True)
    arr.SetName("labels")
    img.GetPointData().SetScalars(arr)
    return img


def _check(vol, labels, spacing, origin, direction):
    assert np.array_equal(vol.labels, labels)
    assert np.allclose(vol.spacing, spacing, rtol=1e-6)
    idx = np.array([[0, 0, 0], [4, 3, 2], [1, 2, 0]])
    want = origin + (idx * spacing) @ direction.T
    assert np.allclose(vol.index_to_world(idx), want, atol=1e-5)


def test_numpy_npy_and_npz(tmp_path, labels, rng):
    D = random_rotation(rng)
    np.save(tmp_path / "l.npy", labels)
    _check(read_volume(tmp_path / "l.npy", SPACING, ORIGIN, D), labels, SPACING, ORIGIN, D)
    np.savez_compressed(tmp_path / "l.npz", labels=labels, other=np.zeros(2))
    _check(read_volume(tmp_path / "l.npz", SPACING, ORIGIN, D), labels, SPACING, ORIGIN, D)


def test_hdf5_with_geometry_attributes(tmp_path, labels, rng):
    D = random_rotation(rng)
    with h5py.File(tmp_path / "l.h5", "w") as f:
        d = f.create_dataset("labels", data=labels)
        d.attrs["spacing"], d.attrs["origin"], d.attrs["direction"] = SPACING, ORIGIN, D
    _check(read_volume(tmp_path / "l.h5"), labels, SPACING, ORIGIN, D)


def _write_with_vtk(writer_name: str, path, labels, direction):
    import vtk

    w = getattr(vtk, writer_name)()
    w.SetFileName(str(path))
    w.SetInputData(_vtk_image(labels, SPACING, ORIGIN, direction))
    w.Write()


def test_vti_keeps_direction(tmp_path, labels, rng):
    D = random_rotation(rng)
    _write_with_vtk("vtkXMLImageDataWriter", tmp_path / "l.vti", labels, D)
    _check(read_volume(tmp_path / "l.vti"), labels, SPACING, ORIGIN, D)


def test_metaimage_keeps_transform_matrix(tmp_path, labels, rng):
    D = random_rotation(rng)
    _write_with_vtk("vtkMetaImageWriter", tmp_path / "l.mha", labels, D)
    assert b"TransformMatrix" in (tmp_path / "l.mha").read_bytes()[:400]
    _check(read_volume(tmp_path / "l.mha"), labels, SPACING, ORIGIN, D)


def test_nifti_sform(tmp_path, labels, rng):
    import vtk

    D = random_rotation(rng)
    M = np.eye(4)
    M[:3, :3] = D
    M[:3, 3] = ORIGIN
    m = vtk.vtkMatrix4x4()
    m.DeepCopy(M.ravel().tolist())
    w = vtk.vtkNIFTIImageWriter()
    w.SetFileName(str(tmp_path / "l.nii.gz"))
    w.SetInputData(_vtk_image(labels, SPACING, (0, 0, 0)))
    w.SetSFormMatrix(m)
    w.Write()
    _check(read_volume(tmp_path / "l.nii.gz"), labels, SPACING, ORIGIN, D)


def test_nrrd_space_directions(tmp_path, labels, rng):
    import nrrd

    D = random_rotation(rng)
    header = {"space": "left-posterior-superior", "space directions": (D * SPACING).T,
              "space origin": ORIGIN, "kinds": ["domain"] * 3, "encoding": "gzip"}
    nrrd.write(str(tmp_path / "l.nrrd"), labels.astype(np.int16), header, index_order="F")
    _check(read_volume(tmp_path / "l.nrrd"), labels, SPACING, ORIGIN, D)


def test_make_volume_rejects_singular_direction():
    with pytest.raises(InputError, match="singular"):
        make_volume(np.ones((2, 2, 2), np.int32), (1, 1, 1), direction=np.zeros((3, 3)))
