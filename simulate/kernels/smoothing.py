"""Warp kernels of the multigrid cycles' vector steps for vectors of any width (fused Chebyshev steps with a
diagonal or block-diagonal inverse, subtraction, moves to and from float64), and their launch wrappers,
which check shapes, dtypes and devices.

The geometric cycle (simulate.preconditioner) runs them on vec3 node vectors; the algebraic one
(simulate.amg) also on its coarse levels' vector(k) aggregates (k near-null modes: flat scalar arrays in
memory, as warp.sparse's ``bsr_mv`` reads them). Kernels are built once per (scalar type, width) by
:func:`vector_kernels`; each output entry is written by one thread (no atomics), so a cycle is
bit-reproducible run to run.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

import functools
from types import SimpleNamespace

import warp as wp


@functools.cache
def vector_kernels(scalar, width: int) -> SimpleNamespace:
    vec = wp.types.vector(width, scalar)
    mat = wp.types.matrix((width, width), scalar)
    vecd = wp.types.vector(width, wp.float64)

    @wp.func
    def scale_diag(dinv: vec, r: vec) -> vec:
        return wp.cw_mul(dinv, r)

    @wp.func
    def scale_block(dinv: mat, r: vec) -> vec:
        return dinv * r

    def chebyshev_kernels(dtype, scale):
        # one Chebyshev step in one pass over the aggregates, with the diagonal (vec) or block-diagonal (mat) D^-1:
        #   first: r = b - t (t = A x, or nothing when x = 0); d = D^-1 r / theta; x (+)= d
        #   next:  r -= t (t = A d); d = c_d d + c_z D^-1 r; x += d
        @wp.kernel(module="unique", enable_backward=False)
        def first(b: wp.array(dtype=vec), t: wp.array(dtype=vec), x_is_zero: int, dinv: wp.array(dtype=dtype),
                  inv_theta: scalar, r: wp.array(dtype=vec), d: wp.array(dtype=vec), x: wp.array(dtype=vec)):
            i = wp.tid()
            ri = b[i]
            if x_is_zero == 0:
                ri = ri - t[i]
            r[i] = ri
            di = inv_theta * scale(dinv[i], ri)
            d[i] = di
            if x_is_zero != 0:
                x[i] = di
            else:
                x[i] = x[i] + di

        @wp.kernel(module="unique", enable_backward=False)
        def next(t: wp.array(dtype=vec), dinv: wp.array(dtype=dtype), c_d: scalar, c_z: scalar,
                 r: wp.array(dtype=vec), d: wp.array(dtype=vec), x: wp.array(dtype=vec)):
            i = wp.tid()
            ri = r[i] - t[i]
            r[i] = ri
            di = c_d * d[i] + c_z * scale(dinv[i], ri)
            d[i] = di
            x[i] = x[i] + di

        return first, next

    cheb_first_diag, cheb_next_diag = chebyshev_kernels(vec, scale_diag)
    cheb_first_block, cheb_next_block = chebyshev_kernels(mat, scale_block)

    @wp.kernel(module="unique", enable_backward=False)
    def subtract(a: wp.array(dtype=vec), b: wp.array(dtype=vec), out: wp.array(dtype=vec)):
        i = wp.tid()
        out[i] = a[i] - b[i]

    @wp.kernel(module="unique", enable_backward=False)
    def widen(x: wp.array(dtype=vec), out: wp.array(dtype=vecd)):
        i = wp.tid()
        out[i] = vecd(x[i])

    @wp.kernel(module="unique", enable_backward=False)
    def narrow(x: wp.array(dtype=vecd), out: wp.array(dtype=vec)):
        i = wp.tid()
        out[i] = vec(x[i])

    return SimpleNamespace(vec=vec, mat=mat, vecd=vecd, cheb_first_diag=cheb_first_diag, cheb_next_diag=cheb_next_diag,
                           cheb_first_block=cheb_first_block, cheb_next_block=cheb_next_block, subtract=subtract,
                           widen=widen, narrow=narrow)


def _vector_type(a: wp.array, name: str):
    if not wp.types.type_is_vector(a.dtype):
        raise ValueError(f"{name}: expected an array of vectors, got {wp.types.type_repr(a.dtype)}")
    return a.dtype._wp_scalar_type_, a.dtype._length_


def _check(name: str, *arrays: wp.array, n: int | None = None) -> wp.Device:
    """All arrays on one device, of one vector type (the first's), with ``n`` entries where given."""
    device = arrays[0].device
    first = arrays[0].dtype
    for a in arrays:
        if a.device != device:
            raise ValueError(f"{name}: arrays on different devices ({a.device} and {device})")
        if not wp.types.types_equal(a.dtype, first):
            raise ValueError(f"{name}: mixed vector types ({wp.types.type_repr(a.dtype)} and "
                             f"{wp.types.type_repr(first)})")
        if n is not None and a.shape[0] != n:
            raise ValueError(f"{name}: expected {n} entries, got {a.shape[0]}")
    return device


def _kernels_of(a: wp.array, name: str) -> SimpleNamespace:
    return vector_kernels(*_vector_type(a, name))


def _chebyshev_variant(name: str, dinv: wp.array, k: SimpleNamespace, n: int) -> str:
    if dinv.shape[0] != n:
        raise ValueError(f"{name}: the inverse diagonal needs {n} entries, got {dinv.shape[0]}")
    if wp.types.types_equal(dinv.dtype, k.vec):
        return "diag"
    if wp.types.types_equal(dinv.dtype, k.mat):
        return "block"
    raise ValueError(f"{name}: the inverse diagonal must be (N,) {wp.types.type_repr(k.vec)} or (N,) "
                     f"{wp.types.type_repr(k.mat)}, got {wp.types.type_repr(dinv.dtype)}")


def chebyshev_first(b, t, x_is_zero: bool, dinv, inv_theta: float, r, d, x) -> None:
    """r = b - t (t ignored when x_is_zero); d = dinv r / theta; x = d, or x += d."""
    n = b.shape[0]
    dev = _check("chebyshev_first", b, t, r, d, x, n=n)
    k = _kernels_of(b, "chebyshev_first")
    if dinv.device != dev:
        raise ValueError("chebyshev_first: the inverse diagonal is on another device")
    variant = _chebyshev_variant("chebyshev_first", dinv, k, n)
    kernel = k.cheb_first_diag if variant == "diag" else k.cheb_first_block
    wp.launch(kernel, dim=n, device=dev, inputs=[b, t, int(x_is_zero), dinv, inv_theta, r, d, x])


def chebyshev_next(t, dinv, c_d: float, c_z: float, r, d, x) -> None:
    """r -= t; d = c_d d + c_z dinv r; x += d."""
    n = t.shape[0]
    dev = _check("chebyshev_next", t, r, d, x, n=n)
    k = _kernels_of(t, "chebyshev_next")
    if dinv.device != dev:
        raise ValueError("chebyshev_next: the inverse diagonal is on another device")
    variant = _chebyshev_variant("chebyshev_next", dinv, k, n)
    kernel = k.cheb_next_diag if variant == "diag" else k.cheb_next_block
    wp.launch(kernel, dim=n, device=dev, inputs=[t, dinv, c_d, c_z, r, d, x])


def subtract(a, b, out) -> None:
    """out = a - b."""
    dev = _check("subtract", a, b, out, n=a.shape[0])
    wp.launch(_kernels_of(a, "subtract").subtract, dim=a.shape[0], device=dev, inputs=[a, b, out])


def to_float64(x, out) -> None:
    """out (float64 vectors of x's width) = x."""
    k = _kernels_of(x, "to_float64")
    if not wp.types.types_equal(out.dtype, k.vecd) or out.shape != x.shape or out.device != x.device:
        raise ValueError("to_float64: out must be float64 vectors of x's width, shape and device")
    wp.launch(k.widen, dim=x.shape[0], device=x.device, inputs=[x, out])


def from_float64(x, out) -> None:
    """out (its precision) = x (float64 vectors of out's width), rounded."""
    k = _kernels_of(out, "from_float64")
    if not wp.types.types_equal(x.dtype, k.vecd) or out.shape != x.shape or out.device != x.device:
        raise ValueError("from_float64: x must be float64 vectors of out's width, shape and device")
    wp.launch(k.narrow, dim=x.shape[0], device=x.device, inputs=[x, out])
