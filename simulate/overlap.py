"""The overlapping meshless (EFG) domain between material sub-domains (paper Section 3, Figure 3).

Built from the elements within ``layers`` element rings of the sub-domain interfaces (the octree keeps
them at the finest level). Its sampling points are those elements' vertices, its background
integration grid their hexahedra (2x2x2 Gauss points, each with its element's material stiffness).
``Overlap`` holds, over the overlap's local node ids:

    E    (n, n)   sparse   phi_I(x_J): EFG parameters -> field values at the FE nodes (eq. 6's map)
    K    (3n, 3n) sparse   EFG stiffness  sum_q B_q^T C_q B_q w_q
    M    (n,)              row-sum lumped EFG mass  sum_q rho_q phi_I(x_q) w_q

and which nodes are the overlap's boundary (nodes shared with elements outside it), where the EFG
correction must vanish because the FE solution there is the boundary condition.

A cut (simulate.cutting) keeps the elements and clones nodes: the overlap's graph loses the edges across the
crack, which is then a wall for the material distances. :func:`updated_after_cut` makes the cut model's
overlap from the one before, locally: only the sampling points whose support reached a node the cut cloned
get their distances anew (bounded Dijkstra from them alone), only the nodes and Gauss points they support get
their MLS shape functions anew, and K and M change by the Gauss points of the elements involved (their old
terms out, their new ones in). A cut only removes paths, so every other distance, and with it every other
shape function and stiffness term, is what a build from scratch gives.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from simulate import hex8, meshless
from simulate.cutting import shared_faces
from simulate.index_ranges import concatenated_ranges, distinct, union
from simulate.model import Model

#: Support radius in units of (material distance / local element size): 2.2 gives every point of a
#: regular grid at least 4 non-coplanar supporting points with weights well above round-off.
SUPPORT_FACTOR = 2.2


@dataclass(frozen=True, eq=False)
class Overlap:
    elements: np.ndarray  #: (B,) int32 global element ids of the overlap's hexahedra
    nodes: np.ndarray  #: (n,) int32 global node ids of its sampling points
    boundary: np.ndarray  #: (n,) bool: also a node of an element outside the overlap
    interface: np.ndarray  #: (n,) bool: a node shared by elements of two or more sub-domains
    m: np.ndarray  #: (B,) material parameter of each overlap element
    radius: np.ndarray  #: (n,) support radius (material distance units) of each sampling point
    E: sparse.csr_matrix
    K: sparse.csr_matrix | None
    M: np.ndarray | None
    supports_per_point: float  #: mean number of sampling points supporting a Gauss point
    seconds: dict  #: build times: distances, shape functions, assembly
    # what a cut's local update (updated_after_cut) starts from; None unless built for cuts (build_overlap)
    hexes: np.ndarray | None = None  #: (B, 8) its elements over the local node ids
    h: np.ndarray | None = None  #: (n,) each sampling point's element size (the largest of its elements)
    distances: sparse.csr_matrix | None = None  #: (n, n) D[J, I]: material distance from point I to node J
    gauss: tuple | None = None  #: (gp_ptr, support, phi, dphi): the 8B Gauss points' shape functions

    @property
    def n(self) -> int:
        return int(self.nodes.shape[0])


def element_subdomains(model: Model) -> np.ndarray:
    """(E,) sub-domain of each element: connected components of same-material elements sharing a face
    (what the octree mesher stores in model.domains; computed here for meshes that lack it)."""
    from scipy.sparse.csgraph import connected_components

    if "subdomain" in model.domains:
        return np.asarray(model.domains["subdomain"])
    hexes = model.mesh.hexes
    a, b = shared_faces(hexes).elements.T
    same = model.mesh.material[a] == model.mesh.material[b]
    g = sparse.csr_matrix((np.ones(int(same.sum())), (a[same], b[same])), shape=(len(hexes), len(hexes)))
    return connected_components(g, directed=False)[1].astype(np.int32)


def interface_nodes(model: Model) -> np.ndarray:
    """(N,) bool: nodes whose elements belong to two or more sub-domains."""
    sub = element_subdomains(model)
    n = model.mesh.n_nodes
    lo = np.full(n, np.iinfo(np.int32).max)
    hi = np.full(n, -1)
    flat = model.mesh.hexes.reshape(-1)
    np.minimum.at(lo, flat, np.repeat(sub, 8))
    np.maximum.at(hi, flat, np.repeat(sub, 8))
    return hi > lo


def overlap_elements(model: Model, layers: int, interface: np.ndarray | None = None) -> np.ndarray:
    """Elements within ``layers`` rings of the interface (ring 1: elements touching an interface node);
    ``interface``: interface_nodes(model), when the caller has it."""
    hexes = model.mesh.hexes
    marked = interface_nodes(model) if interface is None else interface
    chosen = np.zeros(model.mesh.n_elements, bool)
    for _ in range(layers):
        ring = marked[hexes].any(axis=1) & ~chosen
        chosen |= ring
        marked = np.zeros_like(marked)
        marked[hexes[chosen].reshape(-1)] = True
    return np.flatnonzero(chosen).astype(np.int32)


#: an overlap of more than this share of the elements is no layer: thin sub-domains (a one- or two-voxel skin) put
#: most of the body into it, and its EFG system is then nearly dense (~1,000 nonzeros a row); below
#: WHOLE_BODY_ELEMENTS elements such a system still factorises in seconds
WHOLE_BODY_SHARE, WHOLE_BODY_ELEMENTS = 0.5, 1000


def whole_body_overlap_note(model: Model, layers: int) -> str | None:
    """A note for the user where the overlap of ``layers`` rings would hold most of the body (None where not):
    the Armadillo's 1-2-voxel skin puts 8,210 of its 8,378 elements into it, a 33,327-DoF EFG system with 32M
    nonzeros whose factorisation takes 194 s with a symmetric ordering (benchmarks/RESULTS.md, "The hybrid
    coupling on the Armadillo")."""
    n = model.mesh.n_elements
    held = overlap_elements(model, layers).size
    share = held / max(n, 1)
    if share <= WHOLE_BODY_SHARE or held < WHOLE_BODY_ELEMENTS:
        return None
    return (f"the hybrid overlap ({layers} rings around the sub-domain interfaces) holds {100 * share:.0f}% of the "
            f"{n} elements: thin sub-domains make the meshless layer most of the body, and its nearly dense EFG "
            "system can take minutes to factorise (again at every cut); coupling: monolithic solves this body directly")


def build_overlap(model: Model, layers: int = 2, assemble: bool = True,
                  interface: np.ndarray | None = None, for_cuts: bool = False) -> Overlap:
    """The overlap of ``model``'s sub-domain interfaces; ``assemble=False`` skips K and M (timing, large
    overlaps); ``interface``: interface_nodes(model), when the caller has it; ``for_cuts``: also keep what
    :func:`updated_after_cut` starts from (the distances and Gauss-point data: as much memory again as K)."""
    t0 = time.perf_counter()
    interface_all = interface_nodes(model) if interface is None else interface
    elems = overlap_elements(model, layers, interface_all)
    if elems.size == 0:
        raise ValueError("no interface between sub-domains: a homogeneous scene needs no overlap")
    lay = _layout(model, elems, interface_all)
    n, X, hexes = lay.n, lay.X, lay.hexes

    graph = meshless.element_graph(hexes, X, lay.m)
    src, dst, dist = meshless.node_distances(*graph, lay.radius)
    D = _distance_matrix(dst, src, dist, n)
    t1 = time.perf_counter()
    E_vals = meshless.node_shape_functions(D.indptr.astype(np.int64), D.indices.astype(np.int64), D.data, X,
                                           lay.radius, lay.h_node)
    Emat = sparse.csr_matrix((E_vals, D.indices, D.indptr), shape=(n, n))
    gauss = _gauss(lay, D, np.arange(elems.size))
    t2 = time.perf_counter()
    K, Mv = _assemble(model, hexes, X, lay.mat, *gauss, n) if assemble else (None, None)
    t3 = time.perf_counter()
    return Overlap(elements=elems, nodes=lay.g_nodes.astype(np.int32), boundary=lay.boundary,
                   interface=lay.interface, m=lay.m, radius=lay.radius, E=Emat, K=K, M=Mv,
                   supports_per_point=int(gauss[0][-1]) / (8 * len(elems)),
                   seconds={"distances": t1 - t0, "shape_functions": t2 - t1, "assembly": t3 - t2},
                   **({"hexes": hexes, "h": lay.h_node, "distances": D, "gauss": gauss} if assemble and for_cuts
                      else {}))


@dataclass(frozen=True, eq=False)
class _Layout:
    """An overlap's sampling points and background elements over its local node ids (no distances yet)."""

    g_nodes: np.ndarray  #: (n,) global node ids, ascending
    hexes: np.ndarray  #: (B, 8) local ids
    X: np.ndarray  #: (n, 3) rest positions
    boundary: np.ndarray
    interface: np.ndarray
    mat: np.ndarray  #: (B,) material index
    m: np.ndarray  #: (B,) material parameter
    h_elem: np.ndarray  #: (B,) element size
    h_node: np.ndarray  #: (n,)
    radius: np.ndarray  #: (n,)

    @property
    def n(self) -> int:
        return int(self.g_nodes.size)


def _layout(model: Model, elems: np.ndarray, interface_all: np.ndarray) -> _Layout:
    mesh = model.mesh
    g_nodes, local = np.unique(mesh.hexes[elems].reshape(-1), return_inverse=True)
    hexes = local.reshape(-1, 8)
    n = len(g_nodes)
    outside = np.ones(mesh.n_elements, bool)
    outside[elems] = False
    in_outside = np.zeros(mesh.n_nodes, bool)
    in_outside[mesh.hexes[outside].reshape(-1)] = True
    m_mat = meshless.material_parameter(np.array([mt.E for mt in model.materials]))
    mat = mesh.material[elems]
    m = m_mat[mat]
    h_elem = np.linalg.norm(mesh.reference_hex[6] - mesh.reference_hex[0]) / np.sqrt(3.0) * mesh.scale[elems]
    m_node = np.zeros(n)
    h_node = np.zeros(n)
    np.maximum.at(m_node, hexes.reshape(-1), np.repeat(m, 8))
    np.maximum.at(h_node, hexes.reshape(-1), np.repeat(h_elem, 8))
    return _Layout(g_nodes, hexes, mesh.nodes[g_nodes], in_outside[g_nodes], interface_all[g_nodes], mat, m,
                   h_elem, h_node, SUPPORT_FACTOR * h_node * m_node)


def _distance_matrix(rows, cols, dist, n: int) -> sparse.csr_matrix:
    """D[J, I] = dist, sorted rows, the zero distance of a point to itself kept as an entry."""
    D = sparse.csr_matrix((dist + 1e-300, (rows, cols)), shape=(n, n))  # the offset keeps explicit zeros
    D.sort_indices()
    return sparse.csr_matrix((D.data - 1e-300, D.indices, D.indptr), shape=(n, n))


def _gauss(lay: _Layout, D: sparse.csr_matrix, elements: np.ndarray) -> tuple:
    """(gp_ptr, support, phi, dphi) at the 8 Gauss points of each of ``elements`` (local element ids)."""
    N = hex8.shape_functions(hex8.gauss_2x2x2()[0])  # (8 q, 8 a)
    gp_ptr, support, phi, dphi, _ = meshless.gauss_shape_functions(
        lay.hexes[elements].astype(np.int64), lay.X, lay.m[elements], lay.radius, lay.h_elem[elements],
        D.indptr.astype(np.int64), D.indices.astype(np.int64), D.data, N)
    return gp_ptr, support, phi, dphi


def updated_after_cut(previous: Overlap, model: Model, node_parent: np.ndarray, layers: int = 2,
                      interface: np.ndarray | None = None) -> Overlap | None:
    """The overlap of the cut ``model`` from ``previous``, the overlap of the model before the cut, changed
    locally (see the module's docstring); ``node_parent`` (N_new,): the node each node copies (the identity over
    the old ones). None where the cut changed which elements form the overlap (a crack along an interface, or one
    that parts an outer ring's elements from the inner ring's nodes), or where ``previous`` was built without the
    update's state (build_overlap(for_cuts=False)): the caller builds it anew."""
    t0 = time.perf_counter()
    if previous.distances is None or previous.gauss is None or previous.K is None:
        return None
    interface_all = interface_nodes(model) if interface is None else interface
    elems = overlap_elements(model, layers, interface_all)
    if not np.array_equal(elems, previous.elements):
        return None
    node_parent = np.asarray(node_parent, np.int64)
    lay = _layout(model, elems, interface_all)
    n, n_old = lay.n, previous.n
    old_ids = previous.nodes.astype(np.int64)
    # each new sampling point's old one (a clone: its parent's), and each old one's new id (-1: no longer here,
    # every overlap element of it took a clone)
    parent_of = np.searchsorted(old_ids, node_parent[lay.g_nodes])
    if np.any(old_ids[np.minimum(parent_of, n_old - 1)] != node_parent[lay.g_nodes]):
        return None  # a node outside the overlap before is in it now: not a cut's doing
    is_copy = lay.g_nodes != node_parent[lay.g_nodes]
    new_of = np.full(n_old, -1, np.int64)
    kept = np.flatnonzero(~is_copy)
    new_of[parent_of[kept]] = kept
    touched_old = np.zeros(n_old, bool)
    touched_old[parent_of[is_copy]] = True
    touched_old[new_of < 0] = True
    radius_moved = lay.radius[kept] != previous.radius[parent_of[kept]]  # fewer elements: a smaller m or h
    touched_old[parent_of[kept[radius_moved]]] = True

    # the points whose support reached a touched node: their distances anew, from them alone
    D_old = previous.distances
    reached = distinct(D_old[np.flatnonzero(touched_old)].indices)
    stale_old = np.zeros(n_old, bool)
    stale_old[reached] = True
    stale_old |= touched_old
    sources = union(new_of[stale_old & (new_of >= 0)], np.flatnonzero(is_copy))
    graph = meshless.element_graph(lay.hexes, lay.X, lay.m)
    s_loc, dst, dist = meshless.bounded_dijkstra(*graph, sources.astype(np.int64), lay.radius[sources])
    src = sources[s_loc]
    old = D_old.tocoo()
    keep = ~stale_old[old.col]  # a point untouched reaches only untouched nodes: its distances stay
    D = _distance_matrix(np.concatenate([new_of[old.row[keep]], dst]), np.concatenate([new_of[old.col[keep]], src]),
                         np.concatenate([old.data[keep], dist]), n)
    t1 = time.perf_counter()

    # the rows (nodes) a stale point supports, before or after: their shape functions anew
    redo = np.zeros(n, bool)
    redo[dst] = True
    rows_old = distinct(old.row[~keep])
    redo[new_of[rows_old][new_of[rows_old] >= 0]] = True
    redo[is_copy] = True
    rows = np.flatnonzero(redo)
    sub = D[rows]
    values = meshless.node_shape_functions(sub.indptr.astype(np.int64), sub.indices.astype(np.int64), sub.data,
                                           lay.X, lay.radius, lay.h_node, rows=rows)
    E_prev = previous.E.tocoo()
    e_keep = ~redo[np.maximum(new_of[E_prev.row], 0)] & (new_of[E_prev.row] >= 0)
    sub_coo = sub.tocoo()
    Emat = sparse.csr_matrix((np.concatenate([E_prev.data[e_keep], values]),
                              (np.concatenate([new_of[E_prev.row[e_keep]], rows[sub_coo.row]]),
                               np.concatenate([new_of[E_prev.col[e_keep]], sub_coo.col]))), shape=(n, n))
    Emat.sort_indices()

    # the Gauss points of elements with a node whose distances changed: their terms of K and M anew
    changed = np.flatnonzero(redo[lay.hexes].any(axis=1))
    fresh = _gauss(lay, D, changed)
    gauss = fresh if changed.size == elems.size else _spliced(previous.gauss, fresh, changed, new_of, elems.size)
    t2 = time.perf_counter()
    # K's and M's rows change at the nodes those Gauss points support, before or after; every other row sums
    # the same Gauss points' terms as before
    supported = np.zeros(n, bool)
    supported[_gauss_of(gauss, changed)[1]] = True
    before = new_of[_gauss_of(previous.gauss, changed)[1]]
    supported[before[before >= 0]] = True
    supported[is_copy] = True
    rows = np.flatnonzero(supported)
    if rows.size > n // 2:  # most of it: splicing would cost more than it saves
        K, Mv = _assemble(model, lay.hexes, lay.X, lay.mat, *gauss, n)
    else:
        K_rows, M_rows = _assemble(model, lay.hexes, lay.X, lay.mat, *gauss, n, rows=rows)
        K = _spliced_rows(previous.K, parent_of, rows, K_rows, new_of)
        Mv = previous.M[parent_of]
        Mv[rows] = M_rows
    t3 = time.perf_counter()
    return Overlap(elements=elems, nodes=lay.g_nodes.astype(np.int32), boundary=lay.boundary,
                   interface=lay.interface, m=lay.m, radius=lay.radius, E=Emat, K=K, M=Mv,
                   supports_per_point=int(gauss[0][-1]) / (8 * len(elems)),
                   seconds={"distances": t1 - t0, "shape_functions": t2 - t1, "assembly": t3 - t2,
                            "points_redone": int(sources.size), "elements_redone": int(changed.size),
                            "rows_redone": int(rows.size)},
                   hexes=lay.hexes, h=lay.h_node, distances=D, gauss=gauss)


def _gauss_of(gauss: tuple, elements: np.ndarray) -> tuple:
    """The Gauss-point data of ``elements`` alone (gp_ptr re-based)."""
    gp_ptr, support, phi, dphi = gauss
    gps = (8 * elements[:, None] + np.arange(8)[None]).reshape(-1)
    counts = gp_ptr[gps + 1] - gp_ptr[gps]
    at = concatenated_ranges(gp_ptr[gps], counts)
    return np.concatenate([[0], np.cumsum(counts)]).astype(gp_ptr.dtype), support[at], phi[at], dphi[at]


def _spliced(old: tuple, fresh: tuple, changed: np.ndarray, new_of: np.ndarray, n_elements: int) -> tuple:
    """All elements' Gauss-point data: the old data (supports renumbered) except ``changed``'s, from ``fresh``."""
    gp_ptr, support, phi, dphi = old
    counts = np.diff(gp_ptr).reshape(n_elements, 8)
    new_counts = counts.copy()
    new_counts[changed] = np.diff(fresh[0]).reshape(-1, 8)
    ptr = np.concatenate([[0], np.cumsum(new_counts.reshape(-1))]).astype(gp_ptr.dtype)
    out_support = np.empty(ptr[-1], support.dtype)
    out_phi = np.empty(ptr[-1])
    out_dphi = np.empty((ptr[-1], 3))
    is_changed = np.zeros(n_elements, bool)
    is_changed[changed] = True
    same = np.flatnonzero(~is_changed)
    for ids, (p, s, f, df), renumber in (
            (same, _gauss_of(old, same), True), (changed, fresh, False)):
        gps = (8 * ids[:, None] + np.arange(8)[None]).reshape(-1)
        cnt = np.diff(p)
        at = concatenated_ranges(ptr[gps], cnt)
        out_support[at] = new_of[s] if renumber else s
        out_phi[at] = f
        out_dphi[at] = df
    return ptr, out_support, out_phi, out_dphi


def _spliced_rows(K_old: sparse.csr_matrix, parent_of: np.ndarray, rows: np.ndarray, K_rows: sparse.csr_matrix,
                  new_of: np.ndarray) -> sparse.csr_matrix:
    """The (3n, 3n) K whose node rows ``rows`` are ``K_rows`` (3R, 3n) and whose other node rows I are K_old's
    rows of parent_of[I], their columns renumbered by ``new_of`` (node ids; none of them gone)."""
    n = parent_of.size
    slot = np.full(n, -1, np.int64)
    slot[rows] = np.arange(rows.size)
    K_old, K_rows = K_old.tocsr(), K_rows.tocsr()
    # each new row's length: K_rows' where replaced, else its old row's (no row replaced: a cut the overlap's
    # points did not see, K_rows empty)
    replaced = np.repeat(slot >= 0, 3)
    length = np.diff(K_old.indptr)[(3 * parent_of[:, None] + np.arange(3)).reshape(-1)]
    length[replaced] = np.diff(K_rows.indptr)[(3 * slot[slot >= 0][:, None] + np.arange(3)).reshape(-1)]
    indptr = np.concatenate([[0], np.cumsum(length)]).astype(np.int64)
    indices, data = meshless.spliced_block_rows(K_old.indptr.astype(np.int64), K_old.indices, K_old.data,
                                                K_rows.indptr.astype(np.int64), K_rows.indices, K_rows.data,
                                                parent_of.astype(np.int64), slot, new_of.astype(np.int64), indptr)
    return sparse.csr_matrix((data, indices, indptr), shape=(3 * n, 3 * n))


def _assemble(model, hexes, X, mat, gp_ptr, support, phi, dphi, n, rows=None):
    """EFG stiffness sum_q B_q^T C_q B_q w_q (3n, 3n) and row-sum lumped mass (n,) on the background hexes;
    ``rows``: only these nodes' rows (3R, 3n) and masses (R,)."""
    pts, wts = hex8.gauss_2x2x2()
    dN = hex8.shape_gradients_reference(pts)  # (8 q, 8 a, 3)
    J = np.einsum("eai,qak->eqik", X[hexes], dN)
    wq = (wts[None, :] * np.linalg.det(J)).reshape(-1)  # (8B,) in Gauss point order
    lame = np.array([hex8.lame_parameters(mt.E, mt.nu) for mt in model.materials])
    rho = np.array([mt.density for mt in model.materials])
    per_q = np.repeat(mat, 8)
    indptr, cols, blocks, Mv = meshless.efg_stiffness(gp_ptr, support, phi, dphi, wq, lame[per_q, 0],
                                                      lame[per_q, 1], rho[per_q], n, rows=rows)
    K = sparse.bsr_matrix((blocks, cols, indptr), shape=(3 * (n if rows is None else len(rows)), 3 * n)).tocsr()
    return K, Mv
