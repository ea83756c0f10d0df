"""Scripted blades: a cutting edge with a keyframed pose over time, and the surface it sweeps (NumPy, SciPy).

A blade is a polyline in its own frame (metres; ``edge[0]`` is the tip) carried by a rigid pose that is
keyframed in time: ``x_world = R(t) x_blade + p(t)``, with ``R`` given at each keyframe as a rotation vector
(axis * angle, radians) and ``p`` the world position of the blade frame's origin. Per time step the cutter
needs the surface the (depth-clipped) edge swept between the previous and the current pose:
:func:`swept_triangles` gives it as triangles, sampled so finely that no two consecutive edge poses differ by
more than a given angle (and, optionally, a given distance), because a turning edge sweeps a curved surface
that flat triangles only follow chord by chord.

Interpolation between keyframes:

* ``linear``: positions on straight lines; rotations on the shortest great arc between neighbouring keyframes
  (``R_k exp(s w_k)``, ``w_k = log(R_k^T R_k+1)``: exactly scipy's ``Slerp``). A blade turning about its own
  origin therefore moves every edge point on an exact circle: put the frame's origin on an arc's centre.
* ``smooth``: positions by a cubic Hermite spline with Catmull-Rom tangents at interior keyframes and zero
  tangents at the first and last (the blade starts and ends at rest); rotations by the same construction on
  the rotation group: ``R_k exp(phi(s))`` with ``phi`` a cubic Hermite from 0 to ``w_k`` whose end slopes are
  the Catmull-Rom angular velocities (``(w_k-1 + w_k) / (t_k+1 - t_k-1)``, zero at the ends), the one at the
  segment's far end mapped through the inverse right Jacobian of SO(3), so that the angular velocity is
  continuous across keyframes. Between two keyframes only, it is a smoothstep-eased slerp.

Either way the pose passes through every keyframe exactly and is held before the first and after the last.
Because each segment turns the short way, the rotation vectors of neighbouring keyframes must differ by less
than pi as written: otherwise the blade would turn the other way round than the numbers say (0 -> 4 rad about
z is a turn of -2.28 rad); a larger turn takes keyframes in between.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

INTERPOLATIONS = ("linear", "smooth")

#: most sample times :func:`swept_times` makes for one interval (a guard against max_step = 1e-12)
MAX_SAMPLES = 200_000
#: relative slack on max_angle and max_step: an even split of a turn into n exact parts rounds either way
SLACK = 1e-12

Vec3 = tuple[float, float, float]


class BladeError(ValueError):
    """A blade that cannot be: ``key`` names the field (``edge[2]``, ``keyframes[1].time``) for the scene loader,
    which reports it as ``blades[i].<key>``."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def _vec3(value, key: str) -> Vec3:
    """Three finite floats, or BladeError naming ``key``."""
    try:
        v = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        raise BladeError(key, f"must be 3 numbers, got {value!r}") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise BladeError(key, f"must be 3 finite numbers, got {value!r}")
    return v


