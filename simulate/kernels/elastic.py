"""Warp kernels of the co-rotational hex FEM, and their launch wrappers.

Element-centric storage (paper Section 5.1): an element holds its 8 node ids, a material id that
selects a reference stiffness in ``K_table`` (M, 8, 8) of 3x3 blocks, and a size factor ``scale``
(stiffness scales with edge length, centre gradients with its inverse). No global matrix exists.

Products are bit-reproducible (issue 13): pass 1 (one thread per element) writes each element's 8
corner contributions into a corner buffer, pass 2 (one thread per node, ``corner_gather``) sums a
node's entries in the fixed order of the mesh's node -> (element, corner) CSR, :class:`NodeIncidence`.
Float atomics summed in whatever order the threads came (on CUDA 44,955 of 46,875 displacement entries
differed between two identical 3-step runs on an H100); the atomic kernels stay, behind
``deterministic=False``, to measure what the gather costs. Hanging-node forces go to their masters the
same way (one thread per master, ``constraint_gather_masters``).

Memory added per mesh, computed from the array sizes (not measured: wp.get_mempool_used_mem_current needs
a CUDA device): the corner buffer, 8
vec3d = 192 B per element, shared by every product of the mesh (the float32 ones use the same memory as
8 vec3f = 96 B), and the CSR, 8 int32 = 32 B per element plus 4 B per node (about 4 B per element on a
voxel grid): about 228 B per element in all. Hanging nodes add ElementData's constraint rows by master:
12 B per (hanging node, master) pair in float64 (8 in float32) and 8 B per master. The atomic path
(``deterministic=False``) makes no corner buffer; the CSR is built either way.

Kernels are built once per scalar type (float32 / float64) by :func:`elastic_kernels`; each takes
all data as typed arguments. Twin of the NumPy reference in :mod:`simulate.corotation`.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

import functools
from types import SimpleNamespace

import numpy as np
import warp as wp

from simulate.corotation import POLAR_MAX_ITERATIONS  # the NumPy twin's cap: one number for both
from simulate.index_ranges import concatenated_ranges, distinct
from simulate.kernels.sparse_rows import spliced_matrix


@functools.cache
def elastic_kernels(scalar) -> SimpleNamespace:
    """Kernels for one precision; ``scalar`` is wp.float32 or wp.float64."""
    vec3 = wp.types.vector(3, scalar)
    mat33 = wp.types.matrix((3, 3), scalar)
    mat83 = wp.types.matrix((8, 3), scalar)

    @wp.func
    def polar_rotation(F: mat33, iterations: int, tol: scalar) -> mat33:
        # Eq. 8 with determinant scaling; inverted or degenerate elements keep the identity.
        R = F
        det = wp.determinant(R)
        if not (det > scalar(0.0)):
            return wp.identity(n=3, dtype=scalar)
        for _k in range(iterations):
            g = wp.pow(wp.abs(wp.determinant(R)), scalar(-1.0 / 3.0))
            R_next = scalar(0.5) * (g * R + wp.transpose(wp.inverse(R)) / g)
            D = R_next - R
            R = R_next
            if wp.ddot(D, D) < tol * tol:
                break
        return R

    @wp.kernel(module="unique", enable_backward=False)
    def rotations(
        X: wp.array(dtype=vec3),
        u: wp.array(dtype=vec3),
        hexes: wp.array2d(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        G_ref: wp.array(dtype=vec3),
        iterations: int,
        tol: scalar,
        R: wp.array(dtype=mat33),
    ):
        # F = I + sum_a u_a (x) G_a (eq. 8 as written): no cancellation of the rest positions in float32
        e = wp.tid()
        H = mat33()
        for a in range(8):
            H += wp.outer(u[hexes[e, a]], G_ref[a])
        R[e] = polar_rotation(wp.identity(n=3, dtype=scalar) + H / scale[e], iterations, tol)

    @wp.func
    def corner_product(K_table: wp.array3d(dtype=mat33), m: int, a: int, q: mat83) -> vec3:
        # row a of the reference stiffness against the element-frame corner values: sum_b K[m, a, b] q_b
        acc = vec3()
        for b in range(8):
            acc += K_table[m, a, b] @ q[b]
        return acc

    @wp.func
    def corner_diagonal(K_table: wp.array3d(dtype=mat33), m: int, a: int, s: scalar, Re: mat33) -> vec3:
        # corner a's share of the diagonal of s R K R^T
        B = Re @ K_table[m, a, a] @ wp.transpose(Re)
        return s * vec3(B[0, 0], B[1, 1], B[2, 2])

    @wp.func
    def pair_block(K_table: wp.array3d(dtype=mat33), m: int, a: int, b: int, s: scalar, Re: mat33) -> mat33:
        # the 3x3 block s R K_ab R^T (corner pair a, b)
        return s * (Re @ K_table[m, a, b] @ wp.transpose(Re))

    @wp.func
    def constrained_block(material: wp.array(dtype=wp.int32), scale: wp.array(dtype=scalar),
                          K_table: wp.array3d(dtype=mat33), R: wp.array(dtype=mat33),
                          term_ptr: wp.array(dtype=wp.int32), term_element: wp.array(dtype=wp.int32),
                          term_corners: wp.array(dtype=wp.int32), term_weight: wp.array(dtype=scalar), j: int) -> mat33:
        # master j's node block of C^T K_R C minus K_R's: sum of w s R K_ab R^T over its terms, in their order
        acc = mat33()
        for t in range(term_ptr[j], term_ptr[j + 1]):
            e = term_element[t]
            ab = term_corners[t]
            acc += term_weight[t] * pair_block(K_table, material[e], ab // 8, ab % 8, scale[e], R[e])
        return acc

    @wp.func
    def relative_displacements(X: wp.array(dtype=vec3), u: wp.array(dtype=vec3), hexes: wp.array2d(dtype=wp.int32),
                               e: int, Rt: mat33) -> mat83:
        # d_a = R^T x_a - X_a relative to node 0 (K ignores translations), split as R^T du + (R^T - I) dX, so
        # float32 never subtracts world coordinates: the error scales with the element size, not |X|
        Rt_minus_I = Rt - wp.identity(n=3, dtype=scalar)
        n0 = hexes[e, 0]
        X0 = X[n0]
        u0 = u[n0]
        d = mat83()
        for a in range(8):
            n = hexes[e, a]
            d[a] = Rt @ (u[n] - u0) + Rt_minus_I @ (X[n] - X0)
        return d

    @wp.func
    def element_frame(p: wp.array(dtype=vec3), hexes: wp.array2d(dtype=wp.int32), e: int, Rt: mat33) -> mat83:
        # q_a = R^T p_a: the element's corner values in its rotated frame
        q = mat83()
        for a in range(8):
            q[a] = Rt @ p[hexes[e, a]]
        return q

    @wp.func
    def masked_frame(p: wp.array(dtype=vec3), mask: wp.array(dtype=vec3), hexes: wp.array2d(dtype=wp.int32), e: int,
                     Rt: mat33) -> mat83:
        # q_a = R^T (mask * p)_a
        q = mat83()
        for a in range(8):
            n = hexes[e, a]
            q[a] = Rt @ wp.cw_mul(mask[n], p[n])
        return q

    @wp.func
    def corner_sum(offsets: wp.array(dtype=wp.int32), corners: wp.array(dtype=wp.int32), parts: wp.array(dtype=vec3),
                   i: int) -> vec3:
        # node i's sum of the element corners incident to it, in the CSR's fixed (element id) order: no atomics
        acc = vec3()
        for k in range(offsets[i], offsets[i + 1]):
            acc += parts[corners[k]]
        return acc

    @wp.kernel(module="unique", enable_backward=False)
    def corner_gather(
        offsets: wp.array(dtype=wp.int32),
        corners: wp.array(dtype=wp.int32),
        parts: wp.array(dtype=vec3),
        out: wp.array(dtype=vec3),
    ):
        # pass 2 of the element products: one thread per node sums its incident corners (parts[8 e + a])
        i = wp.tid()
        out[i] = corner_sum(offsets, corners, parts, i)

    @wp.kernel(module="unique", enable_backward=False)
    def forces(
        X: wp.array(dtype=vec3),
        u: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        f_int: wp.array(dtype=vec3),
        kv: wp.array(dtype=vec3),
        energy: wp.array(dtype=scalar),
    ):
        # f_int = R K (R^T x - X), kv = R K R^T v, energy = 1/2 d.K d (per element); scattered with float atomics
        e = wp.tid()
        Re = R[e]
        Rt = wp.transpose(Re)
        m = material[e]
        s = scale[e]
        d = relative_displacements(X, u, hexes, e, Rt)
        w = element_frame(v, hexes, e, Rt)
        en = scalar(0.0)
        for a in range(8):
            fa = corner_product(K_table, m, a, d)
            en += wp.dot(d[a], fa)
            n = hexes[e, a]
            wp.atomic_add(f_int, n, s * (Re @ fa))
            wp.atomic_add(kv, n, s * (Re @ corner_product(K_table, m, a, w)))
        energy[e] = scalar(0.5) * s * en

    @wp.kernel(module="unique", enable_backward=False)
    def forces_corners(
        X: wp.array(dtype=vec3),
        u: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        velocity: int,
        parts: wp.array(dtype=vec3),
        energy: wp.array(dtype=scalar),
    ):
        # pass 1 of the forces into one corner buffer, so in two launches: velocity 0 writes the corners of
        # f_int = R K (R^T x - X) and energy[e] = 1/2 d.K d; velocity 1 the corners of kv = R K R^T v
        e = wp.tid()
        Re = R[e]
        Rt = wp.transpose(Re)
        m = material[e]
        s = scale[e]
        if velocity == 0:
            d = relative_displacements(X, u, hexes, e, Rt)
            en = scalar(0.0)
            for a in range(8):
                fa = corner_product(K_table, m, a, d)
                en += wp.dot(d[a], fa)
                parts[8 * e + a] = s * (Re @ fa)
            energy[e] = scalar(0.5) * s * en
        else:
            w = element_frame(v, hexes, e, Rt)
            for a in range(8):
                parts[8 * e + a] = s * (Re @ corner_product(K_table, m, a, w))

    @wp.kernel(module="unique", enable_backward=False)
    def stiffness_apply(
        p: wp.array(dtype=vec3),
        mask: wp.array(dtype=vec3),
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        out: wp.array(dtype=vec3),
    ):
        # out += R K R^T (mask * p), scattered per element with float atomics
        e = wp.tid()
        Re = R[e]
        m = material[e]
        s = scale[e]
        q = masked_frame(p, mask, hexes, e, wp.transpose(Re))
        for a in range(8):
            wp.atomic_add(out, hexes[e, a], s * (Re @ corner_product(K_table, m, a, q)))

    @wp.kernel(module="unique", enable_backward=False)
    def stiffness_corners(
        p: wp.array(dtype=vec3),
        mask: wp.array(dtype=vec3),
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        parts: wp.array(dtype=vec3),
    ):
        # pass 1 of R K R^T (mask * p): parts[8 e + a] = element e's contribution to its corner a
        e = wp.tid()
        Re = R[e]
        m = material[e]
        s = scale[e]
        q = masked_frame(p, mask, hexes, e, wp.transpose(Re))
        for a in range(8):
            parts[8 * e + a] = s * (Re @ corner_product(K_table, m, a, q))

    @wp.kernel(module="unique", enable_backward=False)
    def stiffness_diagonal(
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        diag: wp.array(dtype=vec3),
    ):
        # diag += diag(R K R^T), scattered with float atomics
        e = wp.tid()
        Re = R[e]
        m = material[e]
        s = scale[e]
        for a in range(8):
            wp.atomic_add(diag, hexes[e, a], corner_diagonal(K_table, m, a, s, Re))

    @wp.kernel(module="unique", enable_backward=False)
    def diagonal_corners(
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        parts: wp.array(dtype=vec3),
    ):
        # pass 1 of diag(R K R^T)
        e = wp.tid()
        Re = R[e]
        m = material[e]
        s = scale[e]
        for a in range(8):
            parts[8 * e + a] = corner_diagonal(K_table, m, a, s, Re)

    @wp.kernel(module="unique", enable_backward=False)
    def constrained_diagonal_add(
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        master: wp.array(dtype=wp.int32),
        term_ptr: wp.array(dtype=wp.int32),
        term_element: wp.array(dtype=wp.int32),
        term_corners: wp.array(dtype=wp.int32),
        term_weight: wp.array(dtype=scalar),
        diag: wp.array(dtype=vec3),
    ):
        # diag(C^T K_R C) minus diag(K_R) at the masters: the terms w = C_im C_jm of corner pairs (a, b) of
        # elements with a hanging corner, one thread per master in a fixed order (no atomics)
        j = wp.tid()
        B = constrained_block(material, scale, K_table, R, term_ptr, term_element, term_corners, term_weight, j)
        mj = master[j]
        diag[mj] = diag[mj] + vec3(B[0, 0], B[1, 1], B[2, 2])

    @wp.kernel(module="unique", enable_backward=False)
    def block_corners(
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        column: int,
        parts: wp.array(dtype=vec3),
    ):
        # pass 1 of column `column` of the node blocks of K_R: each corner's own block
        e = wp.tid()
        Re = R[e]
        m = material[e]
        s = scale[e]
        for a in range(8):
            B = pair_block(K_table, m, a, a, s, Re)
            parts[8 * e + a] = vec3(B[0, column], B[1, column], B[2, column])

    @wp.kernel(module="unique", enable_backward=False)
    def constrained_block_add(
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        master: wp.array(dtype=wp.int32),
        term_ptr: wp.array(dtype=wp.int32),
        term_element: wp.array(dtype=wp.int32),
        term_corners: wp.array(dtype=wp.int32),
        term_weight: wp.array(dtype=scalar),
        column: int,
        out: wp.array(dtype=vec3),
    ):
        # column `column` of the node blocks of C^T K_R C minus those of K_R, at the masters (the terms of
        # constrained_diagonal_add, whole blocks instead of their diagonals)
        j = wp.tid()
        B = constrained_block(material, scale, K_table, R, term_ptr, term_element, term_corners, term_weight, j)
        mj = master[j]
        out[mj] = out[mj] + vec3(B[0, column], B[1, column], B[2, column])

    @wp.kernel(module="unique", enable_backward=False)
    def block_jacobi_inverse(
        col0: wp.array(dtype=vec3),
        col1: wp.array(dtype=vec3),
        col2: wp.array(dtype=vec3),
        mass: wp.array(dtype=scalar),
        mask: wp.array(dtype=vec3),
        c_mass: scalar,
        c_stiff: scalar,
        inverse: wp.array(dtype=mat33),
    ):
        # the inverse of node i's block of P (c_mass M + c_stiff K) P + (I - P)
        i = wp.tid()
        a, b, c = col0[i], col1[i], col2[i]
        B = c_stiff * mat33(a[0], b[0], c[0], a[1], b[1], c[1], a[2], b[2], c[2])
        f = mask[i]
        for r in range(3):
            B[r, r] = B[r, r] + c_mass * mass[i]
        for r in range(3):
            for q in range(3):
                if f[r] <= scalar(0.0) or f[q] <= scalar(0.0):
                    B[r, q] = scalar(0.0)
            if f[r] <= scalar(0.0) or B[r, r] <= scalar(0.0):
                B[r, r] = scalar(1.0)
        inverse[i] = wp.inverse(B)

    @wp.kernel(module="unique", enable_backward=False)
    def operator_finalize(
        x: wp.array(dtype=vec3),
        y: wp.array(dtype=vec3),
        stiff: wp.array(dtype=vec3),
        mass: wp.array(dtype=scalar),
        mask: wp.array(dtype=vec3),
        c_mass: scalar,
        c_stiff: scalar,
        alpha: scalar,
        beta: scalar,
        z: wp.array(dtype=vec3),
    ):
        # z = alpha * (P A P x + (I - P) x) + beta * y, with stiff = K_R (P x) already scattered
        i = wp.tid()
        free = mask[i]
        xi = x[i]
        Ax = c_mass * mass[i] * wp.cw_mul(free, xi) + c_stiff * stiff[i]
        ones = vec3(scalar(1.0), scalar(1.0), scalar(1.0))
        z[i] = alpha * (wp.cw_mul(free, Ax) + wp.cw_mul(ones - free, xi)) + beta * y[i]

    @wp.kernel(module="unique", enable_backward=False)
    def jacobi_inverse(
        diag: wp.array(dtype=vec3),
        mass: wp.array(dtype=scalar),
        mask: wp.array(dtype=vec3),
        c_mass: scalar,
        c_stiff: scalar,
        inv_diag: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        dg = c_mass * mass[i] * vec3(scalar(1.0), scalar(1.0), scalar(1.0)) + c_stiff * diag[i]
        f = mask[i]
        out = vec3()
        for k in range(3):
            if f[k] > scalar(0.0) and dg[k] > scalar(0.0):
                out[k] = scalar(1.0) / dg[k]
            else:
                out[k] = scalar(1.0)
        inv_diag[i] = out

    @wp.kernel(module="unique", enable_backward=False)
    def diagonal_apply(
        inv_diag: wp.array(dtype=vec3),
        x: wp.array(dtype=vec3),
        y: wp.array(dtype=vec3),
        alpha: scalar,
        beta: scalar,
        z: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        z[i] = alpha * wp.cw_mul(inv_diag[i], x[i]) + beta * y[i]

    @wp.kernel(module="unique", enable_backward=False)
    def combine_patterns(
        nodes: wp.array(dtype=wp.int32),
        values: wp.array2d(dtype=vec3),
        weights: wp.array(dtype=scalar),
        count: int,
        out: wp.array(dtype=vec3),
    ):
        # out[nodes[k]] = sum_p weights[p] * values[p, k]: external forces or prescribed targets at time t on the
        # nodes the patterns load (simulate.boundary.NodalPatterns; the wrapper zeroes the others)
        k = wp.tid()
        acc = vec3()
        for p in range(count):
            acc += weights[p] * values[p, k]
        out[nodes[k]] = acc

    @wp.kernel(module="unique", enable_backward=False)
    def dynamic_rhs(
        f_ext: wp.array(dtype=vec3),
        f_int: wp.array(dtype=vec3),
        kv: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        mass: wp.array(dtype=scalar),
        dt: scalar,
        rayleigh_alpha: scalar,
        rayleigh_beta: scalar,
        b: wp.array(dtype=vec3),
    ):
        # backward Euler in velocity increments: dt (f_ext - f_int - alpha M v - (beta + dt) K_R v)
        i = wp.tid()
        b[i] = dt * (f_ext[i] - f_int[i] - rayleigh_alpha * mass[i] * v[i] - (rayleigh_beta + dt) * kv[i])

    @wp.kernel(module="unique", enable_backward=False)
    def static_rhs(f_ext: wp.array(dtype=vec3), f_int: wp.array(dtype=vec3), b: wp.array(dtype=vec3)):
        i = wp.tid()
        b[i] = f_ext[i] - f_int[i]

    @wp.kernel(module="unique", enable_backward=False)
    def constraint_increment(
        target: wp.array(dtype=vec3),
        u: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        mask: wp.array(dtype=vec3),
        inv_dt: scalar,
        dynamic: int,
        g: wp.array(dtype=vec3),
    ):
        # prescribed increment on constrained DoFs (mask == 0), zero on free ones
        i = wp.tid()
        ones = vec3(scalar(1.0), scalar(1.0), scalar(1.0))
        inc = target[i] - u[i]
        if dynamic != 0:
            inc = inv_dt * inc - v[i]
        g[i] = wp.cw_mul(ones - mask[i], inc)

    @wp.kernel(module="unique", enable_backward=False)
    def lift_rhs(b: wp.array(dtype=vec3), Ag: wp.array(dtype=vec3), mask: wp.array(dtype=vec3)):
        i = wp.tid()
        b[i] = wp.cw_mul(mask[i], b[i] - Ag[i])

    @wp.kernel(module="unique", enable_backward=False)
    def add_lift(y: wp.array(dtype=vec3), g: wp.array(dtype=vec3), mask: wp.array(dtype=vec3),
                 dx: wp.array(dtype=vec3)):
        # dx = P y + g; y keeps only its free part, the warm start of the next solve
        i = wp.tid()
        yi = wp.cw_mul(mask[i], y[i])
        y[i] = yi
        dx[i] = yi + g[i]

    @wp.kernel(module="unique", enable_backward=False)
    def advance_dynamic(
        dv: wp.array(dtype=vec3),
        dt: scalar,
        u: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        du: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        vn = v[i] + dv[i]
        v[i] = vn
        du[i] = dt * vn
        u[i] = u[i] + dt * vn

    @wp.kernel(module="unique", enable_backward=False)
    def advance_static(dx: wp.array(dtype=vec3), u: wp.array(dtype=vec3), du: wp.array(dtype=vec3)):
        i = wp.tid()
        du[i] = du[i] + dx[i]
        u[i] = u[i] + dx[i]

    @wp.kernel(module="unique", enable_backward=False)
    def node_energies(
        mass: wp.array(dtype=scalar),
        v: wp.array(dtype=vec3),
        f_old: wp.array(dtype=vec3),
        f_new: wp.array(dtype=vec3),
        du: wp.array(dtype=vec3),
        kinetic: wp.array(dtype=scalar),
        work: wp.array(dtype=scalar),
    ):
        # kinetic 1/2 m v.v; external work increment by the trapezoid rule
        i = wp.tid()
        kinetic[i] = scalar(0.5) * mass[i] * wp.dot(v[i], v[i])
        work[i] = scalar(0.5) * wp.dot(f_old[i] + f_new[i], du[i])

    @wp.kernel(module="unique", enable_backward=False)
    def reaction_forces(
        f_int: wp.array(dtype=vec3),
        kv: wp.array(dtype=vec3),
        f_ext: wp.array(dtype=vec3),
        v: wp.array(dtype=vec3),
        dv: wp.array(dtype=vec3),
        mass: wp.array(dtype=scalar),
        prescribed: wp.array(dtype=vec3),
        rayleigh_alpha: scalar,
        rayleigh_beta: scalar,
        inv_dt: scalar,
        out: wp.array(dtype=vec3),
    ):
        # what the supports exert on the prescribed DoFs: M dv/dt + alpha M v + beta K_R v + f_int - f_ext
        i = wp.tid()
        m = mass[i]
        r = f_int[i] - f_ext[i] + rayleigh_beta * kv[i] + m * (rayleigh_alpha * v[i] + inv_dt * dv[i])
        out[i] = wp.cw_mul(prescribed[i], r)

    @wp.kernel(module="unique", enable_backward=False)
    def support_work(
        r_old: wp.array(dtype=vec3),
        r_new: wp.array(dtype=vec3),
        du: wp.array(dtype=vec3),
        prescribed: wp.array(dtype=vec3),
        work: wp.array(dtype=scalar),
    ):
        # work of the supports on the prescribed motion du (trapezoid in the reactions)
        i = wp.tid()
        work[i] = scalar(0.5) * wp.dot(wp.cw_mul(prescribed[i], r_old[i] + r_new[i]), du[i])

    @wp.kernel(module="unique", enable_backward=False)
    def masked_copy(x: wp.array(dtype=vec3), mask: wp.array(dtype=vec3), out: wp.array(dtype=vec3)):
        i = wp.tid()
        out[i] = wp.cw_mul(mask[i], x[i])

    @wp.kernel(module="unique", enable_backward=False)
    def constraint_expand(
        x: wp.array(dtype=vec3),
        node: wp.array(dtype=wp.int32),
        row_ptr: wp.array(dtype=wp.int32),
        master: wp.array(dtype=wp.int32),
        weight: wp.array(dtype=scalar),
    ):
        # x[hanging] = sum_k w_k x[master_k]  (u = P u on the hanging rows; masters are independent)
        r = wp.tid()
        acc = vec3()
        for k in range(row_ptr[r], row_ptr[r + 1]):
            acc += weight[k] * x[master[k]]
        x[node[r]] = acc

    @wp.kernel(module="unique", enable_backward=False)
    def constraint_gather(
        f: wp.array(dtype=vec3),
        node: wp.array(dtype=wp.int32),
        row_ptr: wp.array(dtype=wp.int32),
        master: wp.array(dtype=wp.int32),
        weight: wp.array(dtype=scalar),
    ):
        # f <- P^T f: a hanging node's force goes to its masters by the same weights, and it keeps none
        r = wp.tid()
        h = node[r]
        fh = f[h]
        for k in range(row_ptr[r], row_ptr[r + 1]):
            wp.atomic_add(f, master[k], weight[k] * fh)
        f[h] = vec3()

    @wp.kernel(module="unique", enable_backward=False)
    def constraint_gather_masters(
        f: wp.array(dtype=vec3),
        master: wp.array(dtype=wp.int32),
        master_ptr: wp.array(dtype=wp.int32),
        hanging: wp.array(dtype=wp.int32),
        weight: wp.array(dtype=scalar),
    ):
        # the master-side half of f <- P^T f without atomics: one thread per master adds w f[hanging] of its
        # hanging nodes in a fixed (row) order; masters are never hanging, so no thread reads what another writes
        j = wp.tid()
        mj = master[j]
        acc = f[mj]
        for k in range(master_ptr[j], master_ptr[j + 1]):
            acc += weight[k] * f[hanging[k]]
        f[mj] = acc

    @wp.kernel(module="unique", enable_backward=False)
    def constraint_clear(f: wp.array(dtype=vec3), node: wp.array(dtype=wp.int32)):
        # the hanging-side half: a hanging node keeps no force once its masters took it
        f[node[wp.tid()]] = vec3()

    @wp.kernel(module="unique", enable_backward=False)
    def residual_of(b: wp.array(dtype=vec3), Ay: wp.array(dtype=vec3), mask: wp.array(dtype=vec3)):
        # Ay <- mask * (b - Ay), in place
        i = wp.tid()
        Ay[i] = wp.cw_mul(mask[i], b[i] - Ay[i])

    @wp.kernel(module="unique", enable_backward=False)
    def axpy_vec3(x: wp.array(dtype=vec3), a: scalar, y: wp.array(dtype=vec3)):
        i = wp.tid()
        y[i] = y[i] + a * x[i]

    @wp.kernel(module="unique", enable_backward=False)
    def centres(X: wp.array(dtype=vec3), u: wp.array(dtype=vec3), hexes: wp.array2d(dtype=wp.int32),
                out: wp.array(dtype=vec3)):
        # the mean of the displaced corners, corner by corner in the order of simulate.cutting's NumPy twin (the
        # same bits: sums and one division, nothing to fuse)
        e = wp.tid()
        c = X[hexes[e, 0]] + u[hexes[e, 0]]
        for k in range(1, 8):
            c = c + (X[hexes[e, k]] + u[hexes[e, k]])
        out[e] = c / scalar(8.0)

    return SimpleNamespace(
        scalar=scalar,
        residual_of=residual_of,
        axpy_vec3=axpy_vec3,
        centres=centres,
        masked_copy=masked_copy,
        constraint_expand=constraint_expand,
        constraint_gather=constraint_gather,
        constraint_gather_masters=constraint_gather_masters,
        constraint_clear=constraint_clear,
        corner_gather=corner_gather,
        corner_sum=corner_sum,
        corner_product=corner_product,
        forces_corners=forces_corners,
        stiffness_corners=stiffness_corners,
        diagonal_corners=diagonal_corners,
        vec3=vec3,
        mat33=mat33,
        rotations=rotations,
        forces=forces,
        stiffness_apply=stiffness_apply,
        stiffness_diagonal=stiffness_diagonal,
        constrained_diagonal_add=constrained_diagonal_add,
        block_corners=block_corners,
        constrained_block_add=constrained_block_add,
        block_jacobi_inverse=block_jacobi_inverse,
        operator_finalize=operator_finalize,
        jacobi_inverse=jacobi_inverse,
        diagonal_apply=diagonal_apply,
        combine_patterns=combine_patterns,
        dynamic_rhs=dynamic_rhs,
        static_rhs=static_rhs,
        constraint_increment=constraint_increment,
        lift_rhs=lift_rhs,
        add_lift=add_lift,
        advance_dynamic=advance_dynamic,
        advance_static=advance_static,
        node_energies=node_energies,
        reaction_forces=reaction_forces,
        support_work=support_work,
    )


@wp.kernel(module="unique", enable_backward=False)
def _incidence_mismatches(offsets: wp.array(dtype=wp.int32), corners: wp.array(dtype=wp.int32),
                          hexes: wp.array2d(dtype=wp.int32), count: wp.array(dtype=wp.int32)):
    # how many corners of node i's row name another node (an integer count: the order of the adds is no matter)
    i = wp.tid()
    for k in range(offsets[i], offsets[i + 1]):
        if hexes[corners[k] // 8, corners[k] % 8] != i:
            wp.atomic_add(count, 0, 1)


class NodeIncidence:
    """Node -> incident (element, corner) CSR of a hex mesh, and the corner buffer of its two-pass products.

    ``corners[offsets[i]:offsets[i + 1]]`` are the flat corners ``8 e + a`` with ``hexes[e, a] == i``, ascending, so
    in element order. Pass 1 of a product writes element e's contribution to its corner a into ``parts[8 e + a]``
    (one thread per element, no atomics); pass 2 (``corner_gather``) sums each node's entries in this order (one
    thread per node), so every sum, and its rounding, is the same run to run and on every device. On the CPU the
    order is the one the serial atomic scatter had, so the CPU results are unchanged to the bit.

    The buffer is made on first use, once per mesh, in float64 (8 vec3d = 192 B per element); the float32 products
    use the same memory as 8 vec3f. One buffer serves every product of the mesh (the float64 and float32 operators,
    the diagonal, the forces): they run one after another on one stream, each writing all of it before it sums."""

    def __init__(self, hexes: np.ndarray, n_nodes: int, device):
        hexes = np.asarray(hexes)
        if hexes.ndim != 2 or hexes.shape[1] != 8:
            raise ValueError(f"NodeIncidence: hexes must be (E, 8), got {hexes.shape}")
        flat = hexes.reshape(-1).astype(np.int64)
        if flat.size >= 2**31:
            raise ValueError(f"NodeIncidence: {hexes.shape[0]} elements: corner ids 8 e + a overflow int32")
        if flat.size and (flat.min() < 0 or flat.max() >= n_nodes):
            raise ValueError(f"NodeIncidence: node ids must lie in [0, {n_nodes})")
        self.device = wp.get_device(device)
        self.n_elements, self.n_nodes = int(hexes.shape[0]), int(n_nodes)
        offsets = np.zeros(self.n_nodes + 1, np.int64)
        np.cumsum(np.bincount(flat, minlength=self.n_nodes), out=offsets[1:])
        self._set(offsets, np.argsort(flat, kind="stable"))

    def _set(self, offsets: np.ndarray, corners: np.ndarray) -> None:
        self._set_device(wp.array(offsets.astype(np.int32), dtype=wp.int32, device=self.device),
                         wp.array(corners.astype(np.int32), dtype=wp.int32, device=self.device))

    def _set_device(self, offsets: wp.array, corners: wp.array) -> None:
        self.offsets, self.corners = offsets, corners
        self._parts64: wp.array | None = None
        self._parts: dict = {}

    @property
    def offsets_np(self) -> np.ndarray:
        """(N + 1,) int32 the row offsets, read from the device."""
        return self.offsets.numpy()

    @property
    def corners_np(self) -> np.ndarray:
        """(8 E,) int32 the flat corners of each node's row, read from the device."""
        return self.corners.numpy()

    @classmethod
    def after_cut(cls, previous: "NodeIncidence", hexes: np.ndarray, node_parent: np.ndarray,
                  device_hexes: wp.array | None = None) -> "NodeIncidence":
        """The incidence of the cut mesh ``hexes`` (the same elements; clones appended to the nodes, each naming its
        parent in ``node_parent``) from ``previous``, the uncut mesh's: the arrays a fresh one has. The parents' rows
        lose the corners that went to a clone, the clones' rows (appended: the clones have the last ids) take them,
        and every other row is copied on the device (simulate.kernels.sparse_rows). The host reads and sends only
        the parents' and clones' rows, and the offsets; one pass on the device checks that every corner lies in its
        node's row (over ``device_hexes``, the cut hexes on the device where the caller has them: else sent)."""
        hexes = np.asarray(hexes)
        node_parent = np.asarray(node_parent, np.int64)
        n_old, n_new = previous.n_nodes, int(node_parent.size)
        if hexes.shape != (previous.n_elements, 8) or n_new < n_old:
            raise ValueError(f"NodeIncidence.after_cut: hexes {hexes.shape} and {n_new} nodes are no cut of a mesh "
                             f"of {previous.n_elements} elements and {n_old} nodes")
        device = previous.device
        flat = hexes.reshape(-1)
        offsets = previous.offsets.numpy().astype(np.int64)
        parents = distinct(node_parent[n_old:])
        counts = np.diff(offsets)
        at = concatenated_ranges(offsets[parents], counts[parents])  # the entries of the parents' rows
        entries = wp.empty(at.size, dtype=wp.int32, device=device)
        if at.size:  # read from the device: these entries, not the whole array
            wp.copy(entries, previous.corners[wp.array(at.astype(np.int32), dtype=wp.int32, device=device)])
        corner = entries.numpy().astype(np.int64)
        row = np.repeat(parents, counts[parents])
        left = flat[corner] != row
        moved, moved_from, kept, kept_row = corner[left], row[left], corner[~left], row[~left]
        to = flat[moved].astype(np.int64)  # the clone each moved corner now names
        if to.size and (to.min() < n_old or np.any(node_parent[to] != moved_from)):
            raise ValueError("NodeIncidence.after_cut: a corner moved to a node that is not its node's clone")
        # the rows made anew: each parent's kept corners (in their order), then each clone's, by corner
        lengths = np.concatenate([np.bincount(np.searchsorted(parents, kept_row), minlength=parents.size),
                                  np.bincount(to - n_old, minlength=n_new - n_old)])
        fresh_offsets = np.zeros(lengths.size + 1, np.int64)
        np.cumsum(lengths, out=fresh_offsets[1:])
        fresh = (fresh_offsets, np.concatenate([kept, moved[np.lexsort((moved, to))]]).astype(np.int32))
        new_offsets, new_corners = spliced_matrix((previous.offsets, previous.corners), n_new,
                                                  np.concatenate([parents, np.arange(n_old, n_new)]), fresh)
        # every corner in its node's row: a node changed elsewhere than at a parent would not be
        if device_hexes is None:
            device_hexes = wp.array(np.ascontiguousarray(hexes, np.int32), dtype=wp.int32, device=device)
        if device_hexes.shape != hexes.shape or device_hexes.device != device:
            raise ValueError(f"NodeIncidence.after_cut: device hexes {device_hexes.shape} on {device_hexes.device}, "
                             f"for {hexes.shape} on {device}")
        wrong = wp.zeros(1, dtype=wp.int32, device=device)
        wp.launch(_incidence_mismatches, dim=n_new, device=device, inputs=[new_offsets, new_corners, device_hexes,
                                                                            wrong])
        if int(wrong.numpy()[0]) or new_corners.shape[0] != flat.size:
            raise ValueError("NodeIncidence.after_cut: the cut mesh changes corners the parent map does not explain")
        out = cls.__new__(cls)
        out.device, out.n_elements, out.n_nodes = device, previous.n_elements, n_new
        out._set_device(new_offsets, new_corners)
        return out

    def parts(self, scalar) -> wp.array:
        """The (8 E,) corner buffer as vec3 of ``scalar`` (wp.float32 or wp.float64)."""
        view = self._parts.get(scalar)
        if view is None:
            if self._parts64 is None:
                self._parts64 = wp.empty(8 * self.n_elements, dtype=wp.vec3d, device=self.device)
            if scalar == wp.float64 or self.n_elements == 0:
                view = self._parts64 if scalar == wp.float64 else wp.empty(0, dtype=wp.vec3f, device=self.device)
            else:
                view = wp.array(ptr=self._parts64.ptr, dtype=wp.vec3f, shape=(8 * self.n_elements,),
                                device=self.device, copy=False)
                view._ref = self._parts64  # the view does not own the memory: keep its owner alive
            self._parts[scalar] = view
        return view

    @property
    def nbytes(self) -> int:
        """Device bytes: the CSR (4 per corner, 4 per node + 4) and the corner buffer once made (192 per element)."""
        parts = 0 if self._parts64 is None else self._parts64.capacity
        return self.offsets.capacity + self.corners.capacity + parts

    def gather(self, parts: wp.array, out: wp.array) -> None:
        """Pass 2: out[i] = sum of the corner entries of node i, in element order (parts and out of one precision)."""
        k = elastic_kernels(parts.dtype._wp_scalar_type_)
        wp.launch(k.corner_gather, dim=self.n_nodes, device=self.device,
                  inputs=[self.offsets, self.corners, parts, out])


