"""Preprocessing says what it assumed and what it did: a file that declares no length unit is read as metres,
with a note giving the extent that implies; resample spacing is in the volume's unit (or its own); a label an
operation removes entirely is named (an error where it has a material, unless allow_vanish)."""

import numpy as np
import pytest

from pipeline import api
from pipeline.scene import load_scene


def test_a_volume_without_a_declared_unit_gets_a_note_with_its_extent(tmp_path):
    labels = np.ones((230, 2, 2), np.int32)  # 230 voxels of "1" unit: a liver read as metres
    np.save(tmp_path / "v.npy", labels)
    scene = tmp_path / "s.yaml"
    scene.write_text(
        "volume: {path: v.npy, spacing: [1, 1, 1]}\nmaterials: {1: {name: m, E: 1.0e6, nu: 0.3, density: 1000.0}}\n"
    )
    lines = []
    api.preprocess_stage(load_scene(scene), tmp_path / "o", log=lines.append)
    note = [x for x in lines if "declares no length unit" in x]
    assert note and "spans 230 x 2 x 2 m" in note[0] and "volume.unit" in note[0]
    scene.write_text(scene.read_text().replace("spacing: [1, 1, 1]}", "spacing: [1, 1, 1], unit: mm}"))
    lines.clear()
    api.preprocess_stage(load_scene(scene), tmp_path / "p", log=lines.append)
    assert not [x for x in lines if "declares no length unit" in x]


# ------------------------------------------------------------------- resample spacing in the volume's unit
def _mm_nifti(path, labels, spacing_mm=1.0):
    """A NIfTI whose header declares millimetres (xyzt_units), voxels of ``spacing_mm``."""
    import nibabel as nib

    img = nib.Nifti1Image(labels.astype(np.int16), np.diag([spacing_mm] * 3 + [1.0]))
    img.header.set_xyzt_units("mm")
    nib.save(img, str(path))
    return path


def _two_labels() -> np.ndarray:
    """12^3 voxels: a body of label 1 and a 2-voxel label 2 at x = 4 (even), which a 2x nearest-neighbour
    resample never samples (it takes the odd indices 1, 3, ..., 11)."""
    labels = np.zeros((12, 12, 12), np.int32)
    labels[1:11, 1:11, 1:11] = 1
    labels[4, 4, 4:6] = 2
    return labels


MATERIALS = (
    "materials:\n  1: {name: liver, E: 1.0e4, nu: 0.3, density: 1000}\n"
    "  2: {name: tumour, E: 1.0e5, nu: 0.3, density: 1000}\n"
)


def _run(tmp_path, body: str, capsys, stage: str = "preprocess"):
    """`hexcut preprocess` on a scene: (exit code, stdout lines, stderr lines, the run folder)."""
    from pipeline.cli import main

    scene = tmp_path / "s.yaml"
    scene.write_text("name: t\nsolver: {dt: 0.01, steps: 1, device: cpu}\n" + body)
    out = tmp_path / "out"
    rc = main([stage, str(scene), "--out", str(out), "--force"])
    said = capsys.readouterr()
    err = [x for x in said.err.strip().splitlines() if not x.startswith("Warp")]
    return rc, said.out.splitlines(), err, out


def _prov(out):
    import json

    return json.loads((out / "preprocess.json").read_text())


def test_a_mm_volume_resampled_with_spacing_2_gets_2_mm_voxels(tmp_path, capsys):
    # the case: resample: {spacing: 2.0} on a file in mm was read as 2 m (one voxel, "every voxel is void")
    labels = np.zeros((20, 20, 20), np.int32)
    labels[2:18, 2:18, 2:18] = 1
    _mm_nifti(tmp_path / "v.nii.gz", labels, 0.5)
    rc, out_lines, err, out = _run(
        tmp_path,
        "volume: {path: v.nii.gz}\n" + MATERIALS.split("  2:")[0] + "preprocess:\n  - resample: {spacing: 2.0}\n",
        capsys,
    )
    assert rc == 0, err
    from preprocess.volume import read_volume

    vol = read_volume(out / "volume.h5")
    assert np.allclose(vol.spacing, 0.002) and vol.labels.shape == (5, 5, 5)
    record = _prov(out)["operations"][0]
    assert (record["unit"], record["spacing_m"], record["unit_from"]) == ("mm", 0.002, "the volume's unit (the file)")
    assert record["spacing_after"] == [0.002] * 3
    line = [x for x in out_lines if x.startswith("preprocess: resample:")]
    assert line and "(20, 20, 20) -> (5, 5, 5), spacing 2 mm = 0.002 m (the volume's unit (the file))" in line[0]


