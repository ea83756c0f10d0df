"""Preprocessing says what it assumed: a file that declares no length unit is read as metres, with a note
giving the extent that implies."""

import numpy as np

from pipeline import api
from pipeline.scene import load_scene


def test_a_volume_without_a_declared_unit_gets_a_note_with_its_extent(tmp_path):
    labels = np.ones((230, 2, 2), np.int32)  # 230 voxels of "1" unit: a liver read as metres
    np.save(tmp_path / "v.npy", labels)
    scene = tmp_path / "s.yaml"
    scene.write_text("volume: {path: v.npy, spacing: [1, 1, 1]}\n"
                     "materials: {1: {name: m, E: 1.0e6, nu: 0.3, density: 1000.0}}\n")
    lines = []
    api.preprocess_stage(load_scene(scene), tmp_path / "o", log=lines.append)
    note = [x for x in lines if "declares no length unit" in x]
    assert note and "spans 230 x 2 x 2 m" in note[0] and "volume.unit" in note[0]
    scene.write_text(scene.read_text().replace("spacing: [1, 1, 1]}", "spacing: [1, 1, 1], unit: mm}"))
    lines.clear()
    api.preprocess_stage(load_scene(scene), tmp_path / "p", log=lines.append)
    assert not [x for x in lines if "declares no length unit" in x]
