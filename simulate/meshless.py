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
def element_graph(hexes: np.ndarray, nodes: np.ndarray, m_elem: np.ndarray):
    """CSR (indptr, indices, weights) over local node ids: all 28 vertex pairs of each element, weight
    m_e |x_a - x_b|; an edge shared by elements of two materials keeps the lighter weight."""
    hexes = np.ascontiguousarray(hexes, dtype=np.int64)
    flat = hexes.reshape(-1)
    node_elems = np.argsort(flat, kind="stable") // 8
    node_ptr = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=len(nodes)))])
    return _element_graph(hexes, np.asarray(nodes, np.float64), np.asarray(m_elem, np.float64), node_ptr,
                          node_elems)


@njit(cache=True)
def _element_graph(hexes, X, m, node_ptr, node_elems):  # pragma: no cover - compiled
    n = X.shape[0]
    mark = np.full(n, -1, np.int64)
    slot = np.empty(n, np.int64)
    indptr = np.zeros(n + 1, np.int64)
    for u in range(n):  # pass 1: distinct neighbours of each node
        c = 0
        for t in range(node_ptr[u], node_ptr[u + 1]):
            for a in range(8):
                b = hexes[node_elems[t], a]
                if b != u and mark[b] != u:
                    mark[b] = u
                    c += 1
        indptr[u + 1] = indptr[u] + c
    indices = np.empty(indptr[n], np.int64)
    weights = np.empty(indptr[n])
    mark[:] = -1
    for u in range(n):  # pass 2: the lightest weight of each
        k = indptr[u]
        for t in range(node_ptr[u], node_ptr[u + 1]):
            e = node_elems[t]
            for a in range(8):
                b = hexes[e, a]
                if b == u:
                    continue
                dx0, dx1, dx2 = X[u, 0] - X[b, 0], X[u, 1] - X[b, 1], X[u, 2] - X[b, 2]
                w = m[e] * np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
                if mark[b] != u:
                    mark[b] = u
                    slot[b] = k
                    indices[k] = b
                    weights[k] = w
                    k += 1
                elif w < weights[slot[b]]:
                    weights[slot[b]] = w
    return indptr, indices, weights


@njit(cache=True)
def _grow(a, size):  # pragma: no cover - compiled
    out = np.empty(max(2 * a.shape[0], size), a.dtype)
    out[: a.shape[0]] = a
    return out


@njit(cache=True)
def _ball(s, rad, indptr, indices, weights, dist, pos, heap_d, heap_n, touched):  # pragma: no cover
    """Dijkstra from node s up to distance rad with an indexed binary heap (decrease-key: each node is
    queued at most once). Only nodes within rad are ever queued, so every node it touches is settled:
    returns how many, their ids in touched[:count], distances in dist[touched[:count]].
    heap_d, heap_n, pos: scratch of size n (pos -1 everywhere on entry: -1 not queued, -2 settled)."""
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
                    j = size
                    size += 1
                while j > 0:  # sift up
                    parent = (j - 1) // 2
                    if heap_d[parent] <= nd:
                        break
                    heap_d[j], heap_n[j] = heap_d[parent], heap_n[parent]
                    pos[heap_n[j]] = j
                    j = parent
                heap_d[j], heap_n[j] = nd, v
                pos[v] = j
    return n_touched


@njit(cache=True, nogil=True)
def bounded_dijkstra(indptr, indices, weights, sources, radius):  # pragma: no cover - compiled
    """For each source s: every node within graph distance radius[s], as (source, node, distance) triples
    (grouped by source)."""
    n = indptr.size - 1
    dist = np.full(n, np.inf)
    pos = np.full(n, -1, np.int64)
    touched = np.empty(n, np.int64)
    heap_d = np.empty(n)
    heap_n = np.empty(n, np.int64)
    out_s = np.empty(1 << 16, np.int64)
    out_n = np.empty(1 << 16, np.int64)
    out_d = np.empty(1 << 16)
    count = 0
    for si in range(sources.size):
        nt = _ball(sources[si], radius[si], indptr, indices, weights, dist, pos, heap_d, heap_n, touched)
        if count + nt > out_s.size:
            out_s, out_n, out_d = _grow(out_s, count + nt), _grow(out_n, count + nt), _grow(out_d, count + nt)
        for t in range(nt):
            v = touched[t]
            out_s[count + t], out_n[count + t], out_d[count + t] = si, v, dist[v]
            dist[v] = np.inf
            pos[v] = -1
        count += nt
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