def test_volume_unit_sets_the_resample_unit_of_a_file_without_one(tmp_path, capsys):
    np.save(tmp_path / "v.npy", np.ones((8, 8, 8), np.int32))
    body = "volume: {path: v.npy, spacing: [0.5, 0.5, 0.5], unit: mm}\n" + MATERIALS.split("  2:")[0]
    rc, out_lines, err, out = _run(tmp_path, body + "preprocess:\n  - resample: {spacing: 1}\n", capsys)
    assert rc == 0, err
    record = _prov(out)["operations"][0]
    assert (record["unit"], record["spacing_m"], record["unit_from"]) == (
        "mm",
        0.001,
        "the volume's unit (volume.unit)",
    )
    assert record["shape_after"] == [4, 4, 4]
    assert not [x for x in out_lines if "declares no length unit" in x]  # volume.unit said it


@pytest.mark.parametrize("unit, spacing, metres", [("m", 0.001, 0.001), ("um", 1000, 0.001), ("mm", 4, 0.004)])
def test_an_explicit_resample_unit_overrides_the_volumes(unit, spacing, metres, tmp_path, capsys):
    _mm_nifti(tmp_path / "v.nii.gz", np.ones((8, 8, 8), np.int32), 0.5)
    body = "volume: {path: v.nii.gz}\n" + MATERIALS.split("  2:")[0]
    rc, _, err, out = _run(
        tmp_path, body + f"preprocess:\n  - resample: {{spacing: {spacing}, unit: {unit}}}\n", capsys
    )
    assert rc == 0, err
    record = _prov(out)["operations"][0]
    assert (record["unit"], record["unit_from"]) == (unit, "the operation's unit")
    assert np.isclose(record["spacing_m"], metres) and np.allclose(record["spacing_after"], metres)
    assert record["parameters"] == {"spacing": spacing, "unit": unit}


@pytest.mark.parametrize(
    "resample, key, message",
    [
        ("{spacing: 2.0, unit: cm}", "preprocess[0].resample.unit", "must be one of m, mm, um, got 'cm'"),
        ("{spacing: isotropic, unit: mm}", "preprocess[0].resample.unit", "a unit goes with a spacing number"),
    ],
)
def test_an_unknown_resample_unit_is_a_one_line_error_naming_file_and_key(resample, key, message, tmp_path, capsys):
    _mm_nifti(tmp_path / "v.nii.gz", np.ones((8, 8, 8), np.int32), 0.5)
    rc, _, err, out = _run(
        tmp_path,
        "volume: {path: v.nii.gz}\n" + MATERIALS.split("  2:")[0] + f"preprocess:\n  - resample: {resample}\n",
        capsys,
    )
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"hexcut: error: {tmp_path / 's.yaml'}: {key}: {message}"), err
    assert not (out / "volume.h5").exists()


def test_the_no_unit_note_says_the_resample_spacing_is_read_in_metres(tmp_path, capsys):
    np.save(tmp_path / "v.npy", np.ones((8, 8, 8), np.int32))
    body = "volume: {path: v.npy, spacing: [0.5, 0.5, 0.5]}\n" + MATERIALS.split("  2:")[0]
    rc, out_lines, err, out = _run(tmp_path, body + "preprocess:\n  - crop: {}\n  - resample: {spacing: 1}\n", capsys)
    assert rc == 0, err
    note = [x for x in out_lines if "declares no length unit" in x]
    assert note and "spans 4 x 4 x 4 m; preprocess[1].resample spacing 1 is read in metres too;" in note[0], note
    record = _prov(out)["operations"][1]
    assert (record["unit"], record["spacing_m"]) == ("m", 1.0)
    assert record["unit_from"] == "metres: the volume declares no unit"
    # an explicit unit on the operation: the note does not claim it
    rc, out_lines, err, out = _run(tmp_path, body + "preprocess:\n  - resample: {spacing: 1, unit: m}\n", capsys)
    note = [x for x in out_lines if "declares no length unit" in x]
    assert rc == 0 and note and "read in metres too" not in note[0], note


