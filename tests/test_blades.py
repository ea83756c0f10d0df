"""Scripted blades (simulate/blades.py): poses between keyframes, the swept surface, and the scene's blades: section.

The mathematics is checked against what it must be: keyframes hit exactly, the linear midpoint and half-angle
rotation (scipy's Slerp), the smooth path at rest at its ends and with a continuous angular velocity, a straight
planar cut sweeping edge length x travel in its plane, an arc sweeping circles of the edge points' radii, the
depth clip, inactive intervals and the sub-sampling limits. Bad blades in a scene give one line naming the key.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation, Slerp

from pipeline.errors import InputError
from pipeline.scene import load_scene
from simulate.blades import (
    Blade,
    BladeError,
    Keyframe,
    active_interval,
    blade_bounds,
    blade_pose,
    clipped_edge,
    cutting_edge,
    edge_length,
    misses,
    swept_times,
    swept_triangles,
    triangle_areas,
)

STRAIGHT = ((0.0, 0.0, 0.0), (0.0, 0.0, -0.02))


def _blade(frames, edge=STRAIGHT, **kw) -> Blade:
    return Blade(name="b", edge=edge, keyframes=tuple(Keyframe(*f) for f in frames), **kw)


#: four keyframes turning about changing axes while moving (every segment under pi)
WANDER = [
    (0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    (1.0, (0.01, 0.0, 0.0), (0.0, 0.0, 1.0)),
    (2.5, (0.01, 0.02, 0.0), (0.5, 0.3, 1.8)),
    (3.0, (0.0, 0.02, 0.01), (0.2, 0.2, 2.5)),
]


def _angular_velocity(blade, ta, tb) -> np.ndarray:
    """World-frame angular velocity between two close times."""
    Ra, Rb = blade_pose(blade, ta)[0], blade_pose(blade, tb)[0]
    return Rotation.from_matrix(Rb @ Ra.T).as_rotvec() / (tb - ta)


def _velocity(blade, ta, tb) -> np.ndarray:
    return (blade_pose(blade, tb)[1] - blade_pose(blade, ta)[1]) / (tb - ta)


# ----------------------------------------------------------------------------------------------- poses


@pytest.mark.parametrize("interpolation", ["linear", "smooth"])
def test_the_pose_at_a_keyframe_is_that_keyframe_exactly(interpolation):
    blade = _blade(WANDER, interpolation=interpolation)
    for t, position, rotation in WANDER:
        R, p = blade_pose(blade, t)
        assert np.array_equal(R, Rotation.from_rotvec(rotation).as_matrix()), t
        assert np.array_equal(p, np.array(position)), t


def test_linear_halfway_is_the_midpoint_and_the_half_angle_rotation():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    r0 = Rotation.from_rotvec([0.1, -0.2, 0.3])
    r1 = r0 * Rotation.from_rotvec(1.2 * axis)  # a turn of 1.2 rad about axis, in the blade frame
    blade = _blade([(1.0, (0.0, 0.0, 0.0), tuple(r0.as_rotvec())), (3.0, (0.02, -0.04, 0.06), tuple(r1.as_rotvec()))])
    R, p = blade_pose(blade, 2.0)
    assert np.allclose(p, [0.01, -0.02, 0.03], rtol=0, atol=1e-15)
    half = (r0 * Rotation.from_rotvec(0.6 * axis)).as_matrix()
    assert np.allclose(R, half, rtol=0, atol=1e-14)
    assert math.isclose(Rotation.from_matrix(r0.as_matrix().T @ R).magnitude(), 0.6, abs_tol=1e-12)


def test_linear_rotation_is_scipys_slerp_everywhere():
    blade = _blade(WANDER)
    slerp = Slerp([f[0] for f in WANDER], Rotation.from_rotvec([f[2] for f in WANDER]))
    for t in np.linspace(0.0, 3.0, 37):
        assert np.allclose(blade_pose(blade, t)[0], slerp(t).as_matrix(), rtol=0, atol=1e-13), t


def test_smooth_is_at_rest_at_the_first_and_last_keyframe():
    blade = _blade(WANDER, interpolation="smooth")
    h = 1e-6
    for ta, tb in ((0.0, h), (3.0 - h, 3.0)):
        assert np.linalg.norm(_velocity(blade, ta, tb)) < 1e-4, (ta, _velocity(blade, ta, tb))
        assert np.linalg.norm(_angular_velocity(blade, ta, tb)) < 1e-4, (ta, _angular_velocity(blade, ta, tb))
    # while in between it moves at a speed of the order of 0.01 m/s and 1 rad/s
    assert np.linalg.norm(_velocity(blade, 1.5, 1.5 + h)) > 1e-3
    assert np.linalg.norm(_angular_velocity(blade, 1.5, 1.5 + h)) > 0.1


def test_smooth_velocity_and_angular_velocity_are_continuous_across_interior_keyframes():
    blade = _blade(WANDER, interpolation="smooth")
    h = 1e-6
    for t in (1.0, 2.5):
        v_left, v_right = _velocity(blade, t - 2 * h, t - h), _velocity(blade, t + h, t + 2 * h)
        w_left, w_right = _angular_velocity(blade, t - 2 * h, t - h), _angular_velocity(blade, t + h, t + 2 * h)
        assert np.allclose(v_left, v_right, atol=1e-6 + 1e-4 * np.linalg.norm(v_left)), (t, v_left, v_right)
        assert np.allclose(w_left, w_right, atol=1e-4 * np.linalg.norm(w_left)), (t, w_left, w_right)
    # the Catmull-Rom tangent at keyframe 1: (p2 - p0) / (t2 - t0)
    assert np.allclose(_velocity(blade, 1.0 - h, 1.0 + h), np.subtract(WANDER[2][1], WANDER[0][1]) / 2.5, atol=1e-6)


def test_two_smooth_keyframes_ease_along_the_linear_path():
    """Between two keyframes smooth is the linear path run at smoothstep speed: s = 3u^2 - 2u^3."""
    frames = [(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (2.0, (0.04, 0.0, 0.0), (0.0, 0.0, 1.0))]
    linear, smooth = _blade(frames), _blade(frames, interpolation="smooth")
    for u in (0.1, 0.3, 0.5, 0.8):
        s = 3 * u * u - 2 * u**3
        R_s, p_s = blade_pose(smooth, 2.0 * u)
        R_l, p_l = blade_pose(linear, 2.0 * s)
        assert np.allclose(R_s, R_l, atol=1e-13) and np.allclose(p_s, p_l, atol=1e-15), u


def test_the_pose_is_held_outside_the_keyframes_and_none_outside_the_active_interval():
    blade = _blade(WANDER[:2], start=-1.0, end=2.0)
    assert active_interval(blade) == (-1.0, 2.0)
    for t, k in ((-1.0, 0), (-0.5, 0), (1.5, 1), (2.0, 1)):
        R, p = blade_pose(blade, t)
        assert np.array_equal(p, WANDER[k][1]) and np.array_equal(R, Rotation.from_rotvec(WANDER[k][2]).as_matrix())
    assert blade_pose(blade, -1.0001) is None and blade_pose(blade, 2.0001) is None
    assert cutting_edge(blade, 3.0) is None
    assert active_interval(_blade(WANDER)) == (0.0, 3.0)


def test_one_keyframe_with_an_interval_holds_its_pose_and_sweeps_nothing():
    blade = _blade([(0.5, (0.01, 0.02, 0.03), (0.0, 0.3, 0.0))], start=0.0, end=1.0)
    assert np.array_equal(blade_pose(blade, 0.9)[1], [0.01, 0.02, 0.03])
    assert swept_triangles(blade, 0.0, 1.0).shape == (0, 3, 3)
    lo, hi = blade_bounds(blade)
    edge = cutting_edge(blade, 0.5)
    assert np.allclose(lo, edge.min(axis=0)) and np.allclose(hi, edge.max(axis=0))


# ----------------------------------------------------------------------------------------------- sweeps


@pytest.mark.parametrize("interpolation", ["linear", "smooth"])
def test_a_straight_planar_cut_sweeps_edge_length_times_travel_in_its_plane(interpolation):
    L, D, y = 0.02, 0.05, 0.013
    blade = _blade([(0.0, (0.0, y, 0.03), (0.0, 0.0, 0.0)), (1.0, (D, y, 0.03), (0.0, 0.0, 0.0))],
                   interpolation=interpolation)
    tris = swept_triangles(blade, 0.0, 1.0, max_step=0.004)
    assert len(tris) >= 2 * math.ceil(D / 0.004)
    assert np.all(tris[..., 1] == y)  # every vertex in the plane y = const
    assert math.isclose(triangle_areas(tris).sum(), L * D, rel_tol=1e-12)
    assert np.allclose(tris[..., 2].min(), 0.03 - L) and np.allclose(tris[..., 2].max(), 0.03)
    # the same cut in steps: the per-step sweeps add up to the whole, none overlapping
    steps = np.linspace(0.0, 1.0, 11)
    parts = [swept_triangles(blade, a, b, max_step=0.004) for a, b in zip(steps[:-1], steps[1:], strict=True)]
    assert math.isclose(sum(triangle_areas(p).sum() for p in parts), L * D, rel_tol=1e-12)


def test_a_polyline_planar_cut_sweeps_its_length_times_travel():
    edge = ((0.0, 0.0, 0.0), (0.003, 0.0, -0.004), (0.003, 0.0, -0.01), (0.0, 0.0, -0.012))
    L = edge_length(edge)
    assert math.isclose(L, 0.005 + 0.006 + math.hypot(0.003, 0.002))
    blade = _blade([(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (1.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))], edge=edge)
    assert swept_triangles(blade, 0.0, 1.0).shape == (0, 3, 3)  # at rest: all degenerate, dropped
    blade = _blade([(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (1.0, (0.0, 0.04, 0.0), (0.0, 0.0, 0.0))], edge=edge)
    tris = swept_triangles(blade, 0.0, 1.0)
    # travel along y, normal to the edge's x-z plane: the swept area is the edge's length times the travel
    assert math.isclose(triangle_areas(tris).sum(), L * 0.04, rel_tol=1e-12)


def test_an_arc_sweeps_circles_of_the_edge_points_radii():
    """The blade turns 1.5 rad about z through its frame's origin, which is the arc's centre: each edge vertex
    stays at its own distance from the axis and height, and the chords approach the annular sector's area."""
    r1, r2, z, angle = 0.01, 0.03, -0.005, 1.5
    edge = ((r1, 0.0, z), (0.02, 0.0, z), (r2, 0.0, z))
    centre = np.array([0.1, 0.2, 0.3])
    blade = _blade([(0.0, tuple(centre), (0.0, 0.0, 0.0)), (1.0, tuple(centre), (0.0, 0.0, angle))], edge=edge)
    max_angle = 0.05
    tris = swept_triangles(blade, 0.0, 1.0, max_angle=max_angle)
    d = tris.reshape(-1, 3) - centre
    radii = np.hypot(d[:, 0], d[:, 1])
    assert np.allclose(d[:, 2], z, atol=1e-15)
    nearest = np.abs(radii[:, None] - np.array([r1, 0.02, r2])[None, :]).min(axis=1)
    assert nearest.max() < 1e-15
    n = math.ceil(angle / max_angle)
    assert len(tris) == 2 * 2 * n  # two segments, n sub-intervals, two triangles each
    chord = n * math.sin(angle / n) / angle  # polygon over arc, for the area of the fan of chords
    assert math.isclose(triangle_areas(tris).sum(), 0.5 * angle * (r2**2 - r1**2) * chord, rel_tol=1e-12)
    # the last vertices lie on the keyframe's angle
    end = cutting_edge(blade, 1.0) - centre
    assert np.allclose(np.arctan2(end[:, 1], end[:, 0]), angle)


