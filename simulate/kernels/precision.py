"""Warp kernels that move vectors and rotations between float64 and float32, and their wrappers.

Mixed-precision defect correction (simulate.solver) keeps the state and the outer residual in
float64 and solves for corrections in float32: the residual goes down scaled to unit size (so a
float32 solve never under- or overflows whatever the units), the correction comes back scaled up.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

import warp as wp


@wp.kernel(module="unique", enable_backward=False)
def _scaled_to_single(x: wp.array(dtype=wp.vec3d), s: wp.float64, out: wp.array(dtype=wp.vec3f)):
    i = wp.tid()
    out[i] = wp.vec3f(s * x[i])


@wp.kernel(module="unique", enable_backward=False)
def _add_scaled_single(d: wp.array(dtype=wp.vec3f), s: wp.float64, y: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    y[i] = y[i] + s * wp.vec3d(d[i])


@wp.kernel(module="unique", enable_backward=False)
def _rotations_to_single(R: wp.array(dtype=wp.mat33d), out: wp.array(dtype=wp.mat33f)):
    e = wp.tid()
    out[e] = wp.mat33f(R[e])


def _is(a: wp.array, dtype) -> bool:
    return wp.types.types_equal(a.dtype, dtype)


def _check(a: wp.array, b: wp.array, what: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{what}: shapes differ, {a.shape} and {b.shape}")
    if a.device != b.device:
        raise ValueError(f"{what}: arrays live on different devices, {a.device} and {b.device}")


def scaled_to_single(x: wp.array, scale: float, out: wp.array) -> None:
    """out (vec3f) = float32(scale * x) for x in vec3d."""
    _check(x, out, "scaled_to_single")
    if not (_is(x, wp.vec3d) and _is(out, wp.vec3f)):
        raise ValueError("scaled_to_single: x must be vec3d and out vec3f")
    wp.launch(_scaled_to_single, dim=x.shape[0], device=x.device, inputs=[x, wp.float64(scale), out])


def add_scaled_single(d: wp.array, scale: float, y: wp.array) -> None:
    """y (vec3d) += scale * float64(d) for d in vec3f."""
    _check(d, y, "add_scaled_single")
    if not (_is(d, wp.vec3f) and _is(y, wp.vec3d)):
        raise ValueError("add_scaled_single: d must be vec3f and y vec3d")
    wp.launch(_add_scaled_single, dim=d.shape[0], device=d.device, inputs=[d, wp.float64(scale), y])


def rotations_to_single(R: wp.array, out: wp.array) -> None:
    """out (mat33f) = float32(R) for R in mat33d, element by element."""
    _check(R, out, "rotations_to_single")
    if not (_is(R, wp.mat33d) and _is(out, wp.mat33f)):
        raise ValueError("rotations_to_single: R must be mat33d and out mat33f")
    wp.launch(_rotations_to_single, dim=R.shape[0], device=R.device, inputs=[R, out])