# ------------------------------------------------------------------------ labels an operation removes
def test_a_2_voxel_label_that_a_nearest_neighbour_resample_removes_is_an_error(tmp_path, capsys):
    # the case: without the resample, a label with no material is an error; with it, the tumour vanished
    # without a word (only "material label 2 does not occur in the volume" at the end, naming no operation)
    _mm_nifti(tmp_path / "v.nii.gz", _two_labels())
    body = "volume: {path: v.nii.gz}\n" + MATERIALS + "preprocess:\n  - crop: {margin: 1}\n"
    rc, _, err, out = _run(tmp_path, body + "  - resample: {spacing: 2}\n", capsys)
    assert rc == 2 and len(err) == 1, err
    assert err[0] == (
        f"hexcut: error: {tmp_path / 's.yaml'}: preprocess[1].resample: removes label 2 (tumour) "
        "entirely (2 voxels before it), but the scene gives it a material: use a finer spacing, or "
        "set allow_vanish: true on this operation to accept that"
    )
    assert not (out / "volume.h5").exists()
    # allow_vanish: a note naming the operation and the label, and the provenance says so
    rc, out_lines, err, out = _run(tmp_path, body + "  - resample: {spacing: 2, allow_vanish: true}\n", capsys)
    assert rc == 0, err
    assert (
        "preprocess: note: preprocess[1].resample removed label 2 entirely (2 voxels before it; allow_vanish: true)"
    ) in out_lines, out_lines
    records = _prov(out)["operations"]
    assert records[0]["labels_vanished"] == [] and records[1]["labels_vanished"] == [2]
    assert records[1]["parameters"]["allow_vanish"] is True and "allow_vanish" not in records[0]["parameters"]
    # a finer spacing keeps it: no note, no error
    rc, out_lines, err, out = _run(tmp_path, body + "  - resample: {spacing: 1}\n", capsys)
    assert rc == 0 and not [x for x in out_lines if "removed label" in x], (err, out_lines)


@pytest.mark.parametrize(
    "op, where, hint",
    [
        ("open: {radius: 1, labels: [2]}", "preprocess[0].open", "use a smaller radius"),
        ("remove_islands: {min_voxels: 3}", "preprocess[0].remove_islands", "lower min_voxels for it"),
        ("keep: {largest: 1, connectivity: 6}", "preprocess[0].keep", "keep more pieces"),
    ],
)
def test_every_operation_that_removes_a_material_label_entirely_is_refused(op, where, hint, tmp_path, capsys):
    labels = _two_labels()
    if op.startswith("keep"):  # label 2 as a loose piece of its own, outside the body
        labels[4, 4, 4:6], labels[0, 0, 0:2] = 1, 2
    _mm_nifti(tmp_path / "v.nii.gz", labels)
    rc, _, err, _ = _run(tmp_path, "volume: {path: v.nii.gz}\n" + MATERIALS + f"preprocess:\n  - {op}\n", capsys)
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(
        f"hexcut: error: {tmp_path / 's.yaml'}: {where}: removes label 2 (tumour) entirely "
        f"(2 voxels before it), but the scene gives it a material: {hint}, or"
    ), err


def test_a_label_removed_as_asked_or_without_a_material_is_only_noted(tmp_path, capsys):
    labels = _two_labels()
    labels[8, 8, 8] = 3  # a speck of a label with no material: remove_islands takes it, with a note
    _mm_nifti(tmp_path / "v.nii.gz", labels)
    body = "volume: {path: v.nii.gz}\n" + MATERIALS
    rc, out_lines, err, out = _run(
        tmp_path,
        body + "preprocess:\n  - remove_islands: {min_voxels: 2, labels: [3]}\n  - merge: {labels: [2], into: 1}\n",
        capsys,
    )
    assert rc == 0, err
    notes = [x for x in out_lines if x.startswith("preprocess: note: preprocess[")]
    assert notes == [
        "preprocess: note: preprocess[0].remove_islands removed label 3 entirely (1 voxel before it; "
        "it has no material)",
        "preprocess: note: preprocess[1].merge removed label 2 entirely (2 voxels before it; as asked)",
    ]
    assert [r["labels_vanished"] for r in _prov(out)["operations"]] == [[3], [2]]


def test_unknown_labels_made_void_are_noted_under_their_own_name(tmp_path, capsys):
    labels = _two_labels()
    labels[0, 0, 0] = 7  # no material: unknown_labels: void drops it, as asked
    _mm_nifti(tmp_path / "v.nii.gz", labels)
    rc, out_lines, err, out = _run(
        tmp_path, "volume: {path: v.nii.gz}\n" + MATERIALS + "unknown_labels: void\n", capsys
    )
    assert rc == 0, err
    assert "preprocess: note: unknown_labels: void removed label 7 entirely (1 voxel before it; as asked)" in out_lines
    assert not [x for x in out_lines if "preprocess[0]" in x], out_lines
    assert _prov(out)["operations"][-1]["labels_vanished"] == [7]