def node_shape_functions(indptr, indices, dist, X, radius, h, min_chunk: int = 4096,
                         rows: np.ndarray | None = None) -> np.ndarray:
    """phi_I(x_J) at every node J from the distance CSR (row J: the sampling points I reaching J);
    values aligned with ``indices``. Chunks of rows on all cores. ``rows``: the CSR holds only these nodes'
    rows, row r node rows[r] (a local update of some of them)."""
    out = np.empty(indices.size)
    x_at, h_at = (X, h) if rows is None else (np.ascontiguousarray(X[rows]), np.ascontiguousarray(h[rows]))
    _in_chunks(lambda lo, hi: _node_shape_functions(indptr, indices, dist, x_at, X, radius, h_at, lo, hi, out),
               indptr.size - 1, min_chunk)
    return out


def gauss_shape_functions(hexes, X, m, radius, h_elem, indptr, indices, dist, N, min_chunk: int = 512):
    """Shape functions and gradients at the 8 Gauss points of every element, chunks of elements on all
    cores: a counting pass sizes the outputs exactly, a second fills them in place.

    Returns (gp_ptr (8E + 1,), support (nnz,), phi (nnz,), dphi (nnz, 3), xq (8E, 3)).
    Distance from I to a Gauss point x of element e: min over e's vertices v of D(I, v) + m_e |x - x_v|.
    """
    n_el = len(hexes)
    counts = np.empty(8 * n_el, np.int64)
    _in_chunks(lambda lo, hi: _gauss_counts(hexes[lo:hi], X, m[lo:hi], radius, indptr, indices, dist, N,
                                            counts[8 * lo:8 * hi]), n_el, min_chunk)
    gp_ptr = np.concatenate([[0], np.cumsum(counts)])
    nnz = int(gp_ptr[-1])
    sup, phi, dphi, xq = np.empty(nnz, np.int64), np.empty(nnz), np.empty((nnz, 3)), np.empty((8 * n_el, 3))

    def fill(lo, hi):
        a, b = gp_ptr[8 * lo], gp_ptr[8 * hi]
        _gauss_fill(hexes[lo:hi], X, m[lo:hi], radius, h_elem[lo:hi], indptr, indices, dist, N,
                    gp_ptr[8 * lo:8 * hi + 1] - a, sup[a:b], phi[a:b], dphi[a:b], xq[8 * lo:8 * hi])

    _in_chunks(fill, n_el, min_chunk)
    return gp_ptr, sup, phi, dphi, xq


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
# The compiled kernels allocate nothing per point and take offsets rather than slices: scratch is sized
# once per call, and no array is rebound inside a hot loop (each allocation, slice or rebinding costs
# reference counts in numba's runtime; removing them made the Dijkstra 6x and the Gauss points 3x faster).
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
def _chol4_solve(L, b, x, y):  # pragma: no cover - compiled
    """x = (L L^T)^-1 b; y (4,) is scratch."""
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
def _mls_into(x, X, sup, off, d, radius, dd, s, scale, with_grad, phi_out, dphi_out, wdp, P, AL,
              v4):  # pragma: no cover - compiled
    """The numba twin of mls_shape_functions at one point x (3,) from the s sampling points
    sup[off:off + s] (rows of X), at material distances d[:s] with gradients dd[:s] (s, 3); writes
    phi_out[off:off + s] and, with_grad, dphi_out[off:off + s] (offsets, not slices: a slice made per
    point costs a reference count in numba's runtime). Scratch: wdp (3, >= s) kernel values, their
    derivatives, P_i . gamma; P (>= s, 4) the shifted, scaled basis; AL (2, 4, 4) moment matrix and its Cholesky factor;
    v4 (5, 4) e0, gamma, dA gamma, dgamma, y."""
    A = AL[0]
    L = AL[1]
    inv_scale = 1.0 / scale
    for a in range(4):
        for b in range(4):
            A[a, b] = 0.0
            L[a, b] = 0.0
    for i in range(s):
        I = sup[off + i]
        inv_r = 1.0 / radius[I]
        w, dw = _cubic(d[i] * inv_r)
        wdp[0, i] = w
        wdp[1, i] = dw * inv_r
        P[i, 0] = 1.0
        for k in range(3):
            P[i, 1 + k] = (X[I, k] - x[k]) * inv_scale
        for a in range(4):
            pa = w * P[i, a]
            for b in range(a + 1):
                A[a, b] += pa * P[i, b]
    for a in range(4):
        for b in range(a + 1, 4):
            A[a, b] = A[b, a]
    _chol4(A, L)
    e0, gamma, dAg, dgamma, y = v4[0], v4[1], v4[2], v4[3], v4[4]
    e0[0], e0[1], e0[2], e0[3] = 1.0, 0.0, 0.0, 0.0
    _chol4_solve(L, e0, gamma, y)
    for i in range(s):
        pg = P[i, 0] * gamma[0] + P[i, 1] * gamma[1] + P[i, 2] * gamma[2] + P[i, 3] * gamma[3]
        wdp[2, i] = pg
        phi_out[off + i] = wdp[0, i] * pg
    if not with_grad:
        return
    for k in range(3):
        # dA @ gamma without forming dA: sum_i dw_ik P_i (P_i . gamma) + the shifted-basis terms
        for a in range(4):
            dAg[a] = 0.0
        gk = gamma[1 + k]
        for i in range(s):
            w, pg = wdp[0, i], wdp[2, i]
            dwk = wdp[1, i] * dd[i, k]
            # d P[i, 1 + k] / dx_k = -1 / scale, in both factors of w P P^T
            ws = w * inv_scale
            c = dwk * pg - ws * gk
            for a in range(4):
                dAg[a] += c * P[i, a]
            dAg[1 + k] -= ws * pg
        _chol4_solve(L, dAg, dgamma, y)
        for i in range(s):
            Pdg = P[i, 0] * dgamma[0] + P[i, 1] * dgamma[1] + P[i, 2] * dgamma[2] + P[i, 3] * dgamma[3]
            w = wdp[0, i]
            dphi_out[off + i, k] = wdp[1, i] * dd[i, k] * wdp[2, i] - w * (gk * inv_scale + Pdg)