def _finite(value, key: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise BladeError(key, f"must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise BladeError(key, f"must be finite, got {v}")
    return v


@dataclass(frozen=True)
class Keyframe:
    """The blade's pose at one time: ``position`` [m] of its frame's origin, ``rotation`` (axis * angle [rad])
    taking blade-frame vectors to world."""

    time: float
    position: Vec3
    rotation: Vec3 = (0.0, 0.0, 0.0)

    def __post_init__(self):
        object.__setattr__(self, "time", _finite(self.time, "time"))
        object.__setattr__(self, "position", _vec3(self.position, "position"))
        object.__setattr__(self, "rotation", _vec3(self.rotation, "rotation"))


@dataclass(frozen=True)
class Blade:
    """A cutting edge (a polyline of >= 2 points in the blade frame, metres, ``edge[0]`` the tip) moved through
    ``keyframes`` (>= 1, strictly increasing times). ``depth``: only the first ``depth`` metres of the edge,
    along the polyline from the tip, cut (None: all of it). ``start``/``end``: the active interval (default:
    the first and the last keyframe's time); outside the keyframes' span the pose is held."""

    name: str
    edge: tuple[Vec3, ...]
    keyframes: tuple[Keyframe, ...]
    interpolation: str = "linear"
    depth: float | None = None
    start: float | None = None
    end: float | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise BladeError("name", f"must be non-empty text, got {self.name!r}")
        self._check_edge()
        self._check_keyframes()
        if self.interpolation not in INTERPOLATIONS:
            raise BladeError("interpolation", f"must be one of {', '.join(INTERPOLATIONS)}, got "
                             f"{self.interpolation!r}")
        if self.depth is not None:
            depth = _finite(self.depth, "depth")
            if not depth > 0:
                raise BladeError("depth", f"must be > 0, got {depth:g}")
            object.__setattr__(self, "depth", depth)
        self._check_interval()

    def _check_edge(self):
        try:
            points = list(self.edge)
        except TypeError:
            raise BladeError("edge", f"must be a list of [x, y, z] points, got {self.edge!r}") from None
        if len(points) < 2:
            raise BladeError("edge", f"needs at least 2 points (a tip and one more), got {len(points)}")
        edge = tuple(_vec3(p, f"edge[{i}]") for i, p in enumerate(points))
        for i in range(1, len(edge)):
            if edge[i] == edge[i - 1]:
                what = "the edge has zero length: " if len(edge) == 2 else ""
                raise BladeError(f"edge[{i}]", f"{what}repeats edge[{i - 1}], {list(edge[i])} (drop one)")
        object.__setattr__(self, "edge", edge)

    def _check_keyframes(self):
        try:
            frames = tuple(self.keyframes)
        except TypeError:
            raise BladeError("keyframes", f"must be a list of keyframes, got {self.keyframes!r}") from None
        if not frames:
            raise BladeError("keyframes", "needs at least one keyframe {time, position, rotation}")
        for j, k in enumerate(frames):
            if not isinstance(k, Keyframe):
                raise BladeError(f"keyframes[{j}]", f"must be a Keyframe, got {k!r}")
        for j in range(1, len(frames)):
            a, b = frames[j - 1], frames[j]
            if not b.time > a.time:
                raise BladeError(f"keyframes[{j}].time", f"times must increase strictly: {b.time:g} s follows "
                                 f"{a.time:g} s (keyframes[{j - 1}])")
            turn = float(np.linalg.norm(np.subtract(b.rotation, a.rotation)))
            if not turn < math.pi:
                raise BladeError(f"keyframes[{j}].rotation", f"differs from keyframes[{j - 1}]'s by {turn:.4g} rad "
                                 f"({math.degrees(turn):.4g} deg) as written; the blade turns the short way between "
                                 "neighbouring keyframes (under pi): put a keyframe in between")
        object.__setattr__(self, "keyframes", frames)

    def _check_interval(self):
        for key in ("start", "end"):
            if getattr(self, key) is not None:
                object.__setattr__(self, key, _finite(getattr(self, key), key))
        first, last = self.keyframes[0].time, self.keyframes[-1].time
        start = self.start if self.start is not None else first
        end = self.end if self.end is not None else last
        if start < end:
            return
        if self.start is None and self.end is None:
            raise BladeError("keyframes", f"one keyframe (at {first:g} s) spans no time: give start and end (the "
                             "blade's active interval; the pose is held) or a second keyframe")
        if self.end is None:
            raise BladeError("start", f"must be before end (default: the last keyframe's time, {last:g} s), got "
                             f"{start:g}")
        given = "" if self.start is not None else ", default: the first keyframe's time"
        raise BladeError("end", f"must be after start ({start:g} s{given}), got {end:g}")


# ----------------------------------------------------------------------------------------------- geometry


def edge_length(edge) -> float:
    """Length of a polyline [m]."""
    e = np.asarray(edge, dtype=float)
    return float(np.linalg.norm(np.diff(e, axis=0), axis=1).sum())


def active_interval(blade: Blade) -> tuple[float, float]:
    """(start, end) [s]: the blade's own, else the first and the last keyframe's time."""
    start = blade.start if blade.start is not None else blade.keyframes[0].time
    end = blade.end if blade.end is not None else blade.keyframes[-1].time
    return start, end


@functools.lru_cache(maxsize=256)
def clipped_edge(blade: Blade) -> np.ndarray:
    """(K, 3) the edge in the blade frame cut to ``depth`` metres along the polyline from the tip: the points
    closer to the tip, then the point at exactly ``depth`` on the segment that crosses it. Read-only."""
    e = np.asarray(blade.edge, dtype=float)
    if blade.depth is not None:
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(e, axis=0), axis=1))])
        if blade.depth < cum[-1]:
            i = int(np.searchsorted(cum, blade.depth, side="right"))  # cum[i-1] <= depth < cum[i]
            s = (blade.depth - cum[i - 1]) / (cum[i] - cum[i - 1])
            cut = e[i - 1] + s * (e[i] - e[i - 1])
            e = np.vstack([e[:i], cut]) if s > 0 else e[:i]
    e.setflags(write=False)
    return e


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def right_jacobian_inverse(phi) -> np.ndarray:
    """(3, 3) J_r(phi)^-1 of SO(3): maps the body angular velocity of ``R0 exp(phi(t))`` back to ``phi'``
    (the smooth mode needs it to give a segment the angular velocity its end keyframe has). |phi| < pi."""
    phi = np.asarray(phi, dtype=float)
    theta = float(np.linalg.norm(phi))
    k = _skew(phi)
    if theta < 1e-4:  # 1/theta^2 - cot(theta/2) / (2 theta) = 1/12 + theta^2/720 + ...
        c = 1.0 / 12.0 + theta * theta / 720.0
    else:
        c = 1.0 / theta**2 - 1.0 / (2.0 * theta * math.tan(theta / 2.0))
    return np.eye(3) + 0.5 * k + c * (k @ k)


