"""Cutting the hexahedral mesh along a blade's swept surface (paper Sections 3 and 4.4), on the host (NumPy/SciPy).

A cut separates faces shared by two elements. A face is cut when the segment between the two elements' centres
crosses the swept surface. The centres are taken in the current, deformed configuration, so the body is cut
as it is deformed. The edit itself (which faces, which nodes) is made in the rest configuration's topology,
as Seiler et al. (2011) recommend for robustness.

After the faces are separated, each node is cloned once per connected group of its incident elements that
the cut separates (the paper's ghost vertices). Two elements at a node are in one group when a chain of uncut
faces through that node joins them. A node where elements met only by an edge or a corner before the cut (a
one-voxel diagonal contact) keeps that joint: only groups the cut splits get clones. Clones are appended
(``node_parent`` maps every new node to the node it came from) and inherit its position and motion. The
element count does not change, so every element keeps its mass and each label's mass is conserved exactly.

Only faces between two elements of one size are separated: an octree's coarse elements must first be refined
to level 0 where the blade passes. :func:`find_cut` reports the coarse elements the surface crosses
(``coarse_crossed``) so the caller can refine them (simulate.refinement) or refuse.

:func:`check_topology` is the validator the tests run after every cut.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from simulate import hex8
from simulate.boundary import HEX_FACES
from simulate.index_ranges import any_flagged, concatenated_ranges, distinct, distinct_rows, sorted_rows, unique_rows
from simulate.model import Constraints, HexMesh, Model


@dataclass(frozen=True, eq=False)
class FacePairs:
    """The faces two elements share, found by their four node ids."""

    elements: np.ndarray  #: (F, 2) int64 the two elements of each shared face
    corners: np.ndarray  #: (F, 4, 2) int8 local corner of each of the face's nodes in either element
    nodes: np.ndarray  #: (F, 4) int64 the face's node ids
    overshared: np.ndarray  #: (K,) int64 ids of faces (as sorted node quads) shared by more than two elements


def shared_faces(hexes: np.ndarray) -> FacePairs:
    """Every face two elements share (identical node quads); faces of more than two elements are reported."""
    hexes = np.asarray(hexes, np.int64)
    quads = hexes[:, HEX_FACES].reshape(-1, 4)  # (6E, 4) element-major
    order, new = sorted_rows(np.sort(quads, axis=1))
    # runs of equal quads: length 2 is a shared face; 3 or more is a broken mesh
    starts = np.flatnonzero(new)
    lengths = np.diff(np.concatenate([starts, [order.size]]))
    pairs = starts[lengths == 2]
    a, b = order[pairs], order[pairs + 1]
    ea, eb = a // 6, b // 6
    fa, fb = a % 6, b % 6
    nodes = quads[a]  # (F, 4) in element a's face order
    # each face node's corner in element b: its place in b's quad
    place = np.argmax(quads[b][:, None, :] == nodes[:, :, None], axis=2)
    cb = np.take_along_axis(HEX_FACES[fb], place, axis=1)
    ca = HEX_FACES[fa]
    corners = np.stack([ca, cb], axis=2).astype(np.int8)  # 0..7: an eighth of the bytes a cut's update moves
    return FacePairs(np.stack([ea, eb], axis=1), corners, nodes, starts[lengths > 2])


def shared_faces_after_cut(faces: FacePairs, hexes: np.ndarray, cloned: np.ndarray,
                           n_nodes: int | None = None) -> FacePairs:
    """:func:`shared_faces` of the cut mesh ``hexes`` from ``faces``, the uncut one's (same elements, nodes cloned):
    a cut only separates, so the shared faces are those of before whose two elements still name the same four
    nodes, in the order a fresh :func:`shared_faces` gives (their quads sorted anew: clone numbering downstream
    follows it, and a resumed run starts from a fresh one).

    ``cloned``: the nodes the cut cloned (Cloning.node_parent past the old nodes); ``n_nodes``: the cut mesh's node
    count, where the caller has it (else read off the faces, a pass over them). Only faces with one of them can
    have changed; the others keep their place, and the changed ones that stay shared are merged in by binary
    search: the work follows the cut (at 1M elements 0.3-0.6 s against 1.2-1.6 s for re-sorting every face,
    benchmarks/RESULTS.md, "The cut update's host parts follow the cut")."""
    hexes = np.asarray(hexes)  # as given (int32 from a cut): a copy in int64 would be a pass over the body
    if faces.overshared.size:
        return shared_faces(hexes)  # a broken mesh: report it as a fresh search would
    ea, eb = faces.elements[:, 0], faces.elements[:, 1]
    if n_nodes is None:
        n_nodes = int(max(faces.nodes.max(initial=-1), np.max(cloned, initial=-1))) + 1
    is_cloned = np.zeros(int(n_nodes), bool)
    is_cloned[np.asarray(cloned, np.int64)] = True
    touched = np.flatnonzero(any_flagged(is_cloned, faces.nodes))
    qa = hexes[ea[touched, None], faces.corners[touched, :, 0]]
    qb = hexes[eb[touched, None], faces.corners[touched, :, 1]]
    shared = np.all(qa == qb, axis=1)
    moved = shared & np.any(qa != faces.nodes[touched], axis=1)  # still shared, with a clone's id: re-sorted
    # the faces that leave their place (cut apart, or moved by a clone's id), ascending as ``touched``; the others
    # stay in sorted order (their quads did not change). The staying face of stay-index q is face q + (how many
    # leave before it): ``_staying`` finds it without listing every staying face
    left = touched[~shared | moved]
    before_stay = left - np.arange(left.size)  # the stay-index of the face after each one that leaves
    n_stay = faces.nodes.shape[0] - left.size
    m_faces, m_quads = touched[moved], qa[moved]
    m_sorted = np.sort(m_quads, axis=1)
    by_quad = np.lexsort(m_sorted.T[::-1])
    m_faces, m_quads, m_sorted = m_faces[by_quad], m_quads[by_quad], m_sorted[by_quad]
    # where each moved face goes among the staying ones: the first staying face whose sorted quad is not smaller
    lo, hi = np.zeros(m_faces.size, np.int64), np.full(m_faces.size, n_stay, np.int64)
    while np.any(lo < hi):
        mid = (lo + hi) // 2
        probe = np.sort(faces.nodes[_staying(np.minimum(mid, n_stay - 1), before_stay)], axis=1)
        smaller = _rows_less(probe, m_sorted) & (lo < hi)
        lo, hi = np.where(smaller, mid + 1, lo), np.where(smaller | (lo >= hi), hi, mid)
    # the staying faces are runs of the arrays before, between the faces that leave and the places the moved ones
    # go: copied run by run (a few thousand slices), not gathered row by row over every face (at 1M elements
    # the three arrays are 170 MB: its three row gathers were 79 ms of a cut's update on an H200 host)
    at = _staying(lo, before_stay)  # n_stay: the end
    m_faces_rows = (np.take(faces.elements, m_faces, axis=0), np.take(faces.corners, m_faces, axis=0), m_quads)
    pieces = ([], [], [])
    start = 0
    for point, kind, i in sorted([(int(x), 0, i) for i, x in enumerate(at)] + [(int(x), 1, -1) for x in left]):
        for piece, array in zip(pieces, (faces.elements, faces.corners, faces.nodes), strict=True):
            piece.append(array[start:point])
        if kind == 0:  # a moved face lands before the staying face ``point`` (at its quad's place)
            for piece, rows in zip(pieces, m_faces_rows, strict=True):
                piece.append(rows[i:i + 1])
            start = point
        else:  # the face ``point`` leaves
            start = point + 1
    for piece, array in zip(pieces, (faces.elements, faces.corners, faces.nodes), strict=True):
        piece.append(array[start:])
    elements, corners, nodes = (np.concatenate(piece, axis=0) for piece in pieces)
    return FacePairs(elements, corners, nodes, faces.overshared)


def _staying(q: np.ndarray, before_stay: np.ndarray) -> np.ndarray:
    """The face index of the staying faces of stay-indices ``q`` (shared_faces_after_cut's ``before_stay``)."""
    return q + np.searchsorted(before_stay, q, side="right")


def _rows_less(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K,) bool: row a[i] comes before row b[i] lexicographically."""
    differ = a != b
    first = np.argmax(differ, axis=1)
    pick = np.arange(a.shape[0])
    return differ.any(axis=1) & (a[pick, first] < b[pick, first])


def _segments_cross_triangles(p: np.ndarray, q: np.ndarray, triangles: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """(S,) bool: segment p->q crosses at least one triangle (Moller-Trumbore); a segment through a triangle's
    edge counts (else a cut could slip between two triangles of one surface)."""
    hit = np.zeros(p.shape[0], bool)
    if p.shape[0] == 0 or triangles.shape[0] == 0:
        return hit
    d = q - p
    lo, hi = np.minimum(p, q), np.maximum(p, q)
    for tri in triangles:
        t_lo, t_hi = tri.min(axis=0), tri.max(axis=0)
        cand = np.flatnonzero(np.all(hi >= t_lo, axis=1) & np.all(lo <= t_hi, axis=1) & ~hit)
        if cand.size == 0:
            continue
        e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
        dc = d[cand]
        h = np.cross(dc, e2)
        a = h @ e1
        scale = np.linalg.norm(dc, axis=1) * np.linalg.norm(e1) * np.linalg.norm(e2)
        ok = np.abs(a) > eps * np.maximum(scale, 1e-300)  # segment not parallel to the triangle
        f = np.where(ok, 1.0 / np.where(ok, a, 1.0), 0.0)
        s = p[cand] - tri[0]
        u = f * np.einsum("ij,ij->i", s, h)
        qv = np.cross(s, e1)
        v = f * np.einsum("ij,ij->i", dc, qv)
        t = f * (qv @ e2)
        tol = 1e-12
        # the segment's parameter half-open, [0, 1): a surface through an element's centre cuts one of its faces
        inside = ok & (u >= -tol) & (v >= -tol) & (u + v <= 1.0 + tol) & (t >= -tol) & (t < 1.0 - tol)
        hit[cand[inside]] = True
    return hit


@dataclass(frozen=True, eq=False)
class CutFaces:
    """What a swept surface separates in one mesh."""

    faces: FacePairs  #: the mesh's shared faces
    cut: np.ndarray  #: (F,) bool the faces the surface crosses
    coarse_crossed: np.ndarray  #: (K,) int64 elements above level 0 the surface crosses (to refine first)

    @property
    def n_cut(self) -> int:
        return int(self.cut.sum())


def element_centres(mesh: HexMesh, u: np.ndarray | None = None) -> np.ndarray:
    """(E, 3) centres of the elements, displaced by ``u`` (N, 3) when given."""
    return _centres(mesh.nodes if u is None else mesh.nodes + u, mesh.hexes)


def _centres(x: np.ndarray, hexes: np.ndarray) -> np.ndarray:
    """(E, 3) mean of each element's corner positions ``x`` (N, 3)."""
    # corner by corner, in mean()'s order (the same bits): 0.15 s at 1M elements, 0.33-0.43 s gathering (E, 8, 3)
    corners = np.ascontiguousarray(np.asarray(hexes).T)
    c = x[corners[0]].copy()
    for k in range(1, corners.shape[0]):
        c += x[corners[k]]
    return c / corners.shape[0]


def find_cut(mesh: HexMesh, triangles: np.ndarray, u: np.ndarray | None = None,
             faces: FacePairs | None = None, coarse_pairs: np.ndarray | None = None,
             centres: np.ndarray | None = None) -> CutFaces:
    """The faces of ``mesh`` that the surface ``triangles`` (T, 3, 3), world coordinates, separates, with the body
    displaced by ``u``: a face is cut when the segment joining its two elements' centres crosses the surface.

    A coarse element is crossed (to be refined first) when the surface passes between its centre and a corner,
    or crosses the segment to a face neighbour's centre (``coarse_pairs``: the face-adjacent pairs with a coarse
    member, simulate.refinement.coarse_neighbour_pairs), where a cut is due that its size does not allow.
    ``centres``: the elements' centres displaced by ``u`` (:func:`element_centres`), where the caller has them (a
    simulation makes them on the device)."""
    faces = shared_faces(mesh.hexes) if faces is None else faces
    tri = np.asarray(triangles, np.float64).reshape(-1, 3, 3)
    c = _centres(mesh.nodes if u is None else mesh.nodes + u, mesh.hexes) if centres is None else centres
    level = np.asarray(mesh.level)
    ea, eb = faces.elements[:, 0], faces.elements[:, 1]
    cut = np.zeros(ea.shape[0], bool)
    if tri.shape[0] == 0:
        return CutFaces(faces, cut, np.zeros(0, np.int64))
    # only the dual edges inside the sweep's bounds are tested against its triangles, one by one
    t_lo, t_hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
    bits = _side_bits(c, t_lo, t_hi)
    idx = np.flatnonzero(_boxes_meet(bits, ea, eb))
    idx = idx[(level[ea[idx]] == 0) & (level[eb[idx]] == 0)]  # level 0 both: read where the sweep's box is only
    cut[idx] = _segments_cross_triangles(c[ea[idx]], c[eb[idx]], tri)
    # a coarse element is crossed when the surface passes between its centre and one of its corners
    coarse = np.flatnonzero(level > 0)
    x = mesh.nodes if u is None or not coarse.size else mesh.nodes + u  # (the corners of coarse elements only)
    if coarse.size:  # a coarse element whose box (its centre to its corners) reaches into the sweep's bounds
        corners = x[mesh.hexes[coarse]]
        reach = np.all(corners.max(axis=1) >= t_lo, axis=1) & np.all(corners.min(axis=1) <= t_hi, axis=1)
        coarse = coarse[reach]
    crossed = np.zeros(coarse.size, bool)
    if coarse.size:
        for corner in range(8):
            crossed |= _segments_cross_triangles(c[coarse], x[mesh.hexes[coarse, corner]], tri)
    found = [coarse[crossed]]
    if coarse_pairs is not None and len(coarse_pairs):
        pa, pb = np.asarray(coarse_pairs)[:, 0], np.asarray(coarse_pairs)[:, 1]
        near = np.flatnonzero(_boxes_meet(bits, pa, pb))
        hit = near[_segments_cross_triangles(c[pa[near]], c[pb[near]], tri)]
        both = np.concatenate([pa[hit], pb[hit]])
        found.append(both[level[both] > 0])
    return CutFaces(faces, cut, distinct(np.concatenate(found)).astype(np.int64))


def _side_bits(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(P,) uint8: bit d set where points[:, d] >= lo[d], bit 3 + d where points[:, d] <= hi[d]."""
    bits = np.zeros(points.shape[0], np.uint8)
    for d in range(3):
        bits |= (points[:, d] >= lo[d]).astype(np.uint8) << d
        bits |= (points[:, d] <= hi[d]).astype(np.uint8) << (3 + d)
    return bits


def _boxes_meet(bits: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The box of the segment from point a to point b meets the box [lo, hi] of :func:`_side_bits`: in every axis
    one end is above lo and one below hi. Two byte gathers per segment, not two of its coordinates."""
    return (bits[a] | bits[b]) == 63


@dataclass(frozen=True, eq=False)
class Cloning:
    """The new connectivity after separating faces: clones appended to the nodes."""

    hexes: np.ndarray  #: (E, 8) int32 the elements on the grown node list
    node_parent: np.ndarray  #: (N_new,) int64 the node each node came from (identity over the old ones)
    nodes: np.ndarray  #: (C,) int64 the nodes the cut could separate (those of its faces), the only ones looked at
    groups_before: np.ndarray  #: (C,) int64 their face-connected groups of incident elements before the cut
    groups_after: np.ndarray  #: (C,) int64 the same across uncut faces only (= the node's copies after)
    #: (I,) int64 ascending flat positions (8 element + corner) of every incidence of those nodes: where the
    #: connectivity may have changed (the rest of ``hexes`` is the uncut one)
    corners: np.ndarray

    @property
    def n_old(self) -> int:
        return int(self.node_parent.size - self.n_clones)

    @property
    def n_clones(self) -> int:
        return int((self.groups_after - self.groups_before).sum())


def clone_nodes(hexes: np.ndarray, n_nodes: int, cut: CutFaces) -> Cloning:
    """Clone each node once per group of its incident elements that the cut faces separate.

    Only the nodes of cut faces can be separated, so only their incidences, in the elements around them, are
    grouped (the work follows the cut, not the body)."""
    given = np.asarray(hexes)
    hexes = given  # read as given; only the few rows looked at are widened
    faces = cut.faces
    cand = distinct(faces.nodes[cut.cut])
    is_cand = np.zeros(n_nodes, bool)
    is_cand[cand] = True
    elems = np.flatnonzero(any_flagged(is_cand, hexes))
    # the incidences (element, corner) at candidate nodes, numbered 0..I-1
    e_loc, corner = np.nonzero(is_cand[hexes[elems]])
    inc_elem = elems[e_loc]
    node_of = hexes[inc_elem, corner].astype(np.int64)
    slot = np.full((elems.size, 8), -1, np.int64)
    slot[e_loc, corner] = np.arange(e_loc.size)
    # the shared faces among those elements join their incidences at candidate nodes (found by byte flags: two
    # gathers of int64 positions over every face were most of this function at 1M elements)
    ea, eb = faces.elements[:, 0], faces.elements[:, 1]
    is_near = np.zeros(hexes.shape[0], bool)
    is_near[elems] = True
    near = np.flatnonzero(is_near[ea] & is_near[eb])
    # (F', 4), -1 at non-candidate nodes; an element's row in ``slot`` is its place among ``elems`` (ascending)
    a = slot[np.searchsorted(elems, ea[near])[:, None], faces.corners[near, :, 0]]
    b = slot[np.searchsorted(elems, eb[near])[:, None], faces.corners[near, :, 1]]
    kept = ~cut.cut[near]

    def groups(select: np.ndarray) -> np.ndarray:
        x, y = a[select].reshape(-1), b[select].reshape(-1)
        ok = x >= 0  # a face's node is a candidate in both elements or in neither
        g = sparse.coo_matrix((np.ones(int(ok.sum())), (x[ok], y[ok])), shape=(e_loc.size, e_loc.size))
        return csgraph.connected_components(g, directed=False)[1]

    before = groups(np.ones(near.size, bool))
    after = groups(kept)
    # distinct (node, before-group, after-group) triples; the first after-group of each (node, before-group)
    # keeps the node's id (a pre-existing edge or corner joint stays one node), the others become clones
    triples = distinct_rows(np.stack([node_of, before, after], axis=1))
    first_of_pair = np.concatenate([[True], np.any(triples[1:, :2] != triples[:-1, :2], axis=1)])
    clone_rows = np.flatnonzero(~first_of_pair)
    new_id = triples[:, 0].copy()
    new_id[clone_rows] = n_nodes + np.arange(clone_rows.size)
    new_hexes = given.astype(np.int32)  # a copy, made once in the dtype it is returned in
    new_hexes[inc_elem, corner] = new_id[_row_lookup(triples, np.stack([node_of, before, after], axis=1))]
    node_parent = np.concatenate([np.arange(n_nodes), triples[clone_rows, 0]]).astype(np.int64)
    pairs = distinct_rows(np.stack([node_of, before], axis=1))
    where = np.searchsorted(cand, pairs[:, 0])
    n_before = np.bincount(where, minlength=cand.size)
    n_after = np.bincount(np.searchsorted(cand, triples[:, 0]), minlength=cand.size)
    return Cloning(new_hexes, node_parent, cand.astype(np.int64), n_before, n_after,
                   (8 * inc_elem + corner).astype(np.int64))


def pairs_in(pairs: np.ndarray, table: np.ndarray) -> np.ndarray:
    """(P,) bool: each unordered pair of ``pairs`` (P, 2) of non-negative ints is one of ``table`` (T, 2)."""
    pairs, table = np.asarray(pairs, np.int64), np.asarray(table, np.int64)
    found = np.zeros(len(pairs), bool)
    if len(table) == 0 or len(pairs) == 0:
        return found
    # only pairs with a member in the table can be in it: a byte lookup first, the sort for those alone
    width = int(max(pairs.max(), table.max())) + 1
    listed = np.zeros(width, bool)
    listed[table.reshape(-1)] = True
    maybe = np.flatnonzero(listed[pairs[:, 0]] & listed[pairs[:, 1]])
    p, t = np.sort(pairs[maybe], axis=1), np.sort(table, axis=1)
    found[maybe] = np.isin(p[:, 0] * width + p[:, 1], t[:, 0] * width + t[:, 1])
    return found


def _row_lookup(table: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Index in ``table`` (sorted unique rows) of each row of ``rows`` (all present)."""
    if table.shape[0] == 0:
        return np.zeros(0, np.int64)
    dims = table.max(axis=0) + 1
    key_t = np.ravel_multi_index(table.T, dims)
    key_r = np.ravel_multi_index(rows.T, dims)
    return np.searchsorted(key_t, key_r)


def cut_model(model: Model, cloning: Cloning) -> Model:
    """The model on the cloned connectivity: clones at their parents' rest positions and lattice points. Its
    lumped mass is ``model``'s but at the cloned nodes and their parents, summed anew there from their
    incidences, in the order a whole sum takes them (bit for bit that sum; every label's total is kept)."""
    cut = copied_model(model, cloning.hexes, cloning.node_parent)
    cut.keep_lumped_mass(_lumped_mass_after_cut(model, cloning))
    return cut


def _lumped_mass_after_cut(model: Model, cloning: Cloning) -> np.ndarray:
    n_old = cloning.n_old
    mass = np.concatenate([model.lumped_mass(), np.zeros(cloning.n_clones)])
    resummed = np.concatenate([distinct(cloning.node_parent[n_old:]), np.arange(n_old, mass.size)])
    renamed = np.zeros(mass.size, bool)
    renamed[resummed] = True
    # the parents' and clones' incidences, all among the cut nodes' (in ascending flat order: Model.lumped_mass's)
    ids = np.take(cloning.hexes.reshape(-1), cloning.corners)
    at = renamed[ids]
    mass[resummed] = 0.0
    np.add.at(mass, ids[at], model.corner_masses(cloning.corners[at] // 8))
    return mass


def copied_model(model: Model, hexes: np.ndarray, origin: np.ndarray) -> Model:
    """``model`` with the connectivity ``hexes`` over copies of its nodes: node i of the result is node
    ``origin[i]`` of ``model`` (its rest position and lattice point); a resumed cutting run rebuilds its cut
    model so from its checkpoint."""
    mesh = model.mesh
    origin = np.asarray(origin, np.int64)
    n = mesh.n_nodes
    # a cut's origin starts with the old nodes: those rows are copied in one block and only the copies gathered (a
    # gather over every node was 20-40 ms at 1M); a resume's may be any map
    kept = n if origin.size >= n and np.array_equal(origin[:n], np.arange(n)) else 0

    def copied(x):
        return np.concatenate([x[:kept], x[origin[kept:]]])

    new_mesh = dataclasses.replace(mesh, nodes=copied(mesh.nodes), hexes=np.asarray(hexes, np.int32),
                                   node_grid_index=copied(mesh.node_grid_index))
    return dataclasses.replace(model, mesh=new_mesh, constraints=constraints_of_copies(model.constraints, origin))


def constraints_of_copies(constraints: Constraints, origin: np.ndarray) -> Constraints:
    """``constraints`` with a row for every copy of a hanging node (origin[i] != i, origin the identity over the
    nodes copied): the copy takes its original's row, the same masters and weights. A cut separates level-0
    elements only, so a hanging node's copies all lie on the coarse face or edge that constrains it, glued to it
    as the original is; its masters, corners of that coarse element, stay one node (joined through it)."""
    origin = np.asarray(origin, np.int64)
    copies = np.flatnonzero(origin != np.arange(origin.size))
    if constraints.count == 0 or copies.size == 0:
        return constraints
    row_of = np.full(int(max(origin.max(), constraints.node.max())) + 1, -1, np.int64)
    row_of[constraints.node] = np.arange(constraints.count)
    copies = copies[row_of[origin[copies]] >= 0]
    if copies.size == 0:
        return constraints
    rows = row_of[origin[copies]]
    start, count = constraints.row_ptr[rows].astype(np.int64), np.diff(constraints.row_ptr)[rows].astype(np.int64)
    at = concatenated_ranges(start, count)
    return Constraints(node=np.concatenate([constraints.node, copies]).astype(np.int32),
                       row_ptr=np.concatenate([constraints.row_ptr, constraints.row_ptr[-1] + np.cumsum(count)])
                       .astype(np.int32),
                       master=np.concatenate([constraints.master, constraints.master[at]]).astype(np.int32),
                       weight=np.concatenate([constraints.weight, constraints.weight[at]]))


def crack_faces(original_hexes: np.ndarray, hexes: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(C, 4) the crack's faces in a cut mesh, outward ordered, both sides: the faces of ``hexes`` on the
    surface whose nodes' origins (``origin``: the node of the uncut mesh each node copies) make a face two
    elements of ``original_hexes`` shared."""
    from simulate.boundary import boundary_faces

    surface = boundary_faces(np.asarray(hexes, np.int64))
    inner = np.sort(shared_faces(original_hexes).nodes, axis=1)
    if surface.shape[0] == 0 or inner.shape[0] == 0:
        return np.zeros((0, 4), np.int64)
    mapped = np.sort(np.asarray(origin, np.int64)[surface], axis=1)
    both = np.concatenate([inner, mapped])
    dims = both.max(axis=0) + 1
    was_inner = np.isin(np.ravel_multi_index(mapped.T, dims), np.ravel_multi_index(inner.T, dims))
    return surface[was_inner]


def crack_faces_on_lattice(hexes: np.ndarray, node_grid_index: np.ndarray) -> np.ndarray:
    """(C, 4) the crack's faces in a cut mesh, outward ordered, both sides: the faces on the surface whose
    lattice points make the face of another one on the surface (in a mesh the cuts have not opened, faces at
    one lattice quad share their nodes; refined meshes have no node of the uncut one to compare with)."""
    from simulate.boundary import boundary_faces

    surface = boundary_faces(np.asarray(hexes, np.int64))
    if surface.shape[0] == 0:
        return np.zeros((0, 4), np.int64)
    grid = np.asarray(node_grid_index, np.int64)
    dims = grid.max(axis=0) + 1
    point = np.ravel_multi_index(grid.T, dims)
    _, inverse = unique_rows(np.sort(point[surface], axis=1))
    return surface[np.bincount(inverse)[inverse] == 2]


def check_topology(model: Model, allowed_groups: np.ndarray | None = None, mass_before: dict | None = None,
                   rtol: float = 1e-12, cut_faces: np.ndarray | None = None) -> list[str]:
    """What is wrong with a (cut) model's topology; empty when nothing is.

    - every element has positive volume (its Jacobian at the 8 Gauss points);
    - no face is shared by more than two elements;
    - each node's incident elements are face-connected across its shared faces, except that a node may keep
      ``allowed_groups[i]`` groups (the joints by an edge or corner its parent had; default 1 for all);
    - clone counts equal the groups the cut made: at each lattice point, the copies number one more than the
      face-connected groups of its elements (across shared faces) beyond those of the same elements with every
      lattice face shared (the joints, which stay on one node); ``cut_faces`` ((F, 2) element pairs, where given:
      the faces the blades cut): every face two elements share on the lattice but not by their nodes is one of
      them (no clone parts what no blade cut);
    - hanging-node constraints name existing, independent nodes, rows summing to 1, and the copies of a hanging
      node are hanging too;
    - the nodal masses the solver takes (``model.lumped_mass()``, redistributed at each cut) are the elements'
      row sums to ``rtol`` of the largest;
    - ``mass_before`` ({label: mass}): each label's mass is unchanged to ``rtol``."""
    mesh = model.mesh
    problems = []
    X = mesh.nodes[mesh.hexes]  # (E, 8, 3)
    pts, _ = hex8.gauss_2x2x2()
    detJ = np.linalg.det(np.einsum("eai,qak->eqik", X, hex8.shape_gradients_reference(pts)))
    bad = np.flatnonzero(detJ.min(axis=1) <= 0.0)
    if bad.size:
        problems.append(f"{bad.size} elements of non-positive volume (first {bad[0]})")
    faces = shared_faces(mesh.hexes)
    if faces.overshared.size:
        problems.append(f"{faces.overshared.size} faces shared by more than two elements")
    per_node = element_groups_per_node(model)
    allowed = np.ones(mesh.n_nodes, np.int64) if allowed_groups is None else np.asarray(allowed_groups)
    over = np.flatnonzero(per_node[:allowed.size] > allowed)
    if over.size:
        problems.append(f"{over.size} nodes join element groups no face connects (first node {over[0]}: "
                        f"{per_node[over[0]]} groups)")
    unused = np.flatnonzero(per_node == 0)
    if unused.size:
        problems.append(f"{unused.size} nodes belong to no element (first {unused[0]})")
    grid = np.asarray(mesh.node_grid_index, np.int64)
    _, point = np.unique(np.ravel_multi_index(grid.T, grid.max(axis=0) + 1), return_inverse=True)
    point = point.reshape(-1)
    on_lattice = point[np.asarray(mesh.hexes, np.int64)]  # the same elements, one node per lattice point
    lattice_faces = shared_faces(on_lattice)
    joints = _groups_per_node(on_lattice, int(point.max(initial=-1)) + 1, lattice_faces)
    copies = np.bincount(point, minlength=joints.size)
    made = np.bincount(point, per_node, minlength=joints.size) - joints  # the groups the cut parted
    wrong = np.flatnonzero(copies != 1 + made)
    if wrong.size:
        k = wrong[0]
        problems.append(f"{wrong.size} lattice points have more or fewer copies than the groups the cut parted "
                        f"account for (first node {np.flatnonzero(point == k)[0]}: {copies[k]} copies for "
                        f"{int(made[k])} groups parted)")
    if cut_faces is not None:
        walls = lattice_faces.elements[~pairs_in(lattice_faces.elements, faces.elements)]
        uncut = walls[~pairs_in(walls, np.asarray(cut_faces, np.int64).reshape(-1, 2))]
        if uncut.size:
            problems.append(f"{uncut.shape[0]} faces are parted that no blade cut (first elements "
                            f"{uncut[0, 0]}, {uncut[0, 1]})")
    nodal = np.zeros(mesh.n_nodes)
    np.add.at(nodal, np.asarray(mesh.hexes, np.int64).reshape(-1), np.repeat(model.corner_masses(), 8))
    kept = np.asarray(model.lumped_mass())
    if kept.shape != nodal.shape or np.max(np.abs(kept - nodal), initial=0.0) > rtol * np.max(nodal, initial=0.0):
        problems.append("the nodal masses are not the elements' row sums (mass lost or moved at a cut)")
    c = model.constraints
    if c.count:
        if c.node.max() >= mesh.n_nodes or c.master.max() >= mesh.n_nodes or min(c.node.min(), c.master.min()) < 0:
            problems.append("hanging-node constraints name nodes that do not exist")
        elif np.isin(c.master, c.node).any():
            problems.append("a hanging node is another hanging node's master")
        sums = np.add.reduceat(c.weight, c.row_ptr[:-1]) if c.weight.size else np.zeros(0)
        if sums.size and np.max(np.abs(sums - 1.0)) > 1e-12:
            problems.append("hanging-node rows do not sum to 1")
        # the copies of one lattice point are all hanging or none (a copy left free would open the coarse face)
        hanging = np.zeros(mesh.n_nodes, bool)
        hanging[c.node[c.node < mesh.n_nodes]] = True
        some = np.bincount(point, hanging, minlength=point.max() + 1)
        every = np.bincount(point, minlength=point.max() + 1)
        partly = np.flatnonzero((some > 0) & (some < every))
        if partly.size:
            problems.append(f"{partly.size} lattice points have hanging and free copies (first node "
                            f"{np.flatnonzero(point == partly[0])[0]})")
    if mass_before is not None:
        now = label_masses(model)
        for label, m in mass_before.items():
            if abs(now.get(label, 0.0) - m) > rtol * max(abs(m), 1e-300):
                problems.append(f"label {label}: mass {now.get(label, 0.0):.17g} instead of {m:.17g}")
    return problems


def label_masses(model: Model) -> dict[int, float]:
    """{label: mass} from the lumped nodal masses each label's elements give their nodes."""
    mesh = model.mesh
    rho = np.array([m.density for m in model.materials])[mesh.material]
    elem_mass = rho * model.reference_volume() * mesh.scale ** 3
    # what each element gives its 8 nodes, summed per label over the nodes (as the solver lumps it)
    out = {}
    for label in distinct(mesh.label):
        sel = mesh.label == label
        nodal = np.zeros(mesh.n_nodes)
        np.add.at(nodal, mesh.hexes[sel].reshape(-1), np.repeat(elem_mass[sel] / 8.0, 8))
        out[int(label)] = float(nodal.sum())
    return out


def _incidence_groups(hexes: np.ndarray, faces: FacePairs, keep: np.ndarray) -> np.ndarray:
    """(E * 8,) label of each (element, corner) incidence: joined across the shared faces ``keep`` selects."""
    E = hexes.shape[0]
    f = np.flatnonzero(keep)
    ea, eb = faces.elements[f, 0], faces.elements[f, 1]
    a = (ea[:, None] * 8 + faces.corners[f, :, 0]).reshape(-1)
    b = (eb[:, None] * 8 + faces.corners[f, :, 1]).reshape(-1)
    g = sparse.coo_matrix((np.ones(a.size), (a, b)), shape=(E * 8, E * 8))
    return csgraph.connected_components(g, directed=False)[1]


def element_groups_per_node(model: Model, faces: FacePairs | None = None) -> np.ndarray:
    """(N,) how many groups of face-connected elements meet at each node (1 but at edge and corner joints);
    ``faces``: the mesh's shared faces where the caller has them."""
    hexes = np.asarray(model.mesh.hexes, np.int64)
    return _groups_per_node(hexes, model.mesh.n_nodes, shared_faces(hexes) if faces is None else faces)


def _groups_per_node(hexes: np.ndarray, n_nodes: int, faces: FacePairs) -> np.ndarray:
    """(N,) the groups of elements face-connected across ``faces`` (shared faces of ``hexes``) at each node."""
    groups = _incidence_groups(hexes, faces, np.ones(faces.elements.shape[0], bool))
    # distinct (node, group) pairs as one int64 key each (np.unique over rows is ~13x slower at 68k elements)
    span = int(groups.max(initial=0)) + 1
    pairs = distinct(hexes.reshape(-1) * span + groups)
    return np.bincount(pairs // span, minlength=n_nodes)


def allowed_groups_after(cloning: Cloning, allowed_before: np.ndarray) -> np.ndarray:
    """(N_new,) the groups each node of the cut mesh may join (check_topology's ``allowed_groups``): as before
    for the nodes the cut did not reach; for the ones it reached, the joints they had before the cut (the first
    copy of each keeps its id); 1 for a clone (each clone is one group the cut made)."""
    out = np.ones(cloning.node_parent.size, np.int64)
    out[:cloning.n_old] = allowed_before
    out[cloning.nodes] = cloning.groups_before
    return out