def test_a_blade_turning_about_its_tip_drops_the_degenerate_triangles_at_the_tip():
    blade = _blade([(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (1.0, (0.0, 0.0, 0.0), (0.6, 0.0, 0.0))])
    tris = swept_triangles(blade, 0.0, 1.0, max_angle=0.1)
    assert len(tris) == 6  # 6 sub-intervals, one triangle each: the other's two tip vertices coincide
    assert triangle_areas(tris).min() > 0
    assert math.isclose(triangle_areas(tris).sum(), 0.5 * 0.02**2 * 6 * math.sin(0.1), rel_tol=1e-12)


def test_the_depth_clip_shortens_the_edge_to_depth():
    edge = ((0.0, 0.0, 0.0), (0.0, 0.0, -0.004), (0.003, 0.0, -0.008), (0.003, 0.0, -0.02))
    full = _blade([(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (1.0, (0.05, 0.0, 0.0), (0.0, 0.0, 0.0))], edge=edge)
    assert edge_length(clipped_edge(full)) == pytest.approx(0.021)
    for depth, points in ((0.002, 2), (0.004, 2), (0.0065, 3), (0.009, 3), (0.012, 4), (0.5, 4)):
        blade = Blade("b", edge, full.keyframes, depth=depth)
        e = clipped_edge(blade)
        assert len(e) == points, depth
        assert math.isclose(edge_length(e), min(depth, 0.021), rel_tol=1e-12), depth
        assert np.array_equal(e[:-1], np.array(edge)[: points - 1])  # a prefix of the edge, then the cut point
        world = cutting_edge(blade, 0.5)
        assert math.isclose(edge_length(world), min(depth, 0.021), rel_tol=1e-12)
        tris = swept_triangles(blade, 0.0, 1.0)  # travel along x: the x-z edge sweeps only its z extent's area
        zs = e[:, 2]
        assert math.isclose(triangle_areas(tris).sum(), (zs.max() - zs.min()) * 0.05, rel_tol=1e-9), depth


def test_inactive_intervals_give_no_triangles_and_partial_ones_are_clipped():
    frames = [(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (1.0, (0.05, 0.0, 0.0), (0.0, 0.0, 0.0))]
    blade = _blade(frames, start=0.2, end=0.6)
    for t0, t1 in ((0.0, 0.1), (0.0, 0.2), (0.6, 0.9), (0.7, 0.9), (0.3, 0.3)):
        assert swept_triangles(blade, t0, t1).shape == (0, 3, 3), (t0, t1)
    tris = swept_triangles(blade, 0.0, 1.0)
    assert math.isclose(triangle_areas(tris).sum(), 0.02 * 0.05 * 0.4, rel_tol=1e-12)
    assert math.isclose(tris[..., 0].min(), 0.01) and math.isclose(tris[..., 0].max(), 0.03)
    with pytest.raises(ValueError, match="before t0"):
        swept_triangles(blade, 0.5, 0.4)


@pytest.mark.parametrize("interpolation", ["linear", "smooth"])
@pytest.mark.parametrize("max_angle, max_step", [(0.1, None), (0.02, None), (0.3, 0.001)])
def test_sub_sampling_respects_max_angle_and_max_step(interpolation, max_angle, max_step):
    blade = _blade(WANDER, interpolation=interpolation)
    times = swept_times(blade, 0.2, 2.9, max_angle=max_angle, max_step=max_step)
    assert times[0] == 0.2 and times[-1] == 2.9 and np.all(np.diff(times) > 0)
    assert {1.0, 2.5} <= set(times.tolist())  # keyframes are samples: the linear pose bends there
    poses = [blade_pose(blade, t) for t in times]
    turns = [Rotation.from_matrix(a[0].T @ b[0]).magnitude() for a, b in zip(poses[:-1], poses[1:], strict=True)]
    assert max(turns) <= max_angle * (1 + 1e-12)
    if max_step is not None:
        edges = np.array([cutting_edge(blade, t) for t in times])
        assert np.linalg.norm(np.diff(edges, axis=0), axis=2).max() <= max_step * (1 + 1e-12)
    tris = swept_triangles(blade, 0.2, 2.9, max_angle=max_angle, max_step=max_step)
    assert len(tris) == 2 * (len(times) - 1)  # one segment; the tip moves all along, so nothing degenerate


def test_linear_sampling_is_the_fewest_even_steps():
    blade = _blade([(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (1.0, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))])
    assert len(swept_times(blade, 0.0, 1.0, max_angle=0.1)) == 11
    assert len(swept_times(blade, 0.0, 1.0, max_angle=0.099)) == 12
    assert np.allclose(np.diff(swept_times(blade, 0.0, 0.5, max_angle=0.1)), 0.1)


def test_bounds_cover_the_sweep_and_misses_says_when_a_box_is_out_of_reach():
    blade = _blade([(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), (1.0, (0.0, 0.0, 0.0), (0.0, 2.0, 0.0))])
    lo, hi = blade_bounds(blade)
    # the edge (0, 0, -0.02) turns 2 rad about y: x = -0.02 sin(a), z = -0.02 cos(a), a in [0, 2]
    a = np.linspace(0.0, 2.0, 2001)
    assert lo[0] <= -0.02 + 1e-12 and hi[0] >= 0.0 and lo[2] <= -0.02 + 1e-12 and hi[2] >= -0.02 * math.cos(2.0)
    assert lo[0] <= (-0.02 * np.sin(a)).min() and hi[2] >= (-0.02 * np.cos(a)).max()
    assert hi[0] - 0.0 < 1e-5 and lo[1] == pytest.approx(0.0, abs=1e-5)
    assert not misses(blade, [-0.001, -1, -0.001], [0.001, 1, 0.001])  # the tip's corner
    assert not misses(blade, [-0.03, -0.01, -0.03], [0.03, 0.01, 0.03])
    assert misses(blade, [0.001, -1, -1], [1, 1, 1])  # x > 0 is never reached
    assert misses(blade, [-1, 0.001, -1], [1, 1, 1])
    assert misses(blade, [-1, -1, -1], [1, 1, -0.0201])  # nor below the edge's lowest point, z = -0.02
    assert misses(blade, [-1, -1, 0.0084], [1, 1, 1])  # nor above its highest, -0.02 cos(2) = 0.00832


# ----------------------------------------------------------------------------------------------- Blade itself


@pytest.mark.parametrize(
    "kwargs, key, message",
    [
        ({"edge": ((0.0, 0.0, 0.0),)}, "edge", "at least 2 points"),
        ({"edge": ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))}, "edge[1]", "zero length"),
        ({"edge": ((0.0, 0.0, 0.0), (0.0, 0.0, math.nan))}, "edge[1]", "finite"),
        ({"keyframes": ()}, "keyframes", "at least one keyframe"),
        ({"keyframes": (Keyframe(1.0, (0, 0, 0)), Keyframe(1.0, (0, 0, 1)))}, "keyframes[1].time", "increase strictly"),
        ({"keyframes": (Keyframe(0.0, (0, 0, 0)), Keyframe(1.0, (0, 0, 0), (0, 0, 3.5)))}, "keyframes[1].rotation",
         "short way"),
        ({"keyframes": (Keyframe(0.0, (0, 0, 0)),)}, "keyframes", "spans no time"),
        ({"interpolation": "cubic"}, "interpolation", "linear, smooth"),
        ({"depth": 0.0}, "depth", "> 0"),
        ({"start": 1.0, "end": 1.0}, "end", "after start"),
        ({"start": 2.0}, "start", "before end"),
        ({"end": -1.0}, "end", "after start"),
        ({"name": ""}, "name", "non-empty"),
    ],
)
def test_a_blade_that_cannot_be_raises_naming_its_field(kwargs, key, message):
    args = {"name": "b", "edge": STRAIGHT, "keyframes": (Keyframe(0.0, (0, 0, 0)), Keyframe(1.0, (0, 0, 1)))}
    with pytest.raises(BladeError) as info:
        Blade(**{**args, **kwargs})
    assert isinstance(info.value, ValueError)
    assert info.value.key == key and message in info.value.message, str(info.value)


def test_keyframe_values_are_checked_and_normalised():
    k = Keyframe(1, [0, 1, 2], [0, 0, 1])
    assert k == Keyframe(1.0, (0.0, 1.0, 2.0), (0.0, 0.0, 1.0)) and isinstance(k.position, tuple)
    for bad in ((0.0, (0, 0)), (0.0, (0, 0, math.inf)), (math.nan, (0, 0, 0)), (0.0, (0, 0, 0), (1, 2))):
        with pytest.raises(BladeError):
            Keyframe(*bad)


# ----------------------------------------------------------------------------------------------- the scene

SCENE = {
    "name": "bladed",
    "volume": {"phantom": "block", "size": [4, 2, 2], "spacing": [0.01, 0.01, 0.01]},
    "materials": {1: {"name": "a", "E": 1.0e6, "nu": 0.3, "density": 1000.0}},
    "boundary": {"fixed": [{"face": "xmin"}]},
    "solver": {"dt": 0.01, "steps": 2, "device": "cpu"},
}

SCALPEL = {
    "name": "scalpel",
    "length": 0.02,
    "keyframes": [
        {"time": 0.0, "position": [0.0, 0.005, 0.04]},
        {"time": 0.1, "position": [0.0, 0.005, 0.02], "rotation": [0.0, 0.0, 0.0]},
        {"time": 0.5, "position": [0.04, 0.005, 0.02], "rotation_deg": [0.0, 30.0, 0.0]},
    ],
}


def _write(tmp_path, blades) -> object:
    data = copy.deepcopy(SCENE)
    data["blades"] = blades
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def test_a_scene_without_blades_has_none(tmp_path):
    data = copy.deepcopy(SCENE)
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(data))
    assert load_scene(path).blades == ()
    assert load_scene(_write(tmp_path, [])).blades == ()