class _Track:
    """A blade's keyframes as arrays, with what each interpolation needs per segment (built once per blade)."""

    def __init__(self, blade: Blade):
        k = blade.keyframes
        self.smooth = blade.interpolation == "smooth"
        self.times = np.array([f.time for f in k])
        self.positions = np.array([f.position for f in k])
        self.rotations = Rotation.from_rotvec(np.array([f.rotation for f in k]))
        self.matrices = self.rotations.as_matrix().reshape(len(k), 3, 3)
        n = len(k)
        if n > 1:
            rel = self.rotations[:-1].inv() * self.rotations[1:]
            self.turns = rel.as_rotvec().reshape(n - 1, 3)  # w_k: body-frame turn from keyframe k to k+1
        else:
            self.turns = np.zeros((0, 3))
        self.tangents = np.zeros((n, 3))  # Catmull-Rom position tangents, zero at the ends
        self.spins = np.zeros((n, 3))  # Catmull-Rom angular velocities (body frame), zero at the ends
        if n > 2:
            span = (self.times[2:] - self.times[:-2])[:, None]
            self.tangents[1:-1] = (self.positions[2:] - self.positions[:-2]) / span
            self.spins[1:-1] = (self.turns[:-1] + self.turns[1:]) / span  # w_k-1 is the same vector in k's frame
        # phi'(t_k+1) on segment k: the angular velocity of keyframe k+1 through J_r(w_k)^-1
        self.end_slopes = np.array([right_jacobian_inverse(w) @ v for w, v in zip(self.turns, self.spins[1:],
                                                                                  strict=True)]).reshape(-1, 3)

    def poses(self, t) -> tuple[Rotation, np.ndarray, np.ndarray]:
        """Rotations, their matrices (M, 3, 3) and positions (M, 3) at the times ``t`` (M,); at a keyframe's
        time (and where its pose is held) exactly that keyframe's matrix and position."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        n = len(self.times)
        if n == 1:
            zero = np.zeros(len(t), dtype=int)
            return self.rotations[zero], self.matrices[zero], self.positions[zero]
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, n - 2)
        dt = self.times[k + 1] - self.times[k]
        s = np.clip((t - self.times[k]) / dt, 0.0, 1.0)
        at_end = t >= self.times[-1]  # exactly the last keyframe, and held after it
        if self.smooth:
            s2, s3 = s * s, s * s * s
            h10, h01, h11 = (s3 - 2 * s2 + s), (3 * s2 - 2 * s3), (s3 - s2)
            # h00 p_k + h01 p_k+1 written as p_k + h01 (p_k+1 - p_k): a coordinate both keyframes share stays exact
            pos = (self.positions[k] + h01[:, None] * (self.positions[k + 1] - self.positions[k])
                   + (h10 * dt)[:, None] * self.tangents[k] + (h11 * dt)[:, None] * self.tangents[k + 1])
            phi = ((h10 * dt)[:, None] * self.spins[k] + h01[:, None] * self.turns[k]
                   + (h11 * dt)[:, None] * self.end_slopes[k])
        else:
            pos = self.positions[k] + s[:, None] * (self.positions[k + 1] - self.positions[k])
            phi = s[:, None] * self.turns[k]
        rot = self.rotations[k] * Rotation.from_rotvec(phi)
        matrices = rot.as_matrix()
        key = np.where(at_end, n - 1, k)
        exact = at_end | (s == 0.0)  # at (or held at) a keyframe: its own pose, not one rounded through a product
        matrices[exact] = self.matrices[key[exact]]
        pos[exact] = self.positions[key[exact]]
        return rot, matrices, pos


@functools.lru_cache(maxsize=256)
def _track(blade: Blade) -> _Track:
    return _Track(blade)


def blade_pose(blade: Blade, t: float) -> tuple[np.ndarray, np.ndarray] | None:
    """(R (3, 3), p (3,)) at time ``t``: ``x_world = R x_blade + p``; None outside the active interval."""
    start, end = active_interval(blade)
    if not start <= t <= end:
        return None
    _, matrices, pos = _track(blade).poses([t])
    return matrices[0], pos[0]


def cutting_edge(blade: Blade, t: float) -> np.ndarray | None:
    """(K, 3) the depth-clipped edge in world coordinates at time ``t``; None outside the active interval."""
    pose = blade_pose(blade, t)
    if pose is None:
        return None
    R, p = pose
    return clipped_edge(blade) @ R.T + p


def _edges_at(blade: Blade, times: np.ndarray) -> np.ndarray:
    """(M, K, 3) the depth-clipped edge in world coordinates at each time."""
    _, matrices, pos = _track(blade).poses(times)
    return np.einsum("mij,kj->mki", matrices, clipped_edge(blade)) + pos[:, None, :]


def swept_times(blade: Blade, t0: float, t1: float, max_angle: float = 0.1,
                max_step: float | None = None) -> np.ndarray:
    """Sample times covering [t0, t1] clipped to the active interval (empty if they do not meet), keyframe
    times included (the linear pose bends there), such that neighbouring samples' poses differ by at most
    ``max_angle`` radians of rotation and, with ``max_step``, no edge point moves more than ``max_step`` metres
    between them. Each keyframe segment starts from an even split sized by its own turn and travel (exact for
    linear motion; for smooth motion at least 8 a whole segment, pro rata), then any pair still over the limits
    is halved until none is."""
    if not max_angle > 0:
        raise ValueError(f"max_angle must be > 0, got {max_angle}")
    if max_step is not None and not max_step > 0:
        raise ValueError(f"max_step must be > 0 or None, got {max_step}")
    if t1 < t0:
        raise ValueError(f"t1 ({t1}) is before t0 ({t0})")
    start, end = active_interval(blade)
    a, b = max(t0, start), min(t1, end)
    if not a < b:
        return np.zeros(0)
    track = _track(blade)
    knots = np.concatenate([[a], track.times[(track.times > a) & (track.times < b)], [b]])
    reach = float(np.linalg.norm(clipped_edge(blade), axis=1).max())  # farthest edge point from the frame origin
    pieces = []
    for lo, hi in zip(knots[:-1], knots[1:], strict=True):
        rot, _, pos = track.poses([lo, hi])
        turn = float((rot[0].inv() * rot[1]).magnitude())
        n = turn / max_angle
        if max_step is not None:
            n = max(n, (float(np.linalg.norm(pos[1] - pos[0])) + reach * turn) / max_step)
        n = max(int(math.ceil(n)), _smooth_minimum(track, lo, hi))
        if n > MAX_SAMPLES:
            raise ValueError(f"blade {blade.name!r}: {t0:g}..{t1:g} s needs over {MAX_SAMPLES} samples at "
                             f"max_angle {max_angle:g}, max_step {max_step}")
        pieces.append(np.linspace(lo, hi, n + 1)[:-1])
    times = np.concatenate(pieces + [[b]])
    e = clipped_edge(blade)
    while True:
        rot, matrices, pos = track.poses(times)
        turns = (rot[:-1].inv() * rot[1:]).magnitude()
        bad = turns > max_angle * (1 + SLACK)
        if max_step is not None:
            moved = np.einsum("mij,kj->mki", matrices, e) + pos[:, None, :]
            bad |= np.linalg.norm(moved[1:] - moved[:-1], axis=2).max(axis=1) > max_step * (1 + SLACK)
        if not bad.any():
            return times
        if len(times) + int(bad.sum()) > MAX_SAMPLES:
            raise ValueError(f"blade {blade.name!r}: {t0:g}..{t1:g} s needs over {MAX_SAMPLES} samples at "
                             f"max_angle {max_angle:g}, max_step {max_step}")
        times = np.sort(np.concatenate([times, 0.5 * (times[:-1][bad] + times[1:][bad])]))


def _smooth_minimum(track: _Track, lo: float, hi: float) -> int:
    """Least even split of [lo, hi] (within one keyframe segment): 1 for linear motion (its even split is exact),
    8 a whole segment for a smooth one, pro rata, so that halving catches any bulge of the cubic."""
    if not track.smooth or len(track.times) < 2 or hi <= track.times[0] or lo >= track.times[-1]:
        return 1
    k = min(int(np.searchsorted(track.times, lo, side="right")) - 1, len(track.times) - 2)
    k = max(k, 0)
    return max(1, int(math.ceil(8.0 * (hi - lo) / (track.times[k + 1] - track.times[k]) - 1e-9)))


#: a triangle whose doubled area is at most this fraction of its longest side squared is dropped as degenerate
DEGENERATE = 1e-12


def swept_triangles(blade: Blade, t0: float, t1: float, max_angle: float = 0.1,
                    max_step: float | None = None) -> np.ndarray:
    """(T, 3, 3) the surface the depth-clipped edge sweeps between ``t0`` and ``t1`` (clipped to the active
    interval; (0, 3, 3) if inactive): between neighbouring sample times (:func:`swept_times`) each edge
    segment sweeps the quad (a_i, a_i+1, b_i+1, b_i), written as two triangles. Zero-area triangles (a tip
    that stays put while the blade turns about it, a blade at rest) are dropped."""
    times = swept_times(blade, t0, t1, max_angle, max_step)
    if len(times) < 2:
        return np.zeros((0, 3, 3))
    edges = _edges_at(blade, times)
    a0, a1 = edges[:-1, :-1], edges[:-1, 1:]  # (M-1, K-1, 3): segment i at the earlier sample
    b0, b1 = edges[1:, :-1], edges[1:, 1:]
    tris = np.concatenate([np.stack([a0, a1, b1], axis=2).reshape(-1, 3, 3),
                           np.stack([a0, b1, b0], axis=2).reshape(-1, 3, 3)])
    return tris[~_degenerate(tris)]


def _degenerate(tris: np.ndarray) -> np.ndarray:
    u, v = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    twice_area = np.linalg.norm(np.cross(u, v), axis=1)
    sides = np.stack([u, v, tris[:, 2] - tris[:, 1]], axis=1)
    longest = np.linalg.norm(sides, axis=2).max(axis=1)
    return twice_area <= DEGENERATE * longest * longest


def triangle_areas(tris: np.ndarray) -> np.ndarray:
    """(T,) areas of (T, 3, 3) triangles."""
    return 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)


def blade_bounds(blade: Blade, max_angle: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) (3,) axis-aligned bounds of everything the depth-clipped edge passes over its whole active
    interval: the edge at samples at most ``max_angle`` apart, widened by the most a chord between two samples
    falls short of the arc an edge point turns on (reach * (1 - cos(turn / 2)), the largest turn between
    samples; nothing for a blade that does not turn). Positions between samples are straight for linear motion;
    for smooth motion there are at least 8 samples a segment, which leaves the cubic's bulge between them
    unbounded only in principle."""
    start, end = active_interval(blade)
    times = swept_times(blade, start, end, max_angle)
    rot, matrices, pos = _track(blade).poses(times)
    e = clipped_edge(blade)
    pts = (np.einsum("mij,kj->mki", matrices, e) + pos[:, None, :]).reshape(-1, 3)
    turn = float((rot[:-1].inv() * rot[1:]).magnitude().max())
    pad = float(np.linalg.norm(e, axis=1).max()) * (1.0 - math.cos(turn / 2.0))
    return pts.min(axis=0) - pad, pts.max(axis=0) + pad


