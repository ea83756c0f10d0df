"""A real segmentation end to end: nilearn's MNI152 2009 templates -> labels -> preprocess -> mesh ->
static indentation -> VTU. Coarser than workflows/scenes/mni152.yaml (8 mm voxels) to stay quick."""

import json

import numpy as np
import pytest

from pipeline import api
from pipeline.scene import load_scene
from preprocess.volume import read_volume

mni152 = pytest.importorskip("workflows.mni152")
nib = pytest.importorskip("nibabel")
try:
    TEMPLATES = mni152.template_dir()
except FileNotFoundError:
    pytest.skip("nilearn (requirements-workflows.txt) is not installed", allow_module_level=True)


@pytest.fixture(scope="module")
def tissues(tmp_path_factory):
    return mni152.build(tmp_path_factory.mktemp("mni") / "mni152_tissues.nii.gz")


def test_labels_follow_nilearn_definitions_and_keep_the_affine(tissues):
    t1 = nib.load(str(TEMPLATES / mni152.TEMPLATES["t1"]))
    gm = np.asanyarray(nib.load(str(TEMPLATES / mni152.TEMPLATES["gm"])).dataobj) / 255.0
    wm = np.asanyarray(nib.load(str(TEMPLATES / mni152.TEMPLATES["wm"])).dataobj) / 255.0
    t1d = np.asanyarray(t1.dataobj).astype(float)
    mask = t1d / t1d.max() > 0.2
    labels = np.asanyarray(nib.load(str(tissues)).dataobj)
    assert np.array_equal(nib.load(str(tissues)).affine, t1.affine)
    assert np.array_equal(labels > 0, mask)
    csf = np.clip(mask - gm - wm, 0, None)
    probs = np.stack([gm, wm, csf])
    chosen = np.take_along_axis(probs, (labels.astype(int) - 1).clip(0)[None], 0)[0]
    assert np.all(chosen[mask] >= probs.max(axis=0)[mask] - 1e-7)  # the largest probability wins
    assert set(np.unique(labels)) == {0, 1, 2, 3}


def test_reader_world_coordinates_match_nibabel_affine_in_metres(tissues):
    vol = read_volume(tissues)
    assert vol.provenance["unit"] == "mm" and vol.space == "RAS"
    affine = nib.load(str(tissues)).affine
    idx = np.array([[0, 0, 0], [196, 232, 188], [98, 120, 70]])
    want = (np.c_[idx, np.ones(3)] @ affine.T)[:, :3] * 1e-3
    assert np.allclose(vol.index_to_world(idx), want, atol=1e-12)


def test_mni152_indentation_end_to_end(tissues, tmp_path):
    from pathlib import Path

    text = (Path(mni152.__file__).parent / "scenes" / "mni152.yaml").read_text()
    text = (text.replace("../data/mni152_tissues.nii.gz", str(tissues))
            .replace("../tables/mni152_tissues.csv",
                     str(Path(mni152.__file__).parent / "tables" / "mni152_tissues.csv"))
            .replace("spacing: 4}", "spacing: 8}").replace("dt: 0.5 ", "dt: 1.0 ").replace("steps: 2", "steps: 1")
            .replace("device: auto", "device: cpu"))
    (tmp_path / "mni.yaml").write_text(text)
    scene = load_scene(tmp_path / "mni.yaml")
    out = tmp_path / "run"
    api.run_all(scene, out, progress=False, log=lambda s: None)
    prov = json.loads((out / "preprocess.json").read_text())
    assert [o["operation"] for o in prov["operations"]] == ["remove_islands", "fill_holes", "crop", "resample"]
    report = json.loads((out / "report.json").read_text())
    assert report["problem"]["materials"] == ["grey matter", "white matter", "CSF"]
    # the indenter's nodes went down exactly 5 mm, the base stayed put, stresses are finite
    import h5py

    from simulate.model import read_model

    nodes = read_model(out / "model.h5").mesh.nodes
    with h5py.File(out / "results.h5") as f:
        u = f["fields/displacement"][-1]
    lo, hi = np.array([-0.012, -0.040, 0.060]), np.array([0.012, -0.010, 1])
    pressed = np.all((nodes >= lo) & (nodes <= hi), axis=1)
    assert pressed.sum() > 0 and np.allclose(u[pressed, 2], -0.005, atol=1e-9)
    assert np.all(u[nodes[:, 2] <= -0.050] == 0)
    assert np.isfinite(report["summary"]["max_von_mises_pa"]) and report["summary"]["max_von_mises_pa"] > 0
    assert (out / "post" / "results.pvd").is_file() and (out / "post" / "von_mises.png").is_file()