def test_the_scene_loads_blades(tmp_path):
    second = {"name": "saw", "edge": [[0, 0, 0], [0.01, 0, -0.01], [0.02, 0, -0.01]], "interpolation": "smooth",
              "depth": 0.012, "start": -1.0, "end": 2.0,
              "keyframes": [{"time": 0.0, "position": [0, 0, 0]}, {"time": 1, "position": [0, 0.01, 0]}]}
    scene = load_scene(_write(tmp_path, [SCALPEL, second]))
    a, b = scene.blades
    assert a == Blade(name="scalpel", edge=((0.0, 0.0, 0.0), (0.0, 0.0, 0.02)), keyframes=(
        Keyframe(0.0, (0.0, 0.005, 0.04), (0.0, 0.0, 0.0)),
        Keyframe(0.1, (0.0, 0.005, 0.02), (0.0, 0.0, 0.0)),
        Keyframe(0.5, (0.04, 0.005, 0.02), (0.0, math.radians(30.0), 0.0))))
    assert a.interpolation == "linear" and a.depth is None and active_interval(a) == (0.0, 0.5)
    assert b.edge[2] == (0.02, 0.0, -0.01) and b.interpolation == "smooth" and b.depth == 0.012
    assert active_interval(b) == (-1.0, 2.0)  # outside the keyframes' span is allowed: the pose is held
    assert np.allclose(blade_pose(a, 0.5)[0], Rotation.from_euler("y", 30, degrees=True).as_matrix())


