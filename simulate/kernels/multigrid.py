"""Warp kernels of the geometric multigrid V-cycle (block-Jacobi, level rotations, transfers, prolongation
smoothing; its Chebyshev steps are simulate.kernels.smoothing's),
and their launch wrappers, which check shapes, dtypes and devices.

Kernels are built once per scalar type by :func:`multigrid_kernels`. Every kernel writes each output
entry from one thread (no atomics), so a cycle is bit-reproducible run to run.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

import functools
from types import SimpleNamespace

import warp as wp

from simulate.kernels.smoothing import chebyshev_first, chebyshev_next, from_float64, subtract, to_float64

__all__ = ["block_apply", "chebyshev_first", "chebyshev_next", "from_float64", "node_rotations", "rotate",
           "smoothed_update", "subtract", "to_float64", "transfer"]


@functools.cache
def multigrid_kernels(scalar) -> SimpleNamespace:
    vec3 = wp.types.vector(3, scalar)
    mat33 = wp.types.matrix((3, 3), scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def block_apply(blocks: wp.array(dtype=mat33), r: wp.array(dtype=vec3), z: wp.array(dtype=vec3)):
        i = wp.tid()
        z[i] = blocks[i] * r[i]

    @wp.kernel(module="unique", enable_backward=False)
    def rotate(R: wp.array(dtype=mat33), x: wp.array(dtype=vec3), transpose: int, out: wp.array(dtype=vec3)):
        i = wp.tid()
        if transpose != 0:
            out[i] = wp.transpose(R[i]) * x[i]
        else:
            out[i] = R[i] * x[i]

    @wp.kernel(module="unique", enable_backward=False)
    def node_rotations(R_elem: wp.array(dtype=wp.mat33d), rows: wp.array(dtype=wp.int32),
                       elements: wp.array(dtype=wp.int32), out: wp.array(dtype=mat33)):
        # the polar part of the sum of the element rotations around the node (one thread per node: no atomics)
        j = wp.tid()
        S = wp.mat33d()
        for k in range(rows[j], rows[j + 1]):
            S = S + R_elem[elements[k]]
        U = wp.mat33d()
        sigma = wp.vec3d()
        V = wp.mat33d()
        wp.svd3(S, U, sigma, V)
        Q = U * wp.transpose(V)
        if wp.determinant(Q) < wp.float64(0.0):  # a reflection: flip the weakest direction
            F = wp.mat33d(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0)
            Q = U * F * wp.transpose(V)
        if rows[j + 1] == rows[j]:
            Q = wp.identity(n=3, dtype=wp.float64)
        out[j] = mat33(Q)

    @wp.kernel(module="unique", enable_backward=False)
    def transfer(rows: wp.array(dtype=wp.int32), cols: wp.array(dtype=wp.int32), weights: wp.array(dtype=scalar),
                 x: wp.array(dtype=vec3), mask: wp.array(dtype=vec3), use_mask: int, accumulate: int,
                 out: wp.array(dtype=vec3)):
        # out_i (+)= sum_k w_ik m? x_k: prolongation rows (mask after the sum: the fine DoFs) or restriction
        # rows (mask before it, on the fine vector); one thread per output node, a fixed order: no atomics
        i = wp.tid()
        acc = vec3()
        for k in range(rows[i], rows[i + 1]):
            xk = x[cols[k]]
            if use_mask == 2:
                xk = wp.cw_mul(mask[cols[k]], xk)
            acc = acc + weights[k] * xk
        if use_mask == 1:
            acc = wp.cw_mul(mask[i], acc)
        if accumulate != 0:
            acc = acc + out[i]
        out[i] = acc

    @wp.kernel(module="unique", enable_backward=False)
    def smoothed_update(w: wp.array(dtype=vec3), t: wp.array(dtype=vec3), dinv: wp.array(dtype=vec3),
                        omega: scalar, accumulate: int, out: wp.array(dtype=vec3)):
        # out (+)= w - omega D^-1 t: (I - omega D^-1 A) applied to w, with t = A w
        i = wp.tid()
        v = w[i] - omega * wp.cw_mul(dinv[i], t[i])
        if accumulate != 0:
            v = v + out[i]
        out[i] = v

    return SimpleNamespace(vec3=vec3, mat33=mat33, block_apply=block_apply, rotate=rotate,
                           node_rotations=node_rotations, transfer=transfer, smoothed_update=smoothed_update)


def _check(name: str, *arrays: wp.array, n: int | None = None) -> wp.Device:
    device = arrays[0].device
    for a in arrays:
        if a.device != device:
            raise ValueError(f"{name}: arrays on different devices ({a.device} and {device})")
        if n is not None and a.shape[0] != n:
            raise ValueError(f"{name}: expected {n} entries, got {a.shape[0]}")
    return device


def _kernels_of(a: wp.array) -> SimpleNamespace:
    return multigrid_kernels(a.dtype._wp_scalar_type_)


def block_apply(blocks, r, z) -> None:
    """z_i = blocks_i r_i (a block-diagonal operator)."""
    dev = _check("block_apply", blocks, r, z, n=r.shape[0])
    wp.launch(_kernels_of(r).block_apply, dim=r.shape[0], device=dev, inputs=[blocks, r, z])


def rotate(R, x, out, transpose: bool) -> None:
    """out_i = R_i x_i (or R_i^T x_i); out may be x."""
    dev = _check("rotate", R, x, out, n=x.shape[0])
    wp.launch(_kernels_of(x).rotate, dim=x.shape[0], device=dev, inputs=[R, x, int(transpose), out])


def node_rotations(R_elem, rows, elements, out) -> None:
    """out_j = polar(sum of R_elem over elements[rows[j]:rows[j+1]])."""
    if not wp.types.types_equal(R_elem.dtype, wp.mat33d):
        raise ValueError("node_rotations: element rotations must be float64 (the state's)")
    dev = _check("node_rotations", R_elem, rows, elements, out)
    if rows.shape[0] != out.shape[0] + 1:
        raise ValueError("node_rotations: rows needs one entry per node plus one")
    wp.launch(multigrid_kernels(out.dtype._wp_scalar_type_).node_rotations, dim=out.shape[0], device=dev,
              inputs=[R_elem, rows, elements, out])


#: mask use of :func:`transfer`
MASK_NONE, MASK_OUTPUT, MASK_INPUT = 0, 1, 2


def transfer(rows, cols, weights, x, out, mask=None, mask_use: int = MASK_NONE, accumulate: bool = False) -> None:
    """out_i (+)= sum_k weights[k] x[cols[k]] over rows[i]:rows[i+1] (CSR), the DoF mask applied to the
    output (MASK_OUTPUT) or to the input (MASK_INPUT)."""
    dev = _check("transfer", rows, cols, weights, x, out)
    if rows.shape[0] != out.shape[0] + 1:
        raise ValueError("transfer: rows needs one entry per output node plus one")
    if mask_use != MASK_NONE and (mask is None or mask.device != dev):
        raise ValueError("transfer: a mask on the same device is needed")
    m = mask if mask is not None else x
    wp.launch(_kernels_of(x).transfer, dim=out.shape[0], device=dev,
              inputs=[rows, cols, weights, x, m, int(mask_use), int(accumulate), out])


def smoothed_update(w, t, dinv, omega: float, out, accumulate: bool) -> None:
    """out (+)= w - omega dinv t (the damped-Jacobi smoothing of a prolongation, t = A w)."""
    dev = _check("smoothed_update", w, t, dinv, out, n=w.shape[0])
    wp.launch(_kernels_of(w).smoothed_update, dim=w.shape[0], device=dev,
              inputs=[w, t, dinv, omega, int(accumulate), out])
