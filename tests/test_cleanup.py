"""Clean-up operations change exactly what they should on synthetic label maps, and nothing else."""

import numpy as np
import pytest

from preprocess import cleanup
from preprocess.operations import Crop, Resample, apply_operations
from preprocess.volume import make_volume


def _block():
    """A 20x16x12 volume: void (0) around a box of label 1 with a box of label 2 inside it."""
    labels = np.zeros((20, 16, 12), np.int32)
    labels[2:18, 2:14, 2:10] = 1
    labels[6:12, 5:10, 4:8] = 2
    return labels


def test_islands_join_their_surroundings_and_nothing_else_moves():
    labels = _block()
    before = labels.copy()
    labels[3, 3, 3] = 2  # a speck of 2 inside 1 -> 1
    labels[0, 0, 0] = 1  # a speck of 1 in the void corner -> 0
    labels[14:16, 11:13, 3] = 2  # 4 voxels of 2 inside 1 -> 1 (threshold 5)
    out = cleanup.remove_islands(labels, {1: 5, 2: 5})
    assert np.array_equal(out, before)
    # the big pieces are at or above any threshold they were given: untouched
    assert np.array_equal(cleanup.remove_islands(before, {1: 48, 2: 100}), before)


def test_island_threshold_is_per_label():
    labels = _block()
    labels[3, 3, 3] = 2
    out = cleanup.remove_islands(labels, {1: 5})  # label 2's islands are not asked about
    assert out[3, 3, 3] == 2
    assert cleanup.transitions(labels, out) == {}


def test_island_on_an_interface_goes_to_the_majority_of_its_faces():
    labels = _block()  # label 2 fills [6:12, 5:10, 4:8] inside label 1
    inner = labels.copy()
    inner[11, 7, 6] = 3  # on 2's +x face: five faces touch 2, one touches 1
    assert cleanup.remove_islands(inner, {3: 2})[11, 7, 6] == 2
    outer = labels.copy()
    outer[12, 7, 6] = 3  # just outside it: one face touches 2, five touch 1
    assert cleanup.remove_islands(outer, {3: 2})[12, 7, 6] == 1
    both = labels.copy()
    both[11:13, 7, 6] = 3  # one piece of two voxels: 5 votes for 2, 5 for 1; the tie goes to the smaller label
    assert np.all(cleanup.remove_islands(both, {3: 3})[11:13, 7, 6] == 1)


def test_fill_holes_fills_enclosed_void_only():
    labels = _block()
    labels[4:6, 4:6, 4:6] = 0  # an enclosed cavity in 1
    labels[8, 7, 5] = 0  # a one-voxel hole in 2
    labels[2:18, 2, 5] = 0  # a groove open to the outside: not a hole
    out = cleanup.fill_holes(labels, {0})
    assert np.all(out[4:6, 4:6, 4:6] == 1) and out[8, 7, 5] == 2
    assert np.all(out[2:18, 2, 5] == 0)
    assert cleanup.transitions(labels, out) == {"0->1": 8, "0->2": 1}
    # a size cap leaves the bigger cavity open
    capped = cleanup.fill_holes(labels, {0}, max_voxels=4)
    assert np.all(capped[4:6, 4:6, 4:6] == 0) and capped[8, 7, 5] == 2


def test_open_removes_a_thin_spur_and_keeps_the_body():
    labels = np.zeros((24, 24, 24), np.int32)
    labels[4:20, 4:20, 4:20] = 1
    labels[20:23, 11, 11] = 1  # a one-voxel-thick spur sticking out into the void
    out = cleanup.open_label(labels, 1, radius=1)
    # the spur's root voxel is covered by the ball centred on the face voxel below it (which survives
    # erosion because the spur is there): opening keeps it, by definition; the rest goes
    assert out[20, 11, 11] == 1 and np.all(out[21:23, 11, 11] == 0)
    # the cube's interior is untouched; only its edges/corners may be rounded by a radius-1 ball
    assert np.all(out[5:19, 5:19, 5:19] == 1)
    assert set(cleanup.transitions(labels, out)) <= {"1->0"}


def test_close_bridges_a_crack_but_never_takes_another_tissue():
    labels = np.zeros((20, 20, 20), np.int32)
    labels[3:17, 3:17, 3:17] = 1
    labels[3:17, 9, 3:17] = 0  # a one-voxel crack through the middle
    labels[3:17, 9, 3] = 2  # ... whose one edge is another tissue
    out = cleanup.close_label(labels, 1, radius=1, void_labels={0})
    assert np.all(out[4:16, 9, 4:16] == 1)
    assert np.all(out[3:17, 9, 3] == 2)
    assert set(cleanup.transitions(labels, out)) == {"0->1"}


def test_crop_keeps_world_positions_and_margin():
    labels = _block()
    vol = make_volume(labels, (0.5, 1.0, 2.0), origin=(1.0, 2.0, 3.0), direction=np.diag([1.0, -1.0, -1.0]))
    out, records = apply_operations(vol, (Crop(margin=1),), frozenset({0}), "scene.yaml", log=lambda s: None)
    assert out.labels.shape == (18, 14, 10)
    assert np.array_equal(out.labels, labels[1:19, 1:15, 1:11])
    assert np.allclose(out.index_to_world([0, 0, 0]), vol.index_to_world([1, 1, 1]))
    assert records[0]["shape_after"] == [18, 14, 10]


def test_resample_nearest_keeps_extent_and_labels():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 4, size=(6, 8, 5)).astype(np.int32)
    vol = make_volume(labels, (1.0, 0.5, 2.0), origin=(0.0, 0.0, 0.0))
    out, _ = apply_operations(vol, (Resample(spacing=None),), frozenset({0}), "scene.yaml", log=lambda s: None)
    assert np.allclose(out.spacing, 0.5) and out.labels.shape == (12, 8, 20)
    # every new voxel centre lies inside the old voxel it copied
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in out.labels.shape], indexing="ij"), -1).reshape(-1, 3)
    world = out.index_to_world(idx)
    old = np.floor((world - vol.origin) / vol.spacing + 0.5).astype(int)
    assert np.array_equal(out.labels.reshape(-1), labels[old[:, 0], old[:, 1], old[:, 2]])
    # same physical extent: first and last faces coincide
    lo_old = vol.origin - 0.5 * vol.spacing
    lo_new = out.origin - 0.5 * out.spacing
    assert np.allclose(lo_old, lo_new)
    assert np.allclose(lo_old + np.array(labels.shape) * vol.spacing, lo_new + np.array(out.labels.shape) * 0.5)


def test_resample_with_rotated_direction_keeps_first_face():
    labels = np.ones((4, 4, 4), np.int32)
    d = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    vol = make_volume(labels, (2.0, 2.0, 1.0), origin=(5.0, 0.0, 0.0), direction=d)
    out, _ = apply_operations(vol, (Resample(spacing=1.0),), frozenset({0}), "scene.yaml", log=lambda s: None)
    face_old = vol.origin - d @ (0.5 * vol.spacing)
    face_new = out.origin - d @ (0.5 * out.spacing)
    assert np.allclose(face_old, face_new) and out.labels.shape == (8, 8, 4)


@pytest.mark.parametrize("connectivity,expected", [(6, 2), (26, 1)])
def test_connectivity_decides_what_an_island_is(connectivity, expected):
    labels = np.zeros((6, 6, 6), np.int32)
    labels[1, 1, 1] = labels[2, 2, 2] = 1  # touch at a corner only
    pieces = cleanup.ndimage.label(labels == 1, cleanup.structure(connectivity))[1]
    assert pieces == expected
