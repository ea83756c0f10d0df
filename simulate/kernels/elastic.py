"""Warp kernels of the co-rotational hex FEM, and their launch wrappers.

Element-centric storage (paper Section 5.1): an element holds its 8 node ids, a material id that
selects a reference stiffness in ``K_table`` (M, 8, 8) of 3x3 blocks, and a size factor ``scale``
(stiffness scales with edge length, centre gradients with its inverse). No global matrix exists:
products scatter element contributions to nodes with atomic adds.

Kernels are built once per scalar type (float32 / float64) by :func:`elastic_kernels`; each takes
all data as typed arguments. Twin of the NumPy reference in :mod:`simulate.corotation`.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""



import functools
from types import SimpleNamespace

import warp as wp

from simulate.corotation import POLAR_MAX_ITERATIONS  # the NumPy twin's cap: one number for both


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
        # f_int = R K (R^T x - X), kv = R K R^T v, energy = 1/2 d.K d (per element).
        # d is taken relative to node 0 (K ignores translations) and split as R^T du + (R^T - I) dX, so
        # float32 never subtracts world coordinates: the error scales with the element size, not |X|.
        e = wp.tid()
        Re = R[e]
        Rt = wp.transpose(Re)
        Rt_minus_I = Rt - wp.identity(n=3, dtype=scalar)
        m = material[e]
        s = scale[e]
        n0 = hexes[e, 0]
        X0 = X[n0]
        u0 = u[n0]
        d = mat83()
        w = mat83()
        for a in range(8):
            n = hexes[e, a]
            d[a] = Rt @ (u[n] - u0) + Rt_minus_I @ (X[n] - X0)
            w[a] = Rt @ v[n]
        en = scalar(0.0)
        for a in range(8):
            fa = vec3()
            ga = vec3()
            for b in range(8):
                Kab = K_table[m, a, b]
                fa += Kab @ d[b]
                ga += Kab @ w[b]
            en += wp.dot(d[a], fa)
            n = hexes[e, a]
            wp.atomic_add(f_int, n, s * (Re @ fa))
            wp.atomic_add(kv, n, s * (Re @ ga))
        energy[e] = scalar(0.5) * s * en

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
        # out += R K R^T (mask * p), scattered per element
        e = wp.tid()
        Re = R[e]
        Rt = wp.transpose(Re)
        m = material[e]
        s = scale[e]
        q = mat83()
        for a in range(8):
            n = hexes[e, a]
            q[a] = Rt @ wp.cw_mul(mask[n], p[n])
        for a in range(8):
            acc = vec3()
            for b in range(8):
                acc += K_table[m, a, b] @ q[b]
            wp.atomic_add(out, hexes[e, a], s * (Re @ acc))

    @wp.kernel(module="unique", enable_backward=False)
    def stiffness_diagonal(
        hexes: wp.array2d(dtype=wp.int32),
        material: wp.array(dtype=wp.int32),
        scale: wp.array(dtype=scalar),
        K_table: wp.array3d(dtype=mat33),
        R: wp.array(dtype=mat33),
        diag: wp.array(dtype=vec3),
    ):
        e = wp.tid()
        Re = R[e]
        m = material[e]
        s = scale[e]
        for a in range(8):
            B = Re @ K_table[m, a, a] @ wp.transpose(Re)
            wp.atomic_add(diag, hexes[e, a], s * vec3(B[0, 0], B[1, 1], B[2, 2]))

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
        patterns: wp.array2d(dtype=vec3),
        weights: wp.array(dtype=scalar),
        count: int,
        out: wp.array(dtype=vec3),
    ):
        # out = sum_p weights[p] * patterns[p]: external forces or prescribed targets at time t
        i = wp.tid()
        acc = vec3()
        for p in range(count):
            acc += weights[p] * patterns[p, i]
        out[i] = acc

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
    def residual_of(b: wp.array(dtype=vec3), Ay: wp.array(dtype=vec3), mask: wp.array(dtype=vec3)):
        # Ay <- mask * (b - Ay), in place
        i = wp.tid()
        Ay[i] = wp.cw_mul(mask[i], b[i] - Ay[i])

    @wp.kernel(module="unique", enable_backward=False)
    def axpy_vec3(x: wp.array(dtype=vec3), a: scalar, y: wp.array(dtype=vec3)):
        i = wp.tid()
        y[i] = y[i] + a * x[i]

    return SimpleNamespace(
        scalar=scalar,
        residual_of=residual_of,
        axpy_vec3=axpy_vec3,
        masked_copy=masked_copy,
        constraint_expand=constraint_expand,
        constraint_gather=constraint_gather,
        vec3=vec3,
        mat33=mat33,
        rotations=rotations,
        forces=forces,
        stiffness_apply=stiffness_apply,
        stiffness_diagonal=stiffness_diagonal,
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


def _check_same_device(*arrays: wp.array) -> wp.Device:
    device = arrays[0].device
    for a in arrays[1:]:
        if a.device != device:
            raise ValueError(f"arrays live on different devices: {device} and {a.device}")
    return device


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


def element_forces(X, u, v, hexes, material, scale, K_table, R, f_int, kv, energy) -> None:
    """Zero and fill f_int = sum_e R K (R^T x - X), kv = sum_e R K R^T v and per-element elastic energy."""
    k = elastic_kernels(scale.dtype)
    if K_table.ndim != 3 or K_table.shape[1:] != (8, 8):
        raise ValueError(f"K_table must be (M, 8, 8) of 3x3 blocks, got {K_table.shape}")
    device = _check_same_device(X, u, v, hexes, material, scale, K_table, R, f_int, kv, energy)
    f_int.zero_()
    kv.zero_()
    wp.launch(k.forces, dim=hexes.shape[0], device=device,
              inputs=[X, u, v, hexes, material, scale, K_table, R, f_int, kv, energy])



@functools.cache
def mixed_kernels() -> SimpleNamespace:
    """The warped-stiffness product for float32 vectors and rotations with float64 arithmetic.

    The element product and the scatter run in float64 (K in float64: one 8x8 block table per
    material, it stays in cache), and the result is rounded to float32 once per node. In float32 the
    scatter's partial sums carry each element's rounding, and for smooth (bending) modes the element
    forces cancel to a sum far smaller than its terms: the product's error then grows with the
    stiffness contrast and the mesh, and float32 CG stalls; rounded once at the end, the product is as
    accurate as float32 can hold it."""
    vec3d, mat33d, mat83d = wp.vec3d, wp.mat33d, wp.types.matrix((8, 3), wp.float64)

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
        # out += R K R^T (mask * p), in float64
        e = wp.tid()
        Re = mat33d(R[e])
        Rt = wp.transpose(Re)
        m = material[e]
        s = scale[e]
        q = mat83d()
        for a in range(8):
            n = hexes[e, a]
            q[a] = Rt @ vec3d(wp.cw_mul(mask[n], p[n]))
        for a in range(8):
            acc = vec3d()
            for b in range(8):
                acc += K_table[m, a, b] @ q[b]
            wp.atomic_add(out, hexes[e, a], s * (Re @ acc))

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

    return SimpleNamespace(stiffness_apply=stiffness_apply, finalize=finalize)