@njit(cache=True)
def _mls_one(x, pts, d, rad, dd, scale, with_grad, phi_out, dphi_out):  # pragma: no cover - compiled
    """_mls_into for one point with its supports given as arrays (pts (s, 3), rad (s,))."""
    s = d.size
    _mls_into(x, pts, np.arange(s), 0, d, rad, dd, s, scale, with_grad, phi_out, dphi_out,
              np.empty((3, s)), np.empty((s, 4)), np.empty((2, 4, 4)), np.empty((5, 4)))


@njit(cache=True, nogil=True)
def _node_shape_functions(indptr, indices, dist, x_at, X, radius, h, lo, hi, out):  # pragma: no cover - compiled
    """phi_I(x_at[J]) for the rows J in [lo, hi) of the distance CSR (the I reaching the row's node, at
    x_at[J] with element size h[J]), written to out[indptr[lo]:indptr[hi]] (values aligned with ``indices``)."""
    cap = 2
    for J in range(lo, hi):
        cap = max(cap, indptr[J + 1] - indptr[J])
    wdp, P = np.empty((3, cap)), np.empty((cap, 4))
    AL, v4 = np.empty((2, 4, 4)), np.empty((5, 4))
    dummy = np.empty((0, 3))
    for J in range(lo, hi):
        a = indptr[J]
        _mls_into(x_at[J], X, indices, a, dist[a:], radius, dummy, indptr[J + 1] - a, h[J], False, out, dummy,
                  wdp, P, AL, v4)


