"""The preprocess stage: Slicer segment names, label tables, unknown labels, provenance, and the
index-to-world map carried into every output."""

import json

import h5py
import numpy as np
import pytest

import volume_files as vf
from conftest import random_rotation
from pipeline import api
from pipeline.errors import InputError
from pipeline.scene import load_scene
from preprocess.volume import read_volume

QUIET = {"log": lambda s: None}


def _labels():
    labels = np.zeros((10, 8, 6), np.int32)
    labels[1:9, 1:7, 1:5] = 1
    labels[3:6, 2:5, 2:4] = 2
    return labels


def _scene(tmp_path, body: str, name="s.yaml"):
    p = tmp_path / name
    p.write_text("name: t\nsolver: {dt: 0.01, steps: 1, device: cpu}\n" + body)
    return load_scene(p)


def test_slicer_segment_names_resolve_to_their_label_values(tmp_path):
    labels = _labels() * 3  # Slicer label values need not be 1..n: here 3 and 6
    vf.write_slicer_segmentation(tmp_path / "seg.seg.nrrd", labels, [("liver", 3, 0), ("tumor", 6, 0)])
    scene = _scene(tmp_path, """\
volume: {path: seg.seg.nrrd}
materials:
  liver: {E: 3.0e3, nu: 0.45, density: 1050}
  tumor: {name: hard tumour, E: 3.0e4, nu: 0.45, density: 1100}
preprocess:
  - remove_islands: {min_voxels: 2, labels: [tumor]}
""")
    assert [(m.label, m.name) for m in scene.materials] == [(3, "liver"), (6, "hard tumour")]
    assert scene.preprocess[0].labels == (6,)
    target = api.preprocess_stage(scene, tmp_path / "out", **QUIET)
    vol = read_volume(target)
    assert np.array_equal(vol.labels, labels)
    assert [(s.name, s.label) for s in vol.segments] == [("liver", 3), ("tumor", 6)]
    assert vol.space == "LPS"


def test_a_segment_name_that_is_not_there_is_named_in_the_error(tmp_path):
    vf.write_slicer_segmentation(tmp_path / "seg.seg.nrrd", _labels(), [("liver", 1, 0), ("tumor", 2, 0)])
    with pytest.raises(InputError, match=r"s\.yaml: materials\.spleen: no segment named 'spleen' "
                                         r"\(segments: liver, tumor\)"):
        _scene(tmp_path, "volume: {path: seg.seg.nrrd}\nmaterials:\n  spleen: {E: 1, nu: 0.3, density: 1}\n")


def test_layered_segmentation_with_clashing_values_is_renumbered_and_overlaps_go_to_the_later(tmp_path):
    a = np.zeros((6, 5, 4), np.uint8)
    b = np.zeros((6, 5, 4), np.uint8)
    a[1:4] = 1
    b[3:5] = 1  # overlaps a at x = 3; both layers use value 1
    vf.write_slicer_segmentation(tmp_path / "seg.seg.nrrd", np.stack([a, b]), [("bone", 1, 0), ("muscle", 1, 1)])
    scene = _scene(tmp_path, "volume: {path: seg.seg.nrrd}\nmaterials:\n"
                             "  bone: {E: 1.0e9, nu: 0.3, density: 1900}\n"
                             "  muscle: {E: 1.0e4, nu: 0.45, density: 1060}\n")
    assert [m.label for m in scene.materials] == [1, 2]
    vol = read_volume(tmp_path / "seg.seg.nrrd")
    assert np.all(vol.labels[1:3] == 1) and np.all(vol.labels[3:5] == 2) and np.all(vol.labels[[0, 5]] == 0)


def test_materials_from_a_csv_label_table_with_a_void_row(tmp_path):
    np.save(tmp_path / "v.npy", _labels() + (np.arange(10)[:, None, None] == 0) * 9)  # label 9 on one face
    (tmp_path / "tissue.csv").write_text("label,name,E,nu,density,role\n1,fat,2.0e3,0.45,950,\n"
                                         "2,muscle,1.2e4,0.45,1060,material\n9,,,,,void\n")
    scene = _scene(tmp_path, "volume: {path: v.npy, spacing: [0.001, 0.001, 0.001]}\nmaterials: tissue.csv\n")
    assert [(m.label, m.name, m.E) for m in scene.materials] == [(1, "fat", 2.0e3), (2, "muscle", 1.2e4)]
    assert scene.void_labels == {0, 9}
    vol = read_volume(api.preprocess_stage(scene, tmp_path / "out", **QUIET))
    assert 9 in vol.labels  # void stays in the volume as void; the mesh leaves it out


@pytest.mark.parametrize("row,field", [("1,fat,-5,0.45,950", "row 2.E"), ("1,fat,2e3,0.5,950", "row 2.nu"),
                                       ("x1,fat,2e3,0.3,950", "row 2.label"), ("1,fat,2e3,0.3", "row 2.density")])
def test_a_bad_label_table_row_is_named(tmp_path, row, field):
    np.save(tmp_path / "v.npy", _labels())
    (tmp_path / "t.csv").write_text("label,name,E,nu,density\n" + row + "\n")
    with pytest.raises(InputError) as err:
        _scene(tmp_path, "volume: {path: v.npy, spacing: [1, 1, 1]}\nmaterials: t.csv\n")
    assert str(err.value).startswith(f"{tmp_path / 't.csv'}: {field}:"), str(err.value)