def _check_same_device(*arrays: wp.array) -> wp.Device:
    device = arrays[0].device
    for a in arrays[1:]:
        if a.device != device:
            raise ValueError(f"arrays live on different devices: {device} and {a.device}")
    return device


def combine_patterns(nodes, values, weights, out) -> None:
    """out = sum_p weights[p] * pattern p, pattern p being ``values[p]`` (P, K) at ``nodes`` (K,) and zero
    elsewhere (simulate.boundary.NodalPatterns on the device)."""
    k = elastic_kernels(weights.dtype)
    if values.ndim != 2 or values.shape[1] != nodes.shape[0]:
        raise ValueError(f"values must be (P, K) for K = {nodes.shape[0]} nodes, got {values.shape}")
    if weights.shape[0] < values.shape[0]:
        raise ValueError(f"{weights.shape[0]} weights for {values.shape[0]} patterns")
    device = _check_same_device(nodes, values, weights, out)
    if nodes.shape[0] < out.shape[0] or not values.shape[0]:  # nodes no pattern loads (all: gravity's)
        out.zero_()
    if values.shape[0] and nodes.shape[0]:
        wp.launch(k.combine_patterns, dim=nodes.shape[0], device=device,
                  inputs=[nodes, values, weights, values.shape[0], out])


def element_centres(X, u, hexes, out) -> None:
    """out[e] = the mean of element e's corners at X + u (simulate.cutting.element_centres' twin, bit for bit)."""
    if hexes.ndim != 2 or hexes.shape[1] != 8:
        raise ValueError(f"hexes must be (E, 8), got {hexes.shape}")
    if out.shape[0] != hexes.shape[0] or X.shape[0] != u.shape[0]:
        raise ValueError(f"out ({out.shape[0]}) one entry per element ({hexes.shape[0]}), X and u per node")
    if not (wp.types.types_equal(X.dtype, u.dtype) and wp.types.types_equal(X.dtype, out.dtype)):
        raise ValueError(f"X, u and out of one vector type, got {X.dtype}, {u.dtype}, {out.dtype}")
    device = _check_same_device(X, u, hexes, out)
    wp.launch(elastic_kernels(X.dtype._wp_scalar_type_).centres, dim=hexes.shape[0], device=device,
              inputs=[X, u, hexes, out])