@njit(cache=True)
def _element_candidates(e, hexes, indptr, indices, dist, via, seen, touched):  # pragma: no cover
    """The sampling points I reaching any vertex a of element e, into touched[:nt]; via[I, a] = D(I, a)."""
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
    return nt


@njit(cache=True)
def _clear_candidates(nt, touched, via, seen):  # pragma: no cover - compiled
    for t in range(nt):
        I = touched[t]
        seen[I] = False
        for a in range(8):
            via[I, a] = np.inf


@njit(cache=True)
def _gauss_point(e, q, hexes, X, N, me, xq, leg):  # pragma: no cover - compiled
    """x_q of element e into xq (3,); leg[a] = m_e |x_q - x_a| for its vertices a."""
    for k in range(3):
        acc = 0.0
        for a in range(8):
            acc += N[q, a] * X[hexes[e, a], k]
        xq[k] = acc
    for a in range(8):
        v = hexes[e, a]
        dx0, dx1, dx2 = xq[0] - X[v, 0], xq[1] - X[v, 1], xq[2] - X[v, 2]
        leg[a] = me * np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)


@njit(cache=True)
def _select(nt, touched, via, leg, radius, cand, off, dq, via_vertex):  # pragma: no cover - compiled
    """The candidates within their radius of the Gauss point: cand[off:off + s], distances dq[:s] and
    the vertex each shortest path enters the element by; returns s."""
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
            cand[off + s] = I
            dq[s] = best
            via_vertex[s] = ba
            s += 1
    return s


@njit(cache=True, nogil=True)
def _gauss_counts(hexes, X, m, radius, indptr, indices, dist, N, counts):  # pragma: no cover - compiled
    """counts[8 e + q]: how many sampling points support Gauss point q of element e."""
    n = X.shape[0]
    via = np.full((n, 8), np.inf)
    seen = np.zeros(n, np.bool_)
    touched = np.empty(n, np.int64)
    cand = np.empty(n, np.int64)
    dq = np.empty(n)
    vv = np.empty(n, np.int64)
    xq, leg = np.empty(3), np.empty(8)
    for e in range(hexes.shape[0]):
        nt = _element_candidates(e, hexes, indptr, indices, dist, via, seen, touched)
        for q in range(8):
            _gauss_point(e, q, hexes, X, N, m[e], xq, leg)
            counts[8 * e + q] = _select(nt, touched, via, leg, radius, cand, 0, dq, vv)
        _clear_candidates(nt, touched, via, seen)


@njit(cache=True)
def _gauss_fill_element(e, hexes, X, me, radius, h, N, nt, touched, via, gp_ptr, sup, ph, dph, xq_all,
                        dq, vv, ddq, wdp, P, AL, v4, xq, leg):  # pragma: no cover - compiled
    for q in range(8):
        g = 8 * e + q
        _gauss_point(e, q, hexes, X, N, me, xq, leg)
        lo = gp_ptr[g]
        s = _select(nt, touched, via, leg, radius, sup, lo, dq, vv)
        for i in range(s):  # gradient of d(I, x) = D(I, v) + m_e |x - x_v|: along x - x_v
            v = hexes[e, vv[i]]
            dx0, dx1, dx2 = xq[0] - X[v, 0], xq[1] - X[v, 1], xq[2] - X[v, 2]
            length = np.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2)
            inv = me / length if length > 0 else 0.0
            ddq[i, 0], ddq[i, 1], ddq[i, 2] = dx0 * inv, dx1 * inv, dx2 * inv
        _mls_into(xq, X, sup, lo, dq, radius, ddq, s, h, True, ph, dph, wdp, P, AL, v4)
        xq_all[g, 0], xq_all[g, 1], xq_all[g, 2] = xq[0], xq[1], xq[2]