def test_unknown_labels_stop_the_run_or_become_void_when_asked(tmp_path):
    labels = _labels()
    labels[0, 0, 0] = 7
    np.save(tmp_path / "v.npy", labels)
    body = "volume: {path: v.npy, spacing: [1, 1, 1]}\nmaterials:\n  1: {E: 1, nu: 0.3, density: 1}\n" \
           "  2: {E: 2, nu: 0.3, density: 1}\n"
    with pytest.raises(InputError, match="label 7 occurs .* unknown_labels: void"):
        api.preprocess_stage(_scene(tmp_path, body), tmp_path / "a", **QUIET)
    assert not (tmp_path / "a" / "volume.h5").exists()
    labels[0, 0, 1], labels[0, 1, 0] = 9, 11  # every unmapped label is named at once
    np.save(tmp_path / "v.npy", labels)
    with pytest.raises(InputError, match="3 labels 7, 9, 11 occur .* have no material"):
        api.preprocess_stage(_scene(tmp_path, body), tmp_path / "a", **QUIET)
    labels[0, 0, 1] = labels[0, 1, 0] = 1
    np.save(tmp_path / "v.npy", labels)
    api.preprocess_stage(_scene(tmp_path, body + "unknown_labels: void\n"), tmp_path / "b", **QUIET)
    prov = json.loads((tmp_path / "b" / "preprocess.json").read_text())
    assert prov["operations"][-1]["operation"] == "unknown_labels: void"
    assert prov["operations"][-1]["changes"] == {"7->0": 1}


def test_provenance_records_input_hash_and_what_each_operation_changed(tmp_path):
    labels = _labels()
    labels[2, 2, 1] = 2  # an island of 2 in 1 (1 voxel)
    labels[7, 5, 3] = 0  # a hole in 1 (1 voxel)
    np.save(tmp_path / "v.npy", labels)
    scene = _scene(tmp_path, """\
volume: {path: v.npy, spacing: [0.001, 0.001, 0.002]}
materials:
  1: {E: 1.0e4, nu: 0.3, density: 1000}
  2: {E: 1.0e5, nu: 0.3, density: 1000}
preprocess:
  - remove_islands: {min_voxels: 3}
  - fill_holes: {}
  - crop: {margin: 0}
  - resample: {spacing: isotropic}
""")
    out = tmp_path / "out"
    api.preprocess_stage(scene, out, **QUIET)
    prov = json.loads((out / "preprocess.json").read_text())
    from preprocess.volume import file_sha256

    assert prov["input"]["sha256"] == file_sha256(tmp_path / "v.npy")
    ops = prov["operations"]
    assert [o["operation"] for o in ops] == ["remove_islands", "fill_holes", "crop", "resample"]
    assert ops[0]["changes"] == {"2->1": 1} and ops[1]["changes"] == {"0->1": 1}
    assert ops[2]["shape_after"] == [8, 6, 4] and ops[3]["shape_after"] == [8, 6, 8]
    vol = read_volume(out / "volume.h5")
    assert np.allclose(vol.spacing, 0.001)
    values, counts = np.unique(vol.labels, return_counts=True)
    assert prov["output"]["label_counts"] == {str(int(k)): int(v) for k, v in zip(values, counts, strict=True)}
    # up to date: a second call does nothing; a changed E re-meshes but does not re-preprocess
    said = []
    api.preprocess_stage(scene, out, log=said.append)
    assert said == [f"preprocess: {out / 'volume.h5'} is up to date"]
    (tmp_path / "s2.yaml").write_text(scene.text.replace("E: 1.0e4", "E: 2.0e4"))
    said = []
    api.preprocess_stage(load_scene(tmp_path / "s2.yaml"), out, log=said.append)
    assert said == [f"preprocess: {out / 'volume.h5'} is up to date"]


def test_index_to_world_reaches_the_mesh_and_the_vtu(tmp_path):
    import meshio

    rng = np.random.default_rng(5)
    d = random_rotation(rng)
    labels = _labels()
    vf.write_labels(tmp_path / "v.nii.gz", labels, spacing=np.array([0.002, 0.003, 0.004]),
                    origin=np.array([0.1, -0.2, 0.3]), direction=d)
    scene = _scene(tmp_path, """\
volume: {path: v.nii.gz}
materials:
  1: {E: 1.0e4, nu: 0.3, density: 1000}
  2: {E: 1.0e5, nu: 0.3, density: 1000}
boundary: {fixed: [{face: zmin}]}
output: {png: false}
""")
    out = tmp_path / "out"
    api.run_all(scene, out, progress=False, **QUIET)
    vol = read_volume(tmp_path / "v.nii.gz")
    with h5py.File(out / "model.h5") as f:
        assert np.allclose(f.attrs["index_to_world"], vol.affine())
        assert f.attrs["space"] == "RAS"
    mesh = meshio.read(out / "post" / "step_00000.vtu")
    # every mesh node is a voxel corner: (index - 1/2) in the image grid maps to it
    corners = np.array(np.meshgrid(*[np.arange(n + 1) - 0.5 for n in labels.shape], indexing="ij")).reshape(3, -1).T
    world = vol.index_to_world(corners)
    dist = np.min(np.linalg.norm(mesh.points[:, None, :] - world[None, :, :], axis=2), axis=1)
    assert dist.max() < 1e-9
    report = json.loads((out / "report.json").read_text())
    assert np.allclose(report["model"]["index_to_world"], vol.affine())
    with h5py.File(out / "results.h5") as f:
        assert np.allclose(f.attrs["index_to_world"], vol.affine())