def element_rotations(X, u, hexes, scale, G_ref, R, tol: float, iterations: int = POLAR_MAX_ITERATIONS) -> None:
    """R[e] = polar(F_e), F_e the centre deformation gradient of element e (paper eq. 8)."""
    k = elastic_kernels(scale.dtype)
    if hexes.ndim != 2 or hexes.shape[1] != 8:
        raise ValueError(f"hexes must be (E, 8), got {hexes.shape}")
    if R.shape[0] != hexes.shape[0] or scale.shape[0] != hexes.shape[0]:
        raise ValueError("R, scale and hexes must have one entry per element")
    device = _check_same_device(X, u, hexes, scale, G_ref, R)
    wp.launch(k.rotations, dim=hexes.shape[0], device=device,
              inputs=[X, u, hexes, scale, G_ref, int(iterations), k.scalar(tol), R])


def element_forces(X, u, v, hexes, material, scale, K_table, R, f_int, kv, energy,
                   incidence: NodeIncidence | None = None, deterministic: bool = True) -> None:
    """Fill f_int = sum_e R K (R^T x - X), kv = sum_e R K R^T v and per-element elastic energy.

    ``deterministic``: each node sums its elements' corners in the fixed order of ``incidence`` (the
    :class:`NodeIncidence` of these hexes; None builds one here, a host round trip meant for one-off calls), so
    the result is bit-reproducible; False scatters with float atomics (on CUDA their order, so the last bits,
    vary run to run)."""
    k = elastic_kernels(scale.dtype)
    if hexes.ndim != 2 or hexes.shape[1] != 8:
        raise ValueError(f"hexes must be (E, 8), got {hexes.shape}")
    if K_table.ndim != 3 or K_table.shape[1:] != (8, 8):
        raise ValueError(f"K_table must be (M, 8, 8) of 3x3 blocks, got {K_table.shape}")
    n_e, n = hexes.shape[0], f_int.shape[0]
    if R.shape[0] != n_e or energy.shape[0] != n_e or kv.shape[0] != n:
        raise ValueError("R and energy need one entry per element, f_int and kv one per node")
    device = _check_same_device(X, u, v, hexes, material, scale, K_table, R, f_int, kv, energy)
    if not deterministic:
        f_int.zero_()
        kv.zero_()
        wp.launch(k.forces, dim=n_e, device=device,
                  inputs=[X, u, v, hexes, material, scale, K_table, R, f_int, kv, energy])
        return
    if incidence is None:
        incidence = NodeIncidence(hexes.numpy(), n, device)
    if incidence.device != device or incidence.n_elements != n_e or incidence.n_nodes != n:
        raise ValueError("element_forces: the incidence is of another mesh or device")
    parts = incidence.parts(k.scalar)
    for velocity, out in ((0, f_int), (1, kv)):
        wp.launch(k.forces_corners, dim=n_e, device=device,
                  inputs=[X, u, v, hexes, material, scale, K_table, R, velocity, parts, energy])
        incidence.gather(parts, out)


