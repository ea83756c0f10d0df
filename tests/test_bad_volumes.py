"""Broken label files of every format are refused by `hexcut preprocess` with one line naming the file,
exit 2 and no output that looks complete; random byte damage never raises anything but InputError."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import volume_files as vf
from pipeline.cli import EXIT_INPUT, main
from pipeline.errors import InputError
from preprocess.volume import read_volume

LABELS = np.random.default_rng(0).integers(0, 3, (6, 5, 4)).astype(np.int32)
SCENE = """\
name: bad
volume: {{path: {path}{spacing}}}
materials:
  1: {{E: 1.0e5, nu: 0.3, density: 1000}}
  2: {{E: 2.0e5, nu: 0.3, density: 1000}}
preprocess:
  - crop: {{margin: 1}}
solver: {{dt: 0.01, steps: 1, device: cpu}}
"""


def _needs_spacing(name: str) -> bool:
    return name.endswith(".npy") or name.endswith(".npz")


def _refused(tmp_path, capsys, volume_name: str, monkeypatch=None) -> str:
    spacing = ", spacing: [0.5, 0.5, 0.5]" if _needs_spacing(volume_name) else ""
    scene = tmp_path / "scene.yaml"
    scene.write_text(SCENE.format(path=volume_name, spacing=spacing))
    out = tmp_path / "out"
    rc = main(["preprocess", str(scene), "--out", str(out)])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("Warp CUDA")]
    assert rc == EXIT_INPUT, err
    assert len(err) == 1 and err[0].startswith("hexcut: error: ") and volume_name in err[0], err
    assert "Traceback" not in err[0]
    for name in ("volume.h5", "preprocess.json", "model.h5"):
        assert not (out / name).exists()
    return err[0]


DAMAGE = {"truncated": vf.truncate, "header overwritten": vf.clobber_header}


@pytest.mark.parametrize("fmt", vf.FORMATS)
@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_file_is_refused(fmt, damage, tmp_path, capsys):
    path = vf.write_labels(tmp_path / f"vol{fmt}", LABELS)
    DAMAGE[damage](path)
    _refused(tmp_path, capsys, path.name)


@pytest.mark.parametrize("fmt", [f for f in vf.FORMATS if f not in (".npz", ".h5")])
@pytest.mark.parametrize("compress", [True, False])
def test_header_that_lies_about_its_size_is_refused(fmt, compress, tmp_path, capsys):
    path = vf.write_labels(tmp_path / f"vol{fmt}", LABELS, compress=compress)
    assert vf.lie_about_size(path, LABELS.shape)
    _refused(tmp_path, capsys, path.name)


@pytest.mark.parametrize("fmt", [".npy", ".h5", ".vti", ".mha", ".nii.gz", ".nrrd"])
def test_float_labels_are_refused(fmt, tmp_path, capsys):
    path = vf.write_labels(tmp_path / f"vol{fmt}", LABELS.astype(np.float32) * 0.37)
    assert "integers" in _refused(tmp_path, capsys, path.name)


@pytest.mark.parametrize("fmt", [".npy", ".npz", ".h5", ".mha", ".nii", ".nii.gz", ".nrrd"])
def test_a_2d_image_is_refused(fmt, tmp_path, capsys):
    # a file that says it is 2-D: a 2-D array, NIfTI dim[0] = 2, NRRD dimension: 2, MetaImage NDims = 2 (VTK's
    # writer declares a one-slice image so). A 3-D file with a one-voxel axis is a thin object (test_thin.py);
    # VTI cannot declare 2 dimensions (its extent always has 3), so it is never refused as 2-D.
    labels = LABELS[:, :, :1] if fmt == ".mha" else LABELS[:, :, 0]
    path = vf.write_labels(tmp_path / f"vol{fmt}", labels)
    assert "2-D image" in _refused(tmp_path, capsys, path.name)


@pytest.mark.parametrize("fmt", [".npy", ".h5"])
def test_a_zero_size_volume_is_refused(fmt, tmp_path, capsys):
    path = vf.write_labels(tmp_path / f"vol{fmt}", np.zeros((0, 5, 4), np.int32))
    _refused(tmp_path, capsys, path.name)


@pytest.mark.parametrize("fmt", [".mha", ".vti", ".nrrd", ".h5"])
def test_negative_spacing_is_refused(fmt, tmp_path, capsys):
    path = vf.write_labels(tmp_path / f"vol{fmt}", LABELS, compress=False)
    data = path.read_bytes()
    bad = {".mha": (b"ElementSpacing = 0.5", b"ElementSpacing = -0.5"),
           ".vti": (b'Spacing="0.5', b'Spacing="-0.5'),
           ".nrrd": (b"space directions: (0.5,0,0) (0,0.75,0) (0,0,1.25)\n", b"spacings: -0.5 0.75 1.25\n")}
    if fmt == ".h5":
        import h5py

        with h5py.File(path, "a") as f:
            f["labels"].attrs["spacing"] = [-0.5, 0.75, 1.25]
    else:
        old, new = bad[fmt]
        assert old in data, data[:400]
        data = data.replace(old, new)
        if fmt == ".nrrd":  # per-axis spacings go without a world space
            data = b"\n".join(line for line in data.split(b"\n") if not line.startswith(b"space"))
        path.write_bytes(data)
    _refused(tmp_path, capsys, path.name)


@pytest.mark.parametrize("fmt", vf.FORMATS)
def test_a_volume_over_the_memory_limit_is_refused_before_it_is_read(fmt, tmp_path, capsys, monkeypatch):
    path = vf.write_labels(tmp_path / f"vol{fmt}", LABELS)
    monkeypatch.setenv("HEXCUT_MAX_VOXELS", str(LABELS.size - 1))
    assert "limit" in _refused(tmp_path, capsys, path.name)


# --------------------------------------------------------------------------- random byte damage
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fmt=st.sampled_from(vf.FORMATS + (".mha-raw", ".nrrd-raw", ".vti-raw")), data=st.data())
def test_random_damage_raises_input_error_or_reads(fmt, data, tmp_path_factory):
    raw = fmt.endswith("-raw")
    fmt = fmt.removesuffix("-raw")
    path = vf.write_labels(tmp_path_factory.mktemp("fuzz") / f"v{fmt}", LABELS, compress=not raw)
    blob = bytearray(path.read_bytes())
    kind = data.draw(st.sampled_from(["flip", "truncate", "splice"]), label="kind")
    if kind == "flip":
        for _ in range(data.draw(st.integers(1, 8), label="flips")):
            i = data.draw(st.integers(0, len(blob) - 1), label="at")
            blob[i] = data.draw(st.integers(0, 255), label="byte")
    elif kind == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1), label="length")]
    else:
        i = data.draw(st.integers(0, len(blob)), label="at")
        blob[i:i] = data.draw(st.binary(min_size=1, max_size=64), label="inserted")
    path.write_bytes(bytes(blob))
    try:
        vol = read_volume(path, spacing=vf.SPACING if _needs_spacing(path.name) else None)
    except InputError as exc:
        assert path.name in str(exc) and "\n" not in str(exc)
    else:  # damage the format cannot see (raw payload bytes) gives a valid volume, never garbage geometry
        assert vol.labels.ndim == 3 and vol.labels.dtype == np.int32
        assert np.all(np.isfinite(vol.spacing)) and np.all(vol.spacing > 0)


def test_a_truncated_local_data_file_names_the_header(tmp_path):
    """Found by the random damage above: a .mha cut inside "ElementDataFile = LOCAL" reads as a data file "L";
    the error names the header file (the one the user gave) and the field, on one line."""
    path = vf.write_labels(tmp_path / "v.mha", LABELS, compress=True)
    blob = path.read_bytes()
    cut = blob.index(b"ElementDataFile = LOCAL") + len(b"ElementDataFile = L")
    path.write_bytes(blob[:cut])
    with pytest.raises(InputError) as info:
        read_volume(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "ElementDataFile" in msg and "'" in msg and "\n" not in msg