@njit(cache=True, nogil=True)
def _gauss_fill(hexes, X, m, radius, h_elem, indptr, indices, dist, N, gp_ptr, sup, ph, dph,
                xq_all):  # pragma: no cover - compiled
    """Supports, phi and grad phi at every Gauss point into sup/ph/dph[gp_ptr[8 e + q]:gp_ptr[8 e + q + 1]]
    (gp_ptr from _gauss_counts, relative to these arrays), x_q into xq_all[8 e + q]."""
    n = X.shape[0]
    via = np.full((n, 8), np.inf)
    seen = np.zeros(n, np.bool_)
    touched = np.empty(n, np.int64)
    dq = np.empty(n)
    vv = np.empty(n, np.int64)
    cap = 2
    for g in range(gp_ptr.size - 1):
        cap = max(cap, gp_ptr[g + 1] - gp_ptr[g])
    ddq, wdp, P = np.empty((cap, 3)), np.empty((3, cap)), np.empty((cap, 4))
    AL, v4 = np.empty((2, 4, 4)), np.empty((5, 4))
    xq, leg = np.empty(3), np.empty(8)
    for e in range(hexes.shape[0]):
        nt = _element_candidates(e, hexes, indptr, indices, dist, via, seen, touched)
        _gauss_fill_element(e, hexes, X, m[e], radius, h_elem[e], N, nt, touched, via, gp_ptr, sup, ph, dph,
                            xq_all, dq, vv, ddq, wdp, P, AL, v4, xq, leg)
        _clear_candidates(nt, touched, via, seen)


# ------------------------------------------------------------------------- EFG stiffness and mass
def efg_stiffness(gp_ptr, sup, phi, dphi, wq, lam, mu, rho, n: int, min_chunk: int = 256,
                  rows: np.ndarray | None = None):
    """The EFG stiffness sum_q B_q^T C_q B_q w_q of isotropic materials as (3 x 3) node blocks, and the
    row-sum lumped mass sum_q rho_q phi_I(x_q) w_q, straight into sparse form (no per-point matrices).

    gp_ptr, sup, phi, dphi: the Gauss points' supports (gauss_shape_functions); wq, lam, mu, rho (Q,):
    each Gauss point's weight (w det J) and material. Node rows in chunks on all cores.
    Returns (indptr (n + 1,), cols (nnzb,), blocks (nnzb, 3, 3), mass (n,)): the block-CSR of K.
    Block (I, J) is sum_q w_q (lam g_I g_J^T + mu g_J g_I^T + mu (g_I . g_J) 1), g = grad phi.
    ``rows``: only these nodes' block rows and masses (R of them, in that order; a local update).
    """
    rows = np.arange(n, dtype=np.int64) if rows is None else np.asarray(rows, np.int64)
    R = rows.size
    order = np.argsort(sup, kind="stable")
    node_ptr = np.concatenate([[0], np.cumsum(np.bincount(sup, minlength=n))]).astype(np.int64)
    gp_of = np.repeat(np.arange(gp_ptr.size - 1, dtype=np.int64), np.diff(gp_ptr))
    counts = np.empty(R, np.int64)
    _in_chunks(lambda lo, hi: _efg_row_counts(gp_ptr, sup, node_ptr, order, gp_of, rows, n, lo, hi, counts), R,
               min_chunk)
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    cols = np.empty(indptr[-1], np.int64)
    blocks = np.empty((indptr[-1], 3, 3))
    mass = np.empty(R)
    _in_chunks(lambda lo, hi: _efg_row_fill(gp_ptr, sup, phi, dphi, wq, lam, mu, rho, node_ptr, order, gp_of,
                                            rows, n, indptr, lo, hi, cols, blocks, mass), R, min_chunk)
    return indptr, cols, blocks, mass