def misses(blade: Blade, lo, hi) -> bool:
    """True when the blade's sweep (:func:`blade_bounds`) does not meet the box ``lo``..``hi`` (e.g. the object's
    bounding box): a blade that never reaches the object, worth a warning at load."""
    blo, bhi = blade_bounds(blade)
    return bool(np.any(bhi < np.asarray(lo, dtype=float)) or np.any(blo > np.asarray(hi, dtype=float)))


def swept_voxels(blade: Blade, shape, origin, spacing, direction, margin: int = 2) -> np.ndarray:
    """(shape) bool: the voxels of a grid (voxel (i, j, k) centred at origin + direction @ ((i, j, k) * spacing))
    within ``margin`` voxels of where the depth-clipped edge passes over the whole active interval, sampled so
    that no edge point moves more than half a voxel between samples. The octree keeps these at level 0, so a
    scripted cut meets only the finest elements; the margin allows for the body's motion under the blade."""
    shape = tuple(int(n) for n in shape)
    spacing = np.asarray(spacing, np.float64)
    direction = np.asarray(direction, np.float64)
    mask = np.zeros(shape, bool)
    start, end = active_interval(blade)
    times = swept_times(blade, start, end, max_step=0.5 * float(spacing.min())) if end > start else np.array([start])
    edges = _edges_at(blade, times)  # (M, K, 3) world points; neighbouring samples under half a voxel apart
    # densify each edge segment to half-voxel steps, then every point marks its voxel and the margin around it
    a, b = edges[:, :-1], edges[:, 1:]
    n = max(1, int(np.ceil(np.linalg.norm(b - a, axis=2).max() / (0.5 * spacing.min()))))
    s = np.linspace(0.0, 1.0, n + 1)[None, None, :, None]
    pts = (a[:, :, None] + s * (b - a)[:, :, None]).reshape(-1, 3)
    index = np.unique(np.rint(((pts - np.asarray(origin, np.float64)) @ direction) / spacing).astype(np.int64), axis=0)
    lo = np.clip(index - margin, 0, np.array(shape) - 1)
    hi = np.clip(index + margin, -1, np.array(shape) - 1)
    inside = np.all(index + margin >= 0, axis=1) & np.all(index - margin < np.array(shape), axis=1)
    for (i0, j0, k0), (i1, j1, k1) in zip(lo[inside], hi[inside], strict=True):
        mask[i0:i1 + 1, j0:j1 + 1, k0:k1 + 1] = True
    return mask
