"""workflows/armadillo.py on a surface of known shape (the Armadillo itself comes from Debian's libcgal-demo,
which `make armadillo` downloads; CI does not): an OFF cube is voxelised to the voxels whose centres lie inside,
and the layers by depth are where the distances put them."""

import numpy as np

from workflows import armadillo


def _cube_off(a: float) -> bytes:
    v = np.array([[x, y, z] for z in (0, a) for y in (0, a) for x in (0, a)], float)
    quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    tris = [t for q in quads for t in ((q[0], q[1], q[2]), (q[0], q[2], q[3]))]
    lines = ["OFF", f"{len(v)} {len(tris)} 0"] + [" ".join(map(str, p)) for p in v] + [f"3 {a} {b} {c}" for a, b, c
                                                                                    in tris]
    return ("\n".join(lines) + "\n").encode()


def test_a_cube_voxelises_to_the_voxels_inside_it_in_three_layers():
    points, triangles = armadillo.read_off(_cube_off(0.1))
    assert points.shape == (8, 3) and triangles.shape == (12, 3)
    inside, origin = armadillo.voxelise(points, triangles, 0.01)
    centres = origin + 0.01 * np.argwhere(np.ones(inside.shape, bool))
    want = np.all((centres > 0.0) & (centres < 0.1), axis=1).reshape(inside.shape)
    # voxel centres on the surface itself (x = 0 or 0.1 exactly) may go either way
    on_surface = np.any(np.isclose(centres, 0.0) | np.isclose(centres, 0.1), axis=1).reshape(inside.shape)
    assert np.array_equal(inside[~on_surface], want[~on_surface]) and want.sum() == 9 ** 3
    labels = armadillo.layered_labels(want, 0.01, skin=0.015, core=0.035)
    # a voxel's depth is its distance to the nearest outside voxel centre: 1 cm on the outermost layer
    assert set(np.unique(labels)) == {0, 1, 2, 3}
    i = np.argwhere(want)[:, 0]
    depth_x = np.minimum(i - i.min(), i.max() - i) + 1  # along x alone, in voxels
    assert np.all(labels[want][depth_x == 1] == 1)  # the skin: 1 cm deep at most
    centre = tuple(np.argwhere(want).mean(axis=0).round().astype(int))
    assert labels[centre] == 3  # 5 cm deep: the core


def test_the_regions_layout_labels_each_height_band_through_and_through():
    # the cube 10 cm tall at 1 cm voxels, the centres inside at z = 1 .. 9 cm: below 0.35 x 10 cm the legs (z = 1,
    # 2, 3 cm: 3 slices of 9 x 9), from 0.66 x 10 cm up the head (7, 8, 9 cm), the torso between (4, 5, 6 cm)
    points, triangles = armadillo.read_off(_cube_off(0.1))
    inside, origin = armadillo.voxelise(points, triangles, 0.01)
    centres = origin + 0.01 * np.argwhere(np.ones(inside.shape, bool))
    want = np.all((centres > 0.0) & (centres < 0.1), axis=1).reshape(inside.shape)
    labels = armadillo.region_labels(want, origin, 0.01, 0.1)
    assert np.all(labels[~want] == 0)
    z = origin[2] + 0.01 * np.argwhere(want)[:, 2]
    assert np.array_equal(labels[want], np.where(z < 0.035, 1, np.where(z < 0.066, 2, 3)))
    assert [int((labels == k).sum()) for k in (1, 2, 3)] == [3 * 81] * 3
