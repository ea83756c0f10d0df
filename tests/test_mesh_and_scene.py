"""Voxel meshing (sharing, coarsening, orientation, volume) and scene loading."""

from dataclasses import FrozenInstanceError
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, random_rotation
from pipeline.scene import load_scene
from simulate import hex8
from simulate.voxel_mesh import block_majority_labels, voxel_hex_mesh
from workflows import phantoms


def test_full_box_shares_nodes():
    mesh = voxel_hex_mesh(np.ones((4, 3, 2), np.int32), np.ones(3), np.zeros(3), np.eye(3), {1: 0})
    assert mesh.n_elements == 24 and mesh.n_nodes == 5 * 4 * 3
    assert mesh.hexes.dtype == np.int32 and mesh.hexes.shape == (24, 8)


def test_mesh_covers_exactly_the_labelled_voxels(rng):
    labels = (rng.random((7, 6, 5)) < 0.6).astype(np.int32) * rng.integers(1, 3, size=(7, 6, 5))
    spacing = np.array([0.2, 0.3, 0.5])
    D = random_rotation(rng)
    mesh = voxel_hex_mesh(labels, spacing, np.array([1.0, 2.0, 3.0]), D, {1: 0, 2: 1})
    assert mesh.n_elements == np.count_nonzero(labels)
    vol = sum(hex8.element_volume(mesh.nodes[h]) for h in mesh.hexes)
    assert np.isclose(vol, np.count_nonzero(labels) * np.prod(spacing), rtol=1e-12)
    # element centres are the voxel centres of the image
    centres = mesh.nodes[mesh.hexes].mean(axis=1)
    idx = np.argwhere(labels > 0)
    assert np.allclose(centres, np.array([1.0, 2.0, 3.0]) + (idx * spacing) @ D.T)
    assert np.array_equal(mesh.label, labels[labels > 0])


def test_left_handed_direction_keeps_positive_jacobians():
    D = np.diag([1.0, -1.0, 1.0])
    mesh = voxel_hex_mesh(np.ones((2, 2, 2), np.int32), np.ones(3), np.zeros(3), D, {1: 0})
    for h in mesh.hexes:
        hex8.physical_gradients(mesh.nodes[h], np.zeros((1, 3)))  # raises on a negative Jacobian
    hex8.physical_gradients(mesh.reference_hex, np.zeros((1, 3)))


def test_coarsening_takes_the_block_majority():
    labels = np.zeros((4, 2, 2), np.int32)
    labels[:2] = 1
    labels[2:, :, :] = 2
    labels[3, 0, 0] = 0  # 7 of 8 voxels of the second block are 2
    assert block_majority_labels(labels, 2, 0).reshape(-1).tolist() == [1, 2]
    mesh = voxel_hex_mesh(labels, np.ones(3), np.zeros(3), np.eye(3), {1: 0, 2: 1}, coarsen=2)
    assert mesh.n_elements == 2 and np.isclose(hex8.element_volume(mesh.reference_hex), 8.0)


def test_phantoms_follow_the_paper():
    bar = phantoms.bar((40, 2, 2))
    counts = [np.count_nonzero(bar == k) for k in (1, 2, 3)]
    assert np.allclose(np.array(counts) / sum(counts), [0.6, 0.1, 0.3])
    steak = phantoms.steak()
    assert set(np.unique(steak)) == {0, 1, 2, 3}


@pytest.mark.parametrize("path", sorted((ROOT / "workflows" / "scenes").glob("*.yaml")), ids=lambda p: p.name)
def test_builtin_scenes_load(path: Path, tmp_path):
    made_by_make = {"mni152.yaml": "mni152_tissues.nii.gz", "armadillo_cut.yaml": "armadillo_labels.nii.gz",
                    "armadillo.yaml": "armadillo_labels.nii.gz",
                    "armadillo_single_cut.yaml": "armadillo_regions.nii.gz",
                    "armadillo_single.yaml": "armadillo_regions.nii.gz"}
    data = made_by_make.get(path.name)
    if data is not None and not (ROOT / "workflows" / "data" / data).is_file():
        # its volume is made by `make mni152` / `make armadillo` (workflows/mni152.py, armadillo.py); a scene
        # whose volume is missing is a one-line error at load, so load a copy that points at a stand-in file
        stand_in = tmp_path / data
        stand_in.write_bytes(b"")
        copy = tmp_path / path.name
        copy.write_text(path.read_text().replace(f"../data/{data}", str(stand_in))
                        .replace("../tables/", str(path.parent.parent / "tables") + "/"))
        path = copy
    scene = load_scene(path)
    assert scene.materials and scene.solver.steps >= 1
    with pytest.raises(FrozenInstanceError):
        scene.solver.dt = 1.0  # type: ignore[misc]