@functools.cache
def mixed_kernels() -> SimpleNamespace:
    """The warped-stiffness product for float32 vectors and rotations with float64 arithmetic.

    The element product and the node sums run in float64 (K in float64: one 8x8 block table per
    material, it stays in cache), and the result is rounded to float32 once per node. In float32 the
    partial sums carry each element's rounding, and for smooth (bending) modes the element
    forces cancel to a sum far smaller than its terms: the product's error then grows with the
    stiffness contrast and the mesh, and float32 CG stalls; rounded once at the end, the product is as
    accurate as float32 can hold it. Pass 1 writes float64 corners; pass 2 is the float64 ``corner_gather``."""
    vec3d, mat33d, mat83d = wp.vec3d, wp.mat33d, wp.types.matrix((8, 3), wp.float64)
    corner_product = elastic_kernels(wp.float64).corner_product

    @wp.func
    def masked_frame(p: wp.array(dtype=wp.vec3f), mask: wp.array(dtype=wp.vec3f), hexes: wp.array2d(dtype=wp.int32),
                     e: int, Rt: mat33d) -> mat83d:
        # q_a = R^T (mask * p)_a in float64
        q = mat83d()
        for a in range(8):
            n = hexes[e, a]
            q[a] = Rt @ vec3d(wp.cw_mul(mask[n], p[n]))
        return q

    @wp.kernel(module="unique", enable_backward=False)
    def stiffness_apply(
        p: wp.array(dtype=wp.vec3f),
        mask: wp.array(dtype=wp.vec3f),
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=wp.float64),
        K_table: wp.array3d(dtype=mat33d),
        R: wp.array(dtype=wp.mat33f),
        out: wp.array(dtype=vec3d),
    ):
        # out += R K R^T (mask * p), in float64, scattered with float atomics
        e = wp.tid()
        Re = mat33d(R[e])
        m = material[e]
        s = scale[e]
        q = masked_frame(p, mask, hexes, e, wp.transpose(Re))
        for a in range(8):
            wp.atomic_add(out, hexes[e, a], s * (Re @ corner_product(K_table, m, a, q)))

    @wp.kernel(module="unique", enable_backward=False)
    def stiffness_corners(
        p: wp.array(dtype=wp.vec3f),
        mask: wp.array(dtype=wp.vec3f),
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=wp.float64),
        K_table: wp.array3d(dtype=mat33d),
        R: wp.array(dtype=wp.mat33f),
        parts: wp.array(dtype=vec3d),
    ):
        # pass 1 of R K R^T (mask * p) in float64: parts[8 e + a] = element e's contribution to its corner a
        e = wp.tid()
        Re = mat33d(R[e])
        m = material[e]
        s = scale[e]
        q = masked_frame(p, mask, hexes, e, wp.transpose(Re))
        for a in range(8):
            parts[8 * e + a] = s * (Re @ corner_product(K_table, m, a, q))

    @wp.kernel(module="unique", enable_backward=False)
    def finalize(
        x: wp.array(dtype=wp.vec3f),
        stiff: wp.array(dtype=vec3d),
        mass: wp.array(dtype=wp.float64),
        mask: wp.array(dtype=wp.vec3f),
        c_mass: wp.float64,
        c_stiff: wp.float64,
        z: wp.array(dtype=wp.vec3f),
    ):
        # z = P A P x + (I - P) x with stiff = K_R (P x) scattered in float64; one rounding to float32
        i = wp.tid()
        free = vec3d(mask[i])
        xi = vec3d(x[i])
        Ax = c_mass * mass[i] * wp.cw_mul(free, xi) + c_stiff * stiff[i]
        ones = vec3d(wp.float64(1.0), wp.float64(1.0), wp.float64(1.0))
        z[i] = wp.vec3f(wp.cw_mul(free, Ax) + wp.cw_mul(ones - free, xi))

    return SimpleNamespace(stiffness_apply=stiffness_apply, stiffness_corners=stiffness_corners, finalize=finalize)
