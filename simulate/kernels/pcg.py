"""Warp kernels of the preconditioned conjugate gradient method, and the solver loop.

The loop takes the operator as ``apply(x, out)`` and the preconditioner as an object with
``apply(r, z)`` (simulate.preconditioner: Jacobi, multigrid); a bare diagonal-inverse array is taken
as Jacobi.

The scalars of the iteration live in a small float64 device array (inner products accumulate in
float64 whatever the field precision), so an iteration launches its kernels without reading anything
back; the host looks at the residual only every ``check_every`` iterations. The iteration counter
is kept on the device too, so the count is exact whatever ``check_every`` is (iterations after
convergence are no-ops). On CUDA, blocks of ``check_every`` iterations replay as a captured graph.

Why not ``warp.optim.linear.cg``: its tiled reductions are made for CUDA and cost ~500x more than
``wp.utils.array_inner`` on the CPU (measured 754 ms vs 1.4 ms per dot at 300k vec3, Warp 1.19),
and CI runs every solve on the CPU.

Note: no ``from __future__ import annotations`` here: Warp resolves kernel annotations from the closure.
"""

import functools
from collections.abc import Callable
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import warp as wp

from simulate.captures import LOADED, captured
from simulate.kernels.precision import add_scaled_single, scaled_to_single
from simulate.spectrum import LOG_HEAD

# slots of the scalar state array; _FLAG: 0 running, 1 breakdown (p.Ap <= 0 or not finite), 2 non-finite residual
_RZ, _PAP, _RZ_NEW, _RR, _ATOL_SQ, _BB, _FLAG = 0, 1, 2, 3, 4, 5, 6
#: mixed precision (solve_reliable): an update that takes more than _STALL_FACTOR times the most iterations an
#: update of the solve took before (and at least _STALL_MIN) has stalled; it is taken where it got to and CG
#: starts its directions anew from the true residual. Chosen on measurements (benchmarks/RESULTS.md): float32
#: steak_cut with the crack-adapted transfer once took 7 iterations for its first update and 150-190 for each
#: of the next (889 in the step); the hard cases' top-skin stiff layer 143 -> 31 iterations, nu 0.499
#: 148 -> 135; (2, 8) cost the MNI152 octree 950 -> 1203, (2, 16) nothing.
_STALL_FACTOR, _STALL_MIN = 2, 16
_STATE_SIZE = 8

#: why a solve stopped; only "converged" is a success
CONVERGED, ITERATION_CAP, BREAKDOWN, NON_FINITE, STAGNATION = (
    "converged", "iteration_cap", "breakdown", "non_finite", "stagnation")
REASONS = (CONVERGED, ITERATION_CAP, BREAKDOWN, NON_FINITE, STAGNATION)


#: solve_reliable: a float32 residual 1e6 times above the last true one (squared: 1e12) is a breakdown (CG's
#: residual norm itself rises 100x and more on a stiff cantilever before it falls)
_GROWTH = 1e12

#: threads per block of the tiled (CUDA) inner product
DOT_BLOCK = 256
_DOT_BLOCK = wp.constant(DOT_BLOCK)  # the same, for kernels


