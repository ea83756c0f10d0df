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
def bounded_dijkstra(indptr, indices, weights, sources, radius):  # pragma: no cover - compiled
    """For each source s: every node within graph distance radius[s], as (source, node, distance) triples."""
    n = indptr.size - 1
    dist = np.full(n, np.inf)
    touched = np.empty(n, np.int64)
    out_s, out_n, out_d = [], [], []
    for si in range(sources.size):
        s = sources[si]
        rad = radius[si]
        n_touched = 0
        heap_d = [0.0]
        heap_n = [s]
        dist[s] = 0.0
        touched[n_touched] = s
        n_touched += 1
        while len(heap_d) > 0:
            # pop the minimum (binary heap on two parallel lists)
            d = heap_d[0]
            u = heap_n[0]
            last_d = heap_d.pop()
            last_n = heap_n.pop()
            if len(heap_d) > 0:
                heap_d[0] = last_d
                heap_n[0] = last_n
                i = 0
                size = len(heap_d)
                while True:
                    left = 2 * i + 1
                    right = left + 1
                    small = i
                    if left < size and heap_d[left] < heap_d[small]:
                        small = left
                    if right < size and heap_d[right] < heap_d[small]:
                        small = right
                    if small == i:
                        break
                    heap_d[i], heap_d[small] = heap_d[small], heap_d[i]
                    heap_n[i], heap_n[small] = heap_n[small], heap_n[i]
                    i = small
            if d > dist[u]:
                continue
            out_s.append(si)
            out_n.append(u)
            out_d.append(d)
            for k in range(indptr[u], indptr[u + 1]):
                v = indices[k]
                nd = d + weights[k]
                if nd < dist[v] and nd <= rad:
                    if dist[v] == np.inf:
                        touched[n_touched] = v
                        n_touched += 1
                    dist[v] = nd
                    heap_d.append(nd)
                    heap_n.append(v)
                    j = len(heap_d) - 1
                    while j > 0:
                        parent = (j - 1) // 2
                        if heap_d[parent] <= heap_d[j]:
                            break
                        heap_d[parent], heap_d[j] = heap_d[j], heap_d[parent]
                        heap_n[parent], heap_n[j] = heap_n[j], heap_n[parent]
                        j = parent
        for t in range(n_touched):
            dist[touched[t]] = np.inf
    return np.array(out_s, np.int64), np.array(out_n, np.int64), np.array(out_d)


def node_distances(indptr, indices, weights, radius: np.ndarray):
    """Material distances between all node pairs closer than the source's radius: (src, dst, d) arrays."""
    sources = np.arange(len(radius), dtype=np.int64)
    return bounded_dijkstra(indptr, indices, weights, sources, np.asarray(radius, dtype=np.float64))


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
        for a in range(4):
            for b in range(4):
                A[a, b] += w[i] * P[i, a] * P[i, b]
    e0 = np.zeros(4)
    e0[0] = 1.0
    gamma = np.linalg.solve(A, e0)
    Pg = P @ gamma
    for i in range(s):
        phi_out[i] = w[i] * Pg[i]
    if not with_grad:
        return
    for k in range(3):
        dA = np.zeros((4, 4))
        for i in range(s):
            dwk = dw[i] * dd[i, k]
            for a in range(4):
                for b in range(4):
                    dA[a, b] += dwk * P[i, a] * P[i, b]
            # the shifted basis: d P[i, 1 + k] / dx_k = -1 / scale
            for a in range(4):
                dA[a, 1 + k] += -w[i] * P[i, a] / scale
                dA[1 + k, a] += -w[i] * P[i, a] / scale
        dgamma = -np.linalg.solve(A, dA @ gamma)
        Pdg = P @ dgamma
        for i in range(s):
            dphi_out[i, k] = dw[i] * dd[i, k] * Pg[i] + w[i] * (-gamma[1 + k] / scale) + w[i] * Pdg[i]


@njit(cache=True)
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


@njit(cache=True)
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
    sup, ph, dph = [], [], []
    gp_ptr = np.zeros(8 * n_el + 1, np.int64)
    xq_all = np.empty((8 * n_el, 3))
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
        Xe = np.empty((8, 3))
        for a in range(8):
            Xe[a] = X[hexes[e, a]]
        for q in range(8):
            xq = N[q] @ Xe
            xq_all[8 * e + q] = xq
            cand = np.empty(nt, np.int64)
            dq = np.empty(nt)
            ddq = np.empty((nt, 3))
            s = 0
            for t in range(nt):
                I = touched[t]
                best = np.inf
                ba = -1
                for a in range(8):
                    if via[I, a] < np.inf:
                        dx = xq - Xe[a]
                        val = via[I, a] + m[e] * np.sqrt(dx @ dx)
                        if val < best:
                            best = val
                            ba = a
                if best < radius[I]:
                    cand[s] = I
                    dq[s] = best
                    dx = xq - Xe[ba]
                    length = np.sqrt(dx @ dx)
                    for k in range(3):
                        ddq[s, k] = m[e] * dx[k] / length if length > 0 else 0.0
                    s += 1
            pts = np.empty((s, 3))
            for t in range(s):
                pts[t] = X[cand[t]]
            phi = np.empty(s)
            dphi = np.empty((s, 3))
            _mls_one(xq, pts, dq[:s], radius[cand[:s]], ddq[:s], h_elem[e], True, phi, dphi)
            for t in range(s):
                sup.append(cand[t])
                ph.append(phi[t])
                dph.append((dphi[t, 0], dphi[t, 1], dphi[t, 2]))
            count += s
            gp_ptr[8 * e + q + 1] = count
        for t in range(nt):
            I = touched[t]
            seen[I] = False
            for a in range(8):
                via[I, a] = np.inf
    d_out = np.empty((len(dph), 3))
    for t in range(len(dph)):
        d_out[t, 0], d_out[t, 1], d_out[t, 2] = dph[t]
    return gp_ptr, np.array(sup, np.int64), np.array(ph), d_out, xq_all
