"""Material-aware Element-Free Galerkin pieces (paper Section 4.1): the cubic-spline kernel (eq. 4),
the material parameter m and distance (eq. 5), bounded Dijkstra over the overlap's node graph (numba),
and moving-least-squares shape functions with a linear basis and their gradients.

**Material parameter (our choice).** ``m = min((E_max / E)^(1/4), M_CAP)``: a compliance weight,
1 in the stiffest material of the overlap and larger in softer ones. A path through soft material is
longer, so a kernel reaches further through stiff material than through soft: stiff material moves
together (as a rigid-ish block should), soft material follows its nearer sampling points. The 1/4
power and the cap keep supports bounded at high contrast (a soft node's kernel would otherwise span
the whole stiff side); the Galerkin stiffness, not m, carries the actual material law.

Distances: the graph joins every pair of vertices of each overlap hexahedron with weight
``m_e * |x_a - x_b|`` (eq. 5 with both ends in element e; the lighter of two elements' edges wins),
so within one element the distance is m_e times Euclidean. A point x inside element e is at
``d(I, x) = min_v (D(I, v) + m_e |x - x_v|)`` over e's vertices v.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit

M_CAP = 2.5
M_POWER = 0.25


# --------------------------------------------------------------------------------- kernel (eq. 4)
def cubic_spline(r: np.ndarray) -> np.ndarray:
    """Eq. 4 on normalised distance r >= 0 (support r <= 1)."""
    r = np.asarray(r, dtype=np.float64)
    w = np.zeros_like(r)
    a = r <= 0.5
    b = (r > 0.5) & (r <= 1.0)
    w[a] = 2.0 / 3.0 - 4.0 * r[a] ** 2 + 4.0 * r[a] ** 3
    w[b] = 4.0 / 3.0 - 4.0 * r[b] + 4.0 * r[b] ** 2 - 4.0 / 3.0 * r[b] ** 3
    return w


def cubic_spline_derivative(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    dw = np.zeros_like(r)
    a = r <= 0.5
    b = (r > 0.5) & (r <= 1.0)
    dw[a] = -8.0 * r[a] + 12.0 * r[a] ** 2
    dw[b] = -4.0 + 8.0 * r[b] - 4.0 * r[b] ** 2
    return dw


def material_parameter(E: np.ndarray) -> np.ndarray:
    """m per material from Young's moduli (1 for the stiffest, larger for softer, capped)."""
    E = np.asarray(E, dtype=np.float64)
    return np.minimum((E.max() / E) ** M_POWER, M_CAP)


# ----------------------------------------------------------------------------- graph and Dijkstra
_PAIRS = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)], dtype=np.int64)


def element_graph(hexes: np.ndarray, nodes: np.ndarray, m_elem: np.ndarray):
    """CSR (indptr, indices, weights) over local node ids: all 28 vertex pairs of each element."""
    a = hexes[:, _PAIRS[:, 0]].ravel()
    b = hexes[:, _PAIRS[:, 1]].ravel()
    w = (np.linalg.norm(nodes[a] - nodes[b], axis=1) * np.repeat(m_elem, len(_PAIRS)))
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    ww = np.concatenate([w, w])
    # keep the lightest of duplicate edges (an edge shared by elements of two materials)
    order = np.lexsort((ww, dst, src))
    src, dst, ww = src[order], dst[order], ww[order]
    first = np.ones(src.size, bool)
    first[1:] = (src[1:] != src[:-1]) | (dst[1:] != dst[:-1])
    src, dst, ww = src[first], dst[first], ww[first]
    n = len(nodes)
    indptr = np.zeros(n + 1, np.int64)
    np.add.at(indptr, src + 1, 1)
    return np.cumsum(indptr), dst.astype(np.int64), ww


@njit(cache=True)
def _grow(a, size):  # pragma: no cover - compiled
    out = np.empty(max(2 * a.shape[0], size), a.dtype)
    out[: a.shape[0]] = a
    return out