@njit(cache=True, nogil=True)
def _efg_row_counts(gp_ptr, sup, node_ptr, order, gp_of, rows, n, lo, hi, counts):  # pragma: no cover
    """counts[r]: how many nodes share a Gauss point's support with node I = rows[r], for r in [lo, hi)."""
    mark = np.full(n, -1, np.int64)
    for r in range(lo, hi):
        I = rows[r]
        c = 0
        for t in range(node_ptr[I], node_ptr[I + 1]):
            g = gp_of[order[t]]
            for u in range(gp_ptr[g], gp_ptr[g + 1]):
                J = sup[u]
                if mark[J] != I:
                    mark[J] = I
                    c += 1
        counts[r] = c


@njit(cache=True, nogil=True)
def _efg_row_fill(gp_ptr, sup, phi, dphi, wq, lam, mu, rho, node_ptr, order, gp_of, rows, n, indptr, lo, hi, cols,
                  blocks, mass):  # pragma: no cover - compiled
    mark = np.full(n, -1, np.int64)
    slot = np.empty(n, np.int64)
    for r in range(lo, hi):
        I = rows[r]
        k = indptr[r]
        m_I = 0.0
        for t in range(node_ptr[I], node_ptr[I + 1]):
            e_I = order[t]  # this node's entry at Gauss point g
            g = gp_of[e_I]
            w, la, mu_g = wq[g], lam[g], mu[g]
            m_I += rho[g] * phi[e_I] * w
            gi0, gi1, gi2 = dphi[e_I, 0], dphi[e_I, 1], dphi[e_I, 2]
            for u in range(gp_ptr[g], gp_ptr[g + 1]):
                J = sup[u]
                if mark[J] != I:
                    mark[J] = I
                    slot[J] = k
                    cols[k] = J
                    for a in range(3):
                        for b in range(3):
                            blocks[k, a, b] = 0.0
                    k += 1
                gj0, gj1, gj2 = dphi[u, 0], dphi[u, 1], dphi[u, 2]
                gi = (gi0, gi1, gi2)
                gj = (gj0, gj1, gj2)
                dot = mu_g * (gi0 * gj0 + gi1 * gj1 + gi2 * gj2)
                s = slot[J]
                for a in range(3):
                    for b in range(3):
                        blocks[s, a, b] += w * (la * gi[a] * gj[b] + mu_g * gj[a] * gi[b])
                    blocks[s, a, a] += w * dot
        mass[r] = m_I


@njit(cache=True)
def spliced_block_rows(old_ptr, old_idx, old_val, new_ptr, new_idx, new_val, parent_of, slot, new_of,
                       indptr):  # pragma: no cover - compiled
    """The values and columns of a (3n)-row CSR whose node I takes its 3 rows from the new rows (slot[I] >= 0:
    rows 3 slot[I] + a of new_*) or from the old rows 3 parent_of[I] + a, old columns renumbered by node
    (3 new_of[c // 3] + c % 3); ``indptr``: the result's row pointer (its lengths)."""
    indices = np.empty(indptr[-1], np.int64)
    data = np.empty(indptr[-1])
    for I in range(parent_of.size):
        for a in range(3):
            k = indptr[3 * I + a]
            if slot[I] >= 0:
                r = 3 * slot[I] + a
                for t in range(new_ptr[r], new_ptr[r + 1]):
                    indices[k] = new_idx[t]
                    data[k] = new_val[t]
                    k += 1
            else:
                r = 3 * parent_of[I] + a
                for t in range(old_ptr[r], old_ptr[r + 1]):
                    c = old_idx[t]
                    indices[k] = 3 * new_of[c // 3] + c % 3
                    data[k] = old_val[t]
                    k += 1
    return indices, data