@functools.cache
def pcg_kernels(scalar) -> SimpleNamespace:
    vec3 = wp.types.vector(3, scalar)

    @wp.kernel(module="unique", enable_backward=False)
    def dot_tiled(a: wp.array(dtype=vec3), b: wp.array(dtype=vec3), n: int, partials: wp.array(dtype=wp.float64)):
        # stage 1: one partial sum per block (launch with dim padded to DOT_BLOCK and block_dim=DOT_BLOCK); a
        # block's tile sum has a fixed order, and no atomics: the result is the same bits every run
        i = wp.tid()
        v = wp.float64(0.0)
        if i < n:
            v = wp.float64(wp.dot(a[i], b[i]))
        wp.tile_store(partials, wp.tile_sum(wp.tile(v)), offset=i // _DOT_BLOCK)

    @wp.kernel(module="unique", enable_backward=False)
    def dot_serial(a: wp.array(dtype=vec3), b: wp.array(dtype=vec3), n: int, out: wp.array(dtype=wp.float64),
                   slot: int):
        # CPU: Warp runs CPU threads one after another, so one thread looping is the fast reduction
        acc = wp.float64(0.0)
        for j in range(n):
            acc += wp.float64(wp.dot(a[j], b[j]))
        out[slot] = acc

    @wp.kernel(module="unique", enable_backward=False)
    def precondition(r: wp.array(dtype=vec3), inv_diag: wp.array(dtype=vec3), z: wp.array(dtype=vec3)):
        i = wp.tid()
        z[i] = wp.cw_mul(inv_diag[i], r[i])

    @wp.kernel(module="unique", enable_backward=False)
    def update_x_r(
        state: wp.array(dtype=wp.float64),
        x: wp.array(dtype=vec3),
        r: wp.array(dtype=vec3),
        p: wp.array(dtype=vec3),
        Ap: wp.array(dtype=vec3),
    ):
        i = wp.tid()
        if state[_RR] > state[_ATOL_SQ] and state[_FLAG] == wp.float64(0.0):
            alpha = scalar(state[_RZ] / state[_PAP])
            x[i] = x[i] + alpha * p[i]
            r[i] = r[i] - alpha * Ap[i]

    @wp.kernel(module="unique", enable_backward=False)
    def update_p(state: wp.array(dtype=wp.float64), prev_rr: wp.array(dtype=wp.float64), z: wp.array(dtype=vec3),
                 p: wp.array(dtype=vec3)):
        # also in the iteration that converges (prev_rr: the residual it started from): p stays the next
        # direction of the same CG, which solve_reliable continues after replacing r
        i = wp.tid()
        if prev_rr[0] > state[_ATOL_SQ] and state[_FLAG] == wp.float64(0.0) and state[_RZ] > wp.float64(0.0):
            beta = scalar(state[_RZ_NEW] / state[_RZ])
            p[i] = z[i] + beta * p[i]

    @wp.kernel(module="unique", enable_backward=False)
    def check_curvature(state: wp.array(dtype=wp.float64)):
        # p.Ap <= 0 (or NaN): the operator is not positive definite along p; stop rather than skip
        if state[_RR] > state[_ATOL_SQ] and state[_FLAG] == wp.float64(0.0) and not (state[_PAP] > wp.float64(0.0)):
            state[_FLAG] = wp.float64(1.0)

    @wp.kernel(module="unique", enable_backward=False)
    def count_and_shift(state: wp.array(dtype=wp.float64), prev_rr: wp.array(dtype=wp.float64),
                        counter: wp.array(dtype=wp.int32)):
        if prev_rr[0] > state[_ATOL_SQ] and state[_FLAG] == wp.float64(0.0):
            counter[0] = counter[0] + 1
            rr = state[_RR]
            if not (rr - rr == wp.float64(0.0)):  # inf or NaN
                state[_FLAG] = wp.float64(2.0)
            state[_RZ] = state[_RZ_NEW]
            prev_rr[0] = rr

    @wp.kernel(module="unique", enable_backward=False)
    def axpy(x: wp.array(dtype=vec3), y: wp.array(dtype=vec3), alpha: scalar):
        i = wp.tid()
        y[i] = y[i] + alpha * x[i]

    @wp.kernel(module="unique", enable_backward=False)
    def axpby(x: wp.array(dtype=vec3), y: wp.array(dtype=vec3), alpha: scalar, beta: scalar):
        i = wp.tid()
        y[i] = alpha * x[i] + beta * y[i]

    @wp.kernel(module="unique", enable_backward=False)
    def axpby_logged(x: wp.array(dtype=vec3), y: wp.array(dtype=vec3), log: wp.array(dtype=wp.float64),
                     a_num: int, a_den: int, a_sign: wp.float64, b_num: int, b_den: int):
        # axpby with alpha = a_sign log[a_num] / log[a_den], beta = log[b_num] / log[b_den] read on the device (the
        # same expression as axpby's, so the same bits as the host's ratios passed to it)
        i = wp.tid()
        alpha = scalar(a_sign * (log[a_num] / log[a_den]))
        beta = scalar(log[b_num] / log[b_den])
        y[i] = alpha * x[i] + beta * y[i]

    return SimpleNamespace(scalar=scalar, vec3=vec3, dot_tiled=dot_tiled, dot_serial=dot_serial,
                           axpby_logged=axpby_logged, precondition=precondition, update_x_r=update_x_r,
                           update_p=update_p,
                           check_curvature=check_curvature, count_and_shift=count_and_shift, axpy=axpy,
                           axpby=axpby)


@dataclass(frozen=True)
class PcgResult:
    iterations: int
    relative_residual: float  #: |r| / |b| of the recursively updated residual
    reason: str = CONVERGED  #: one of REASONS
    restarts: int = 0  #: mixed precision: updates after which the search directions started anew (a stall)

    @property
    def converged(self) -> bool:
        return self.reason == CONVERGED


class JacobiPreconditioner:
    """``apply(r, z)``: z = inv_diag * r. The diagonal array is the caller's (it refreshes it per step)."""

    def __init__(self, inv_diag: wp.array):
        self.inv_diag = inv_diag

    def apply(self, r: wp.array, z: wp.array) -> None:
        diagonal_scale(self.inv_diag, r, z)


def as_preconditioner(m):
    """An object with ``apply(r, z)``; an array is taken as the inverse diagonal (Jacobi)."""
    return JacobiPreconditioner(m) if isinstance(m, wp.array) else m


def diagonal_scale(inv_diag: wp.array, r: wp.array, z: wp.array) -> None:
    """z = inv_diag * r componentwise (the Jacobi preconditioner)."""
    if inv_diag.shape != r.shape or r.shape != z.shape or inv_diag.device != r.device or z.device != r.device:
        raise ValueError("diagonal_scale: inv_diag, r and z must match in shape and device")
    k = pcg_kernels(r.dtype._wp_scalar_type_)
    wp.launch(k.precondition, dim=r.shape[0], device=r.device, inputs=[r, inv_diag, z])


def scaled_add(x: wp.array, y: wp.array, alpha: float, beta: float) -> None:
    """y = alpha x + beta y (vec3 arrays of one precision and device)."""
    if x.shape != y.shape or x.dtype != y.dtype or x.device != y.device:
        raise ValueError("scaled_add: x and y must match in shape, dtype and device")
    k = pcg_kernels(x.dtype._wp_scalar_type_)
    wp.launch(k.axpby, dim=x.shape[0], device=x.device, inputs=[x, y, k.scalar(alpha), k.scalar(beta)])


@wp.kernel(module="unique", enable_backward=False)
def _record_products(log: wp.array(dtype=wp.float64), head: int, count: wp.array(dtype=wp.int32)):
    # one thread: the step's products (log[1..3]) appended to the history after the head, and r.z carried on
    c = count[0]
    log[head + 2 * c] = log[1]
    log[head + 2 * c + 1] = log[2]
    log[head + 2 * c + 2] = log[3]
    log[1] = log[3]
    count[0] = c + 1


def record_products(log: wp.array, count: wp.array) -> None:
    """A CG step's inner products, written at fixed places of ``log`` (1: r.z before, 2: p.Ap, 3: r.z after),
    appended to its history at ``LOG_HEAD + 2 count`` (r.z, p.Ap, r.z after), log[1] = log[3], count += 1: the
    step's own launches take the same arguments every step, so one step captured can replay them all (the
    layout is simulate.spectrum's, whose host twin of this records alike)."""
    if log.dtype != wp.float64 or count.dtype != wp.int32 or log.device != count.device:
        raise ValueError("record_products: log must be float64 and count int32, on one device")
    if count.shape != (1,):
        raise ValueError("record_products: count must be one entry")
    wp.launch(_record_products, dim=1, device=log.device, inputs=[log, LOG_HEAD, count])


def scaled_add_logged(x: wp.array, y: wp.array, log: wp.array, alpha: tuple[int, int, float],
                      beta: tuple[int, int]) -> None:
    """y = alpha x + beta y with alpha = sign log[i] / log[j] (``alpha`` = (i, j, sign)) and beta = log[k] / log[l]
    (``beta`` = (k, l)), ``log`` a float64 device array: a CG's step lengths taken where its inner products
    were written, with no trip to the host."""
    if x.shape != y.shape or x.dtype != y.dtype or x.device != y.device or log.device != x.device:
        raise ValueError("scaled_add_logged: x, y and log must match in shape, dtype and device")
    if log.dtype != wp.float64:
        raise ValueError("scaled_add_logged: log must be float64")
    k = pcg_kernels(x.dtype._wp_scalar_type_)
    wp.launch(k.axpby_logged, dim=x.shape[0], device=x.device,
              inputs=[x, y, log, int(alpha[0]), int(alpha[1]), wp.float64(alpha[2]), int(beta[0]), int(beta[1])])


class PCG:
    """Preallocated PCG for ``A x = b`` with A given as ``apply(x, out)`` (out = A x) and a preconditioner
    object with ``apply(r, z)`` (z = M^-1 r, M symmetric positive definite)."""

    def __init__(self, n: int, scalar, device, check_every: int = 1):
        self.k = pcg_kernels(scalar)
        self.n = n
        self.device = device = wp.get_device(device)
        self.check_every = max(1, int(check_every))
        vec3 = self.k.vec3
        self.r = wp.zeros(n, dtype=vec3, device=device)
        self.z = wp.zeros(n, dtype=vec3, device=device)
        self.p = wp.zeros(n, dtype=vec3, device=device)
        self.Ap = wp.zeros(n, dtype=vec3, device=device)
        self.state = wp.zeros(_STATE_SIZE, dtype=wp.float64, device=device)
        self.prev_rr = wp.zeros(1, dtype=wp.float64, device=device)
        self.counter = wp.zeros(1, dtype=wp.int32, device=device)
        self._x_low = wp.zeros(n, dtype=vec3, device=device)  # solve_reliable's correction since its last update
        self._high = None
        self._graphs: dict = {}
        self.capture_failures: list[str] = []  #: why a block of iterations could not be captured as a graph

    def _iterations(self, apply, precond, x, count: int) -> None:
        k, dev, n = self.k, self.device, self.n
        for _ in range(count):
            apply(self.p, self.Ap)
            self._inner(self.p, self.Ap, _PAP)
            wp.launch(k.check_curvature, dim=1, device=dev, inputs=[self.state])
            wp.launch(k.update_x_r, dim=n, device=dev, inputs=[self.state, x, self.r, self.p, self.Ap])
            precond.apply(self.r, self.z)
            self._inner(self.r, self.z, _RZ_NEW)
            self._inner(self.r, self.r, _RR)
            wp.launch(k.update_p, dim=n, device=dev, inputs=[self.state, self.prev_rr, self.z, self.p])
            wp.launch(k.count_and_shift, dim=1, device=dev, inputs=[self.state, self.prev_rr, self.counter])

    def _advance(self, apply, precond, x, count: int, first: bool) -> None:
        """``count`` iterations; on CUDA a full block replays as a captured graph (the arrays are the same every
        solve, and the iterations read their scalars from the device), but the ``first`` block of a solve of a
        kind never launched on the device before, which loads the modules."""
        if not (self.device.is_cuda and count == self.check_every):
            self._iterations(apply, precond, x, count)
            return
        key = (id(apply), id(precond), x.ptr)
        graph = self._graphs.get(key)
        if graph is None:
            # the block's kind for captures.LOADED (a new solver of a kind run before captures its first block too)
            kind = (self.device.alias, "pcg block", self.k.vec3,
                    getattr(apply, "__qualname__", type(apply).__qualname__), type(precond).__qualname__,
                    str(getattr(precond, "dtype", None)))
            if first and kind not in LOADED:
                self._iterations(apply, precond, x, count)
                LOADED.add(kind)
                return
            try:
                graph = self._graphs[key] = captured(self.device,
                                                     lambda: self._iterations(apply, precond, x, count))
            except RuntimeError as e:
                if first:  # a module of the block was not loaded after all: launch it as it is, and load them
                    LOADED.discard(kind)
                    self._iterations(apply, precond, x, count)
                    return
                graph = self._graphs[key] = False  # something in the block cannot be captured: launch it as it is
                self.capture_failures.append(str(e))
        if graph is False:
            self._iterations(apply, precond, x, count)
        else:
            wp.capture_launch(graph)

    def _inner(self, a, b, slot: int) -> None:
        inner_product(a, b, self.state, slot)

    def solve(
        self, apply: Callable[[wp.array, wp.array], None], preconditioner, b: wp.array, x: wp.array,
        tol: float, maxiter: int, x_is_zero: bool = False, stagnation_window: int = 0,
    ) -> PcgResult:
        """Solve A x = b from the guess in ``x`` until |r| <= tol |b| or ``maxiter`` iterations.

        Stops early, without converging, on a breakdown (p.Ap <= 0: the operator is not positive
        definite in this precision), a non-finite residual, or, when ``stagnation_window`` > 0, when the
        residual has not reached a new low (by 1%) in that many iterations. ``x_is_zero`` skips the
        product and sets x to zero."""
        k, dev, n = self.k, self.device, self.n
        precond = as_preconditioner(preconditioner)
        self._inner(b, b, _BB)
        bb = float(self.state.numpy()[_BB])
        if not np.isfinite(bb):
            return PcgResult(0, float("nan"), NON_FINITE)
        if bb == 0.0:
            x.zero_()
            return PcgResult(0, 0.0, CONVERGED)
        atol_sq = (tol * tol) * bb
        # r = b - A x
        self.r.assign(b)
        if x_is_zero:
            x.zero_()
        else:
            apply(x, self.Ap)
            wp.launch(k.axpy, dim=n, device=dev, inputs=[self.Ap, self.r, k.scalar(-1.0)])
        precond.apply(self.r, self.z)
        wp.copy(self.p, self.z)
        self._inner(self.r, self.z, _RZ)
        self._inner(self.r, self.r, _RR)
        self.state[_ATOL_SQ : _ATOL_SQ + 1].fill_(atol_sq)
        self.state[_FLAG : _FLAG + 1].zero_()
        self.prev_rr.assign(self.state[_RR : _RR + 1])
        self.counter.zero_()
        it = 0
        state = self.state.numpy()
        rr, flag = float(state[_RR]), float(state[_FLAG])
        best_rr, best_it = rr, 0
        reason = CONVERGED if rr <= atol_sq else ITERATION_CAP
        while rr > atol_sq and it < maxiter:
            count = min(self.check_every, maxiter - it)
            self._advance(apply, precond, x, count, first=it == 0)
            it += count
            state = self.state.numpy()
            rr, flag = float(state[_RR]), float(state[_FLAG])
            if flag == 2.0 or not np.isfinite(rr):
                reason = NON_FINITE
                break
            if flag == 1.0:
                reason = BREAKDOWN
                break
            if rr <= atol_sq:
                reason = CONVERGED
                break
            if rr < 0.98 * best_rr:  # |r| 1% lower
                best_rr, best_it = rr, it
            elif stagnation_window and it - best_it >= stagnation_window:
                reason = STAGNATION
                break
        residual = float(np.sqrt(max(rr, 0.0) / bb)) if np.isfinite(rr) else float("nan")
        return PcgResult(int(self.counter.numpy()[0]), residual, reason)


    def solve_reliable(
        self, apply: Callable[[wp.array, wp.array], None], preconditioner,
        residual: Callable[[wp.array, wp.array], None], y: wp.array, r_high: wp.array, b_norm: float,
        tol: float, maxiter: int, delta: float = 0.1, stall_updates: int = 4,
    ) -> PcgResult:
        """Mixed precision: this (float32) PCG iterates on ``apply`` for a correction to the float64
        solution ``y`` of the float64 system whose residual ``residual(y, out)`` computes (out = b - A y).

        Reliable updates (Sleijpen & van der Vorst 1996; QUDA's mixed-precision CG): whenever the float32
        recursive residual fell by ``delta`` since the last true one, the correction moves into ``y``, the
        residual is recomputed in float64 and replaces the float32 one, and the iteration goes on with its
        search direction, so it keeps its Krylov progress instead of restarting. Convergence is decided on
        the float64 residual, |b - A y| <= tol * b_norm. An update that stalls (far more iterations than the
        solve's updates took so far: _STALL_FACTOR) is taken where it got to, and the search directions start
        anew from the true residual: the float32 products of smooth corrections cancel to a few digits, the
        replaced residual then differs from the recursive one, and the direction kept can leave CG converging
        linearly (counted in ``restarts``). Stops with STAGNATION when ``stall_updates``
        updates in a row did not halve the true residual (float32 cannot resolve the operator there) or
        an update would raise it (then it is not taken), and with BREAKDOWN on p.Ap <= 0 or a float32
        residual 1e6x above the last true one; ``y`` then holds the best solution reached."""
        dev = self.device
        precond = as_preconditioner(preconditioner)
        if self._high is None or self._high.device != dev:
            self._high = wp.zeros(1, dtype=wp.float64, device=dev)
        x = self._x_low

        def true_residual() -> float:
            residual(y, r_high)
            inner_product(r_high, r_high, self._high, 0)
            return float(np.sqrt(self._high.numpy()[0]))

        r_norm = true_residual()
        if not np.isfinite(r_norm):
            return PcgResult(0, float("nan"), NON_FINITE)
        if r_norm <= tol * b_norm:
            return PcgResult(0, r_norm / b_norm, CONVERGED)
        scale = r_norm  # the float32 system is b - A y scaled to unit size at the start
        scaled_to_single(r_high, 1.0 / scale, self.r)
        x.zero_()
        precond.apply(self.r, self.z)
        wp.copy(self.p, self.z)
        self._inner(self.r, self.z, _RZ)
        self._inner(self.r, self.r, _RR)
        target_sq = (tol * b_norm / scale) ** 2  # the float32 residual below which an update is due anyway
        self.state[_FLAG : _FLAG + 1].zero_()
        self.counter.zero_()
        it, stalls, restarts, reason = 0, 0, 0, ITERATION_CAP
        longest = 0  # the most iterations an update took so far
        true_sq = float(self.state.numpy()[_RR])  # the last true residual, squared, in the scaled units
        while it < maxiter:
            # iterate until the float32 residual fell by delta since the last true one (or reached the target)
            atol_sq = max(delta * delta * true_sq, target_sq)
            self.state[_ATOL_SQ : _ATOL_SQ + 1].fill_(atol_sq)
            self.prev_rr.assign(self.state[_RR : _RR + 1])
            start, stalled = it, False
            limit = max(_STALL_MIN, _STALL_FACTOR * longest) if longest else maxiter
            while it < maxiter:
                count = min(self.check_every, maxiter - it)
                self._advance(apply, precond, x, count, first=it == 0)
                it += count
                state = self.state.numpy()
                if state[_FLAG] != 0.0 or not state[_RR] <= _GROWTH * true_sq or state[_RR] <= atol_sq:
                    break
                if it - start >= limit:
                    stalled = True
                    break
            if not stalled:
                longest = max(longest, it - start)
            state = self.state.numpy()
            flag = float(state[_FLAG])
            if flag != 0.0 or not state[_RR] <= _GROWTH * true_sq:
                # float32 lost the operator's definiteness along the way: drop this correction, keep y
                reason = BREAKDOWN
                break
            # the reliable update: correction into y, float64 residual in place of the float32 one
            add_scaled_single(x, scale, y)
            previous, r_norm = r_norm, true_residual()
            if not r_norm <= previous:
                # the correction made things worse (float32 lost the way): take it back and stop here
                add_scaled_single(x, -scale, y)
                r_norm = true_residual()
                reason = STAGNATION if it < maxiter else ITERATION_CAP
                break
            x.zero_()
            if r_norm <= tol * b_norm:
                reason = CONVERGED
                break
            stalls = stalls + 1 if r_norm > 0.5 * previous else 0
            if stalls >= stall_updates:
                reason = STAGNATION
                break
            scaled_to_single(r_high, 1.0 / scale, self.r)
            precond.apply(self.r, self.z)
            if stalled:  # CG lost its way: start its directions anew from the true residual
                wp.copy(self.p, self.z)
                restarts += 1
            self._inner(self.r, self.z, _RZ)
            self._inner(self.r, self.r, _RR)
            true_sq = float(self.state.numpy()[_RR])
        return PcgResult(int(self.counter.numpy()[0]), r_norm / b_norm, reason, restarts)


@wp.kernel(module="unique", enable_backward=False)
def _sum_partials(partials: wp.array(dtype=wp.float64), count: int, out: wp.array(dtype=wp.float64), slot: int):
    # stage 2, one block: each thread sums a fixed stride of the partials, then one tile sum
    t = wp.tid()
    acc = wp.float64(0.0)
    for k in range(t, count, _DOT_BLOCK):
        acc += partials[k]
    wp.tile_store(out, wp.tile_sum(wp.tile(acc)), offset=slot)


#: per (device, blocks): the partial sums of the tiled inner product (made outside any graph capture first)
_PARTIALS: dict = {}


def inner_product(a: wp.array, b: wp.array, out: wp.array, slot: int = 0) -> None:
    """out[slot] = sum_i a_i . b_i, accumulated in float64 (``out`` is a float64 device array)."""
    if a.shape != b.shape or a.dtype != b.dtype or a.device != b.device:
        raise ValueError("inner_product: a and b must match in shape, dtype and device")
    if out.dtype != wp.float64 or out.device != a.device:
        raise ValueError("inner_product: out must be a float64 array on the same device")
    k = pcg_kernels(a.dtype._wp_scalar_type_)
    n = a.shape[0]
    if a.device.is_cuda:
        blocks = max(-(-n // DOT_BLOCK), 1)
        key = (a.device.ordinal, blocks)
        partials = _PARTIALS.get(key)
        if partials is None:
            partials = _PARTIALS[key] = wp.zeros(blocks, dtype=wp.float64, device=a.device)
        wp.launch(k.dot_tiled, dim=blocks * DOT_BLOCK, block_dim=DOT_BLOCK, device=a.device,
                  inputs=[a, b, n, partials])
        wp.launch(_sum_partials, dim=DOT_BLOCK, block_dim=DOT_BLOCK, device=a.device,
                  inputs=[partials, blocks, out, slot])
    else:
        wp.launch(k.dot_serial, dim=1, device=a.device, inputs=[a, b, n, out, slot])


#: the landed name (a Jacobi-preconditioned PCG is PCG with a JacobiPreconditioner)
JacobiPCG = PCG