@njit(cache=True)
def _grow2(a, size):  # pragma: no cover - compiled
    out = np.empty((max(2 * a.shape[0], size), a.shape[1]), a.dtype)
    out[: a.shape[0]] = a
    return out


@njit(cache=True, inline="always")
def _sift_up(heap_d, heap_n, pos, j):  # pragma: no cover - compiled
    d, v = heap_d[j], heap_n[j]
    while j > 0:
        parent = (j - 1) // 2
        if heap_d[parent] <= d:
            break
        heap_d[j], heap_n[j] = heap_d[parent], heap_n[parent]
        pos[heap_n[j]] = j
        j = parent
    heap_d[j], heap_n[j] = d, v
    pos[v] = j


@njit(cache=True, nogil=True)
def bounded_dijkstra(indptr, indices, weights, sources, radius):  # pragma: no cover - compiled
    """For each source s: every node within graph distance radius[s], as (source, node, distance) triples.

    An indexed binary heap (decrease-key): each node is in it at most once, so it never holds more
    than the ball being searched (a lazy heap pushed each node once per improving neighbour, up to 26
    times on the hexahedral graph)."""
    n = indptr.size - 1
    dist = np.full(n, np.inf)
    pos = np.full(n, -1, np.int64)  # heap slot, -1 not queued, -2 settled
    touched = np.empty(n, np.int64)
    heap_d = np.empty(1024)
    heap_n = np.empty(1024, np.int64)
    cap = 1 << 16
    out_s = np.empty(cap, np.int64)
    out_n = np.empty(cap, np.int64)
    out_d = np.empty(cap)
    count = 0
    for si in range(sources.size):
        s = sources[si]
        rad = radius[si]
        n_touched = 1
        touched[0] = s
        dist[s] = 0.0
        size = 1
        heap_d[0] = 0.0
        heap_n[0] = s
        pos[s] = 0
        while size > 0:
            d = heap_d[0]
            u = heap_n[0]
            pos[u] = -2
            size -= 1
            if size > 0:  # move the last entry to the root and sift it down
                ld, ln = heap_d[size], heap_n[size]
                i = 0
                while True:
                    c = 2 * i + 1
                    if c >= size:
                        break
                    if c + 1 < size and heap_d[c + 1] < heap_d[c]:
                        c += 1
                    if heap_d[c] >= ld:
                        break
                    heap_d[i], heap_n[i] = heap_d[c], heap_n[c]
                    pos[heap_n[i]] = i
                    i = c
                heap_d[i], heap_n[i] = ld, ln
                pos[ln] = i
            if count >= out_s.size:
                out_s, out_n, out_d = _grow(out_s, count + 1), _grow(out_n, count + 1), _grow(out_d, count + 1)
            out_s[count], out_n[count], out_d[count] = si, u, d
            count += 1
            for k in range(indptr[u], indptr[u + 1]):
                v = indices[k]
                nd = d + weights[k]
                if nd < dist[v] and nd <= rad:
                    if dist[v] == np.inf:
                        touched[n_touched] = v
                        n_touched += 1
                    dist[v] = nd
                    j = pos[v]
                    if j < 0:  # not queued (a settled node is never improved: weights are >= 0)
                        if size >= heap_d.size:
                            heap_d, heap_n = _grow(heap_d, size + 1), _grow(heap_n, size + 1)
                        j = size
                        size += 1
                    heap_d[j], heap_n[j] = nd, v
                    _sift_up(heap_d, heap_n, pos, j)
        for t in range(n_touched):
            dist[touched[t]] = np.inf
            pos[touched[t]] = -1
    return out_s[:count].copy(), out_n[:count].copy(), out_d[:count].copy()


def _threads() -> int:
    return max(1, min(8, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1))