def test_the_reference_scalpel_meets_the_reference_block():
    from pathlib import Path

    scene = load_scene(Path(__file__).resolve().parents[1] / "workflows" / "scenes" / "reference.yaml")
    (blade,) = scene.blades
    assert not misses(blade, [-0.005, -0.005, -0.005], [0.115, 0.025, 0.025])
    assert len(swept_triangles(blade, 0.0, 0.6)) > 0


def _set(path: str, value):
    """A change to SCALPEL: ``path`` like ``keyframes.1.position`` (``-`` deletes the key)."""

    def change(blade):
        *outer, last = path.split(".")
        d = blade
        for k in outer:
            d = d[int(k)] if isinstance(d, list) else d[k]
        if isinstance(d, list):
            d[int(last)] = value
        elif value == "-":
            del d[last]
        else:
            d[last] = value
        return [blade]

    return change


def _both(blade):
    return [blade, copy.deepcopy(blade)]


#: id: (make the blades list from a copy of SCALPEL, the key the error names, a piece of its message)
BAD = {
    "unknown key": (_set("lenght", 0.02), "blades[0].lenght", "did you mean 'length'"),
    "unknown keyframe key": (_set("keyframes.0.rotaton", [0, 0, 0]), "blades[0].keyframes[0].rotaton",
                             "did you mean 'rotation'"),
    "missing name": (_set("name", "-"), "blades[0].name", "missing"),
    "duplicate name": (_both, "blades[1].name", "given twice (also blades[0])"),
    "NaN position": (_set("keyframes.1.position", [0.0, math.nan, 0.02]), "blades[0].keyframes[1].position",
                     "finite"),
    "inf time": (_set("keyframes.2.time", math.inf), "blades[0].keyframes[2].time", "finite"),
    "NaN length": (_set("length", math.nan), "blades[0].length", "finite"),
    "NaN depth": (_set("depth", math.nan), "blades[0].depth", "finite"),
    "NaN edge point": (lambda b: _set("edge", [[0, 0, 0], [0, math.nan, 0]])(_set("length", "-")(b)[0]),
                       "blades[0].edge[1]", "finite"),
    "one-point edge": (lambda b: _set("edge", [[0, 0, 0]])(_set("length", "-")(b)[0]), "blades[0].edge",
                       "at least 2"),
    "zero-length edge": (lambda b: _set("edge", [[0, 0, 0.01], [0, 0, 0.01]])(_set("length", "-")(b)[0]),
                         "blades[0].edge[1]", "zero length"),
    "repeated edge point": (lambda b: _set("edge", [[0, 0, 0], [0, 0, -0.01], [0, 0, -0.01]])(
        _set("length", "-")(b)[0]), "blades[0].edge[2]", "repeats edge[1]"),
    "edge point of 2 numbers": (lambda b: _set("edge", [[0, 0, 0], [0, 1]])(_set("length", "-")(b)[0]),
                                "blades[0].edge[1]", "3 numbers"),
    "zero length": (_set("length", 0), "blades[0].length", "must be > 0"),
    "negative length": (_set("length", -0.01), "blades[0].length", "must be > 0"),
    "negative depth": (_set("depth", -0.001), "blades[0].depth", "must be > 0"),
    "keyframes out of order": (_set("keyframes.2.time", 0.05), "blades[0].keyframes[2].time", "increase strictly"),
    "keyframes at one time": (_set("keyframes.1.time", 0.0), "blades[0].keyframes[1].time", "increase strictly"),
    "empty keyframe list": (_set("keyframes", []), "blades[0].keyframes", "at least one keyframe"),
    "no keyframes": (_set("keyframes", "-"), "blades[0].keyframes", "missing"),
    "keyframes not a list": (_set("keyframes", {"time": 0}), "blades[0].keyframes", "must be a list"),
    "one keyframe, no interval": (_set("keyframes", [{"time": 0.0, "position": [0, 0, 0]}]), "blades[0].keyframes",
                                  "spans no time"),
    "start after end": (lambda b: _set("end", 0.2)(_set("start", 0.3)(b)[0]), "blades[0].end", "after start"),
    "start equals end": (lambda b: _set("end", 0.3)(_set("start", 0.3)(b)[0]), "blades[0].end", "after start"),
    "start after the last keyframe": (_set("start", 0.5), "blades[0].start", "before end"),
    "end before the first keyframe": (_set("end", -0.1), "blades[0].end", "after start"),
    "start not a number": (_set("start", "soon"), "blades[0].start", "must be a number"),
    "position of 2 numbers": (_set("keyframes.0.position", [0, 0]), "blades[0].keyframes[0].position",
                              "list of 3 numbers"),
    "position missing": (_set("keyframes.0.position", "-"), "blades[0].keyframes[0].position", "missing"),
    "time missing": (_set("keyframes.0.time", "-"), "blades[0].keyframes[0].time", "missing"),
    "rotation of 4 numbers": (_set("keyframes.1.rotation", [0, 0, 0, 1]), "blades[0].keyframes[1].rotation",
                              "list of 3 numbers"),
    "rotation a number": (_set("keyframes.1.rotation", 0.5), "blades[0].keyframes[1].rotation", "list of 3 numbers"),
    "rotation and rotation_deg": (_set("keyframes.1.rotation_deg", [0, 0, 0]), "blades[0].keyframes[1].rotation_deg",
                                  "not both"),
    "a turn over 180 degrees": (_set("keyframes.2.rotation_deg", [0, 200, 0]), "blades[0].keyframes[2].rotation_deg",
                                "turns the short way"),
    "edge and length": (_set("edge", [[0, 0, 0], [0, 0, -0.01]]), "blades[0].length", "exactly one of edge"),
    "neither edge nor length": (_set("length", "-"), "blades[0].edge", "exactly one of edge"),
    "unknown interpolation": (_set("interpolation", "cubic"), "blades[0].interpolation", "linear, smooth"),
    "name not text": (_set("name", 7), "blades[0].name", "non-empty text"),
    "entry not a mapping": (lambda b: ["scalpel"], "blades[0]", "must be a mapping"),
    "blades not a list": (lambda b: b, "blades", "must be a list"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_a_bad_blade_is_one_line_naming_the_key(case, tmp_path):
    make, field, message = BAD[case]
    path = _write(tmp_path, make(copy.deepcopy(SCALPEL)))
    with pytest.raises(InputError) as info:
        load_scene(path)
    err = info.value
    assert err.field == field and message in err.message, str(err)
    text = str(err)
    assert "\n" not in text and text.startswith(f"{path}: {field}: "), text


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_blade_through_the_cli_exits_2_with_one_line(case, tmp_path, capsys):
    from pipeline.cli import EXIT_INPUT, main

    make, field, message = BAD[case]
    path = _write(tmp_path, make(copy.deepcopy(SCALPEL)))
    out = tmp_path / "out"
    rc = main(["run", str(path), "--out", str(out), "--no-progress"])
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("Warp CUDA warning")]
    assert rc == EXIT_INPUT, err
    assert len(err) == 1, err
    assert err[0].startswith("hexcut: error: ") and "Traceback" not in err[0]
    assert str(path) in err[0] and f"{field}: " in err[0] and message in err[0], err[0]
    assert not out.exists()


def test_a_blade_that_never_meets_the_object_is_named_in_a_warning(tmp_path):
    from pipeline.api import mesh_stage, preprocess_stage

    near = copy.deepcopy(SCALPEL)  # the block spans z -0.5 .. 1.5 cm: the tip goes down to 0.5 cm
    for k in near["keyframes"]:
        k["position"] = [k["position"][0], k["position"][1], k["position"][2] - 0.015]
    far = copy.deepcopy(near)
    far["name"] = "far"
    for k in far["keyframes"]:
        k["position"] = [k["position"][0] + 1.0, k["position"][1], k["position"][2]]  # a metre off along x
    scene = load_scene(_write(tmp_path, [near, far]))
    lines = []
    preprocess_stage(scene, tmp_path / "out", log=lines.append)
    mesh_stage(scene, tmp_path / "out", log=lines.append)
    warnings = [ln for ln in lines if "warning" in ln]
    assert len(warnings) == 1 and "'far' never meets the object" in warnings[0], lines


#: id: (the scene's cutting section, whether it has the scalpel, the key the error names, a piece of its message)
BAD_CUTTING = {
    "too many levels": ({"refine_below_voxel": 4}, True, "cutting.refine_below_voxel", "must be <= 3"),
    "negative levels": ({"refine_below_voxel": -1}, True, "cutting.refine_below_voxel", "must be >= 0"),
    "levels not an integer": ({"refine_below_voxel": 1.5}, True, "cutting.refine_below_voxel", "integer"),
    "levels as text": ({"refine_below_voxel": "one"}, True, "cutting.refine_below_voxel", "integer"),
    "no blades to refine for": ({"refine_below_voxel": 1}, False, "cutting.refine_below_voxel", "no blades"),
    "unknown cutting key": ({"refine_below_voxels": 1}, True, "cutting.refine_below_voxels", "did you mean"),
}


@pytest.mark.parametrize("case", list(BAD_CUTTING), ids=list(BAD_CUTTING))
def test_a_bad_cutting_section_is_one_line_naming_the_key(case, tmp_path):
    section, bladed, field, message = BAD_CUTTING[case]
    data = copy.deepcopy(SCENE)
    data["cutting"] = section
    if bladed:
        data["blades"] = [copy.deepcopy(SCALPEL)]
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    with pytest.raises(InputError) as info:
        load_scene(path)
    err = info.value
    assert err.field == field and message in err.message, str(err)
    assert "\n" not in str(err) and str(err).startswith(f"{path}: {field}: ")


def test_the_scene_loads_the_cutting_section(tmp_path):
    data = copy.deepcopy(SCENE)
    data["cutting"] = {"refine_below_voxel": 2}
    data["blades"] = [copy.deepcopy(SCALPEL)]
    path = tmp_path / "scene.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert load_scene(path).cutting.refine_below_voxel == 2
    assert load_scene(_write(tmp_path, [SCALPEL])).cutting.refine_below_voxel == 0