def _in_chunks(fn, n: int, min_chunk: int = 2048):
    """Run fn(lo, hi) over [0, n) in one chunk per core, on threads (the compiled kernels release the
    GIL); returns the results in order."""
    k = max(1, min(_threads(), n // min_chunk))
    bounds = np.linspace(0, n, k + 1).astype(np.int64)
    if k == 1:
        return [fn(0, n)]
    with ThreadPoolExecutor(k) as pool:
        return list(pool.map(fn, bounds[:-1], bounds[1:]))


def node_distances(indptr, indices, weights, radius: np.ndarray, min_chunk: int = 2048):
    """Material distances between all node pairs closer than the source's radius: (src, dst, d) arrays."""
    radius = np.asarray(radius, dtype=np.float64)

    def chunk(lo, hi):
        s, t, d = bounded_dijkstra(indptr, indices, weights, np.arange(lo, hi, dtype=np.int64), radius[lo:hi])
        return s + lo, t, d

    parts = _in_chunks(chunk, len(radius), min_chunk)
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


def gauss_shape_functions_parallel(hexes, X, m, radius, h_elem, indptr, indices, dist, N, min_chunk=512):
    """gauss_shape_functions over chunks of elements on all cores; the same arrays, in element order."""

    def chunk(lo, hi):
        return gauss_shape_functions(hexes[lo:hi], X, m[lo:hi], radius, h_elem[lo:hi], indptr, indices, dist, N)

    parts = _in_chunks(chunk, len(hexes), min_chunk)
    if len(parts) == 1:
        return parts[0]
    offsets = np.cumsum([0] + [int(p[0][-1]) for p in parts])
    gp_ptr = np.concatenate([[0]] + [p[0][1:] + off for p, off in zip(parts, offsets[:-1], strict=True)])
    return (gp_ptr,) + tuple(np.concatenate([p[i] for p in parts]) for i in range(1, 5))


# --------------------------------------------------------------------------------------------- MLS
def mls_shape_functions(x: np.ndarray, support_points: np.ndarray, d: np.ndarray, radius: np.ndarray,
                        dd_dx: np.ndarray | None = None, scale: float = 1.0):
    """MLS shape functions (linear basis) at one point ``x`` (3,) from its supporting sampling points.

    support_points (s, 3); d (s,) material distances to x; radius (s,) their support radii;
    dd_dx (s, 3): gradient of each distance with respect to x (None: no gradients).
    Returns phi (s,) and, with dd_dx, dphi (s, 3). The basis is shifted to x and scaled by ``scale``
    for conditioning; phi reproduces constants and linear fields exactly (to round-off).
    """
    r = d / radius
    w = cubic_spline(r)
    P = np.empty((len(d), 4))
    P[:, 0] = 1.0
    P[:, 1:] = (support_points - x) / scale
    A = (P * w[:, None]).T @ P
    p0 = np.array([1.0, 0.0, 0.0, 0.0])
    gamma = np.linalg.solve(A, p0)  # A^-1 p(x); p(x) = p0 in the shifted basis
    phi = w * (P @ gamma)
    if dd_dx is None:
        return phi, None
    # derivatives: the basis is shifted with x, so differentiate phi_I = w_I p(x_I - x)^T A^-1 p(0)
    dw = (cubic_spline_derivative(r) / radius)[:, None] * dd_dx  # (s, 3)
    dphi = np.empty((len(d), 3))
    for k in range(3):
        dP = np.zeros_like(P)
        dP[:, 1 + k] = -1.0 / scale
        dA = (P * dw[:, k][:, None]).T @ P + (dP * w[:, None]).T @ P + (P * w[:, None]).T @ dP
        dgamma = -np.linalg.solve(A, dA @ gamma)
        dphi[:, k] = dw[:, k] * (P @ gamma) + w * (dP @ gamma) + w * (P @ dgamma)
    return phi, dphi


# ------------------------------------------------------------------ compiled twins (numba), batched
@njit(cache=True)
def _cubic(r):  # pragma: no cover - compiled
    if r <= 0.5:
        return 2.0 / 3.0 - 4.0 * r * r + 4.0 * r * r * r, -8.0 * r + 12.0 * r * r
    if r <= 1.0:
        return 4.0 / 3.0 - 4.0 * r + 4.0 * r * r - 4.0 / 3.0 * r * r * r, -4.0 + 8.0 * r - 4.0 * r * r
    return 0.0, 0.0


@njit(cache=True)
def _chol4(A, L):  # pragma: no cover - compiled
    """Cholesky factor of a 4x4 SPD matrix into L (lower)."""
    for i in range(4):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = np.sqrt(acc) if acc > 0.0 else 1e-300
            else:
                L[i, j] = acc / L[j, j]


@njit(cache=True)
def _chol4_solve(L, b, x):  # pragma: no cover - compiled
    y = np.empty(4)
    for i in range(4):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    for i in range(3, -1, -1):
        acc = y[i]
        for k in range(i + 1, 4):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]


@njit(cache=True)
def _mls_one(x, pts, d, rad, dd, scale, with_grad, phi_out, dphi_out):  # pragma: no cover - compiled
    """The numba twin of mls_shape_functions for one point; writes phi (s,) and dphi (s, 3)."""
    s = d.size
    w = np.empty(s)
    dw = np.empty(s)
    P = np.empty((s, 4))
    A = np.zeros((4, 4))
    for i in range(s):
        w[i], dw[i] = _cubic(d[i] / rad[i])
        dw[i] /= rad[i]
        P[i, 0] = 1.0
        for k in range(3):
            P[i, 1 + k] = (pts[i, k] - x[k]) / scale
        wi = w[i]
        for a in range(4):
            pa = wi * P[i, a]
            for b in range(a + 1):
                A[a, b] += pa * P[i, b]
    for a in range(4):
        for b in range(a + 1, 4):
            A[a, b] = A[b, a]
    L = np.zeros((4, 4))
    _chol4(A, L)
    e0 = np.zeros(4)
    e0[0] = 1.0
    gamma = np.empty(4)
    _chol4_solve(L, e0, gamma)
    Pg = np.empty(s)
    for i in range(s):
        Pg[i] = P[i, 0] * gamma[0] + P[i, 1] * gamma[1] + P[i, 2] * gamma[2] + P[i, 3] * gamma[3]
        phi_out[i] = w[i] * Pg[i]
    if not with_grad:
        return
    dAg = np.empty(4)
    dgamma = np.empty(4)
    for k in range(3):
        # dA @ gamma without forming dA: sum_i dw_ik P_i (P_i . gamma) + the shifted-basis terms
        for a in range(4):
            dAg[a] = 0.0
        for i in range(s):
            dwk = dw[i] * dd[i, k]
            for a in range(4):
                dAg[a] += dwk * P[i, a] * Pg[i]
            # d P[i, 1 + k] / dx_k = -1 / scale, in both factors of w P P^T
            for a in range(4):
                dAg[a] += -w[i] / scale * (P[i, a] * gamma[1 + k])
            dAg[1 + k] += -w[i] / scale * Pg[i]
        _chol4_solve(L, dAg, dgamma)
        for i in range(s):
            Pdg = P[i, 0] * dgamma[0] + P[i, 1] * dgamma[1] + P[i, 2] * dgamma[2] + P[i, 3] * dgamma[3]
            dphi_out[i, k] = dw[i] * dd[i, k] * Pg[i] + w[i] * (-gamma[1 + k] / scale) - w[i] * Pdg


@njit(cache=True, nogil=True)
def node_shape_functions(indptr, indices, dist, X, radius, h):  # pragma: no cover - compiled
    """phi_I(x_J) for every node J (rows of the distance CSR: the I reaching J). Returns values aligned
    with ``indices``."""
    n = indptr.size - 1
    out = np.empty(indices.size)
    dummy = np.empty((0, 3))
    for J in range(n):
        lo, hi = indptr[J], indptr[J + 1]
        I = indices[lo:hi]
        pts = np.empty((hi - lo, 3))
        for t in range(hi - lo):
            pts[t] = X[I[t]]
        phi = np.empty(hi - lo)
        _mls_one(X[J], pts, dist[lo:hi], radius[I], dummy, h[J], False, phi, dummy)
        out[lo:hi] = phi
    return out


@njit(cache=True, nogil=True)
def gauss_shape_functions(hexes, X, m, radius, h_elem, indptr, indices, dist, N):  # pragma: no cover
    """Shape functions and gradients at the 8 Gauss points of every element.

    Returns (gp_ptr (8E + 1,), support (nnz,), phi (nnz,), dphi (nnz, 3), xq (8E, 3)).
    Distance from I to a Gauss point x of element e: min over e's vertices v of D(I, v) + m_e |x - x_v|.
    """
    n_el = hexes.shape[0]
    n = X.shape[0]
    via = np.full((n, 8), np.inf)
    seen = np.zeros(n, np.bool_)
    touched = np.empty(n, np.int64)
    cap = 1 << 16
    sup = np.empty(cap, np.int64)
    ph = np.empty(cap)
    dph = np.empty((cap, 3))
    gp_ptr = np.zeros(8 * n_el + 1, np.int64)
    xq_all = np.empty((8 * n_el, 3))
    Xe = np.empty((8, 3))
    xq = np.empty(3)
    leg = np.empty(8)
    count = 0
    for e in range(n_el):
        nt = 0
        for a in range(8):
            v = hexes[e, a]
            for k in range(indptr[v], indptr[v + 1]):
                I = indices[k]
                if not seen[I]:
                    seen[I] = True
                    touched[nt] = I
                    nt += 1
                via[I, a] = dist[k]
        for a in range(8):
            Xe[a] = X[hexes[e, a]]
        cand = np.empty(nt, np.int64)
        dq = np.empty(nt)
        ddq = np.empty((nt, 3))
        pts = np.empty((nt, 3))
        rad = np.empty(nt)
        phi = np.empty(nt)
        dphi = np.empty((nt, 3))
        me = m[e]
        for q in range(8):
            for k in range(3):
                xq[k] = 0.0
                for a in range(8):
                    xq[k] += N[q, a] * Xe[a, k]
            xq_all[8 * e + q] = xq
            for a in range(8):  # m_e |x_q - x_a|, the same for every candidate I
                dx0, dx1, dx2 = xq[0] - Xe[a, 0], xq[1] - Xe[a, 1], xq[2] - Xe[a, 2]
                leg[a] = me * np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
            s = 0
            for t in range(nt):
                I = touched[t]
                best = np.inf
                ba = -1
                for a in range(8):
                    val = via[I, a] + leg[a]
                    if val < best:
                        best = val
                        ba = a
                if best < radius[I]:
                    cand[s] = I
                    dq[s] = best
                    dx0, dx1, dx2 = xq[0] - Xe[ba, 0], xq[1] - Xe[ba, 1], xq[2] - Xe[ba, 2]
                    length = np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
                    inv = me / length if length > 0 else 0.0
                    ddq[s, 0], ddq[s, 1], ddq[s, 2] = dx0 * inv, dx1 * inv, dx2 * inv
                    pts[s] = X[I]
                    rad[s] = radius[I]
                    s += 1
            _mls_one(xq, pts[:s], dq[:s], rad[:s], ddq[:s], h_elem[e], True, phi, dphi)
            if count + s > sup.size:
                sup, ph, dph = _grow(sup, count + s), _grow(ph, count + s), _grow2(dph, count + s)
            sup[count:count + s] = cand[:s]
            ph[count:count + s] = phi[:s]
            dph[count:count + s] = dphi[:s]
            count += s
            gp_ptr[8 * e + q + 1] = count
        for t in range(nt):
            I = touched[t]
            seen[I] = False
            for a in range(8):
                via[I, a] = np.inf
    return gp_ptr, sup[:count].copy(), ph[:count].copy(), dph[:count].copy(), xq_all
