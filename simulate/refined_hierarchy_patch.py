"""The geometric multigrid hierarchy (simulate.multigrid) of a refined model patched from the one before, instead
of built anew.

A refinement (simulate.refinement) splits elements and numbers the mesh anew, and may be followed by a cut on the
refined mesh: :func:`patch_refined_hierarchy` finds each node's old node at its element's parent's corner, then
regroups, level by level, the old copies holding a split element as coarsening groups them (a large element's
copy gives way to the cells its children fill; see :func:`_refined_coarsening`), the copies and coarse nodes
keeping their ids. Level 1's operator is summed anew in the rows the refinement reached, and the levels below
are patched as after a cut (simulate.hierarchy_patch.patched_levels). The result spans the coarse spaces of the
hierarchy built anew (tests/test_hierarchy_patch.py).
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from simulate.hierarchy_patch import claim_order, node_dofs, nodes_of_dofs, patched_levels, patched_operator
from simulate.index_ranges import any_flagged, column_max, distinct, in_sorted, union
from simulate.octree import lattice_key
from simulate.row_patched import RowPatched, take_rows, whole
from simulate.multigrid import (COARSEST_NODES, CORNERS, Coarsening, Hierarchy, Lattice, RowChanges, _expand3,
                                _identity_rows, _trilinear, cell_keys, cell_pieces, corner_groups, rotation_map)


def patch_refined_hierarchy(previous: Hierarchy, element_parent: np.ndarray, constraints_before,
                            node_grid_index: np.ndarray, hexes: np.ndarray, material: np.ndarray,
                            scale: np.ndarray, K_elem: np.ndarray, mass: np.ndarray, dof_mask: np.ndarray,
                            constraints_matrix, c_mass: float, c_stiff: float, coarsest_nodes: int = COARSEST_NODES,
                            max_levels: int = 12) -> Hierarchy | None:
    """The hierarchy of a refined model (simulate.refinement.refine: elements split to level 0, the mesh
    numbered anew), cut after it or not, from ``previous``, its model's before, or None where it cannot be
    patched (the caller builds anew): a smoothed or rediscretised one, or one where a refinement joins what a cut
    had parted (a crack ending at a coarse element's face) and leaves a coarse node or copy whose id nothing new
    takes over (a join with new ones to take the ids over is patched).

    ``element_parent`` (E,): the old element each element lies in; ``constraints_before``: the old model's
    hanging-node matrix (None: none); the other arguments as simulate.multigrid.build_hierarchy takes them, of
    the refined model. A node is the old node at the same corner of its element's parent (:func:`_old_nodes`).

    Each level is regrouped where elements split (:func:`_refined_coarsening`): the cells of the split elements
    are split into their pieces as coarsening makes them, a large element's old copy giving way to the cells its
    children fill, and their corners grouped again with the copies that meet them; coarse nodes and copies keep
    their ids, new ones are appended. A level whose copies keep their boxes changes nothing below it. Level 1's
    operator is summed anew in the rows of the coarse nodes reached by an element that changed (split, or with a
    node whose weights, mask or constraint row changed), before or after; the levels below in the rows their
    transfers change (as after a cut). The fine level's transfer is made whole (the mesh is numbered anew)."""
    step, old_fine = previous.fine_coarsening, previous.fine_lattice
    if step is None or old_fine is None or previous.masked_transfers or any(previous.smoothing or ()):
        return None
    element_parent = np.asarray(element_parent, np.int64)
    fine = Lattice.of_mesh(node_grid_index, hexes)
    found = _old_nodes(old_fine, fine, element_parent)
    if found is None:
        return None
    node_source, joined = found
    refined = _refined_coarsening(step, old_fine, fine, element_parent, node_source, joined)
    if refined is None:
        return None
    new_step, copy_parent, coarse_source, coarse_changed, gone, reweighted, region = refined
    dof_mask = np.asarray(dof_mask, np.float64)
    C, C_old = _nontrivial(constraints_matrix), _nontrivial(constraints_before)
    P0 = (sparse.diags(dof_mask.reshape(-1)) @ _expand3(whole(new_step.weights))).tocsr()
    P0.eliminate_zeros()
    Q = _refined_operator_nodes(fine, old_fine, step, new_step, node_source, joined, element_parent, region,
                                reweighted, C, C_old, dof_mask, previous.fine_mask)
    Qd = node_dofs(Q)
    A1, A1_rows = patched_operator(previous.operators[0], RowPatched.of(P0, canonical=False), Qd, fine, new_step,
                                    material, scale, K_elem, mass, dof_mask, C, c_mass, c_stiff)
    levels = _RefinedLevels(step.coarse, copy_parent, coarse_source, coarse_changed, gone)
    prolongations, operators, weights, lower, coarsenings, operator_rows, weight_rows = patched_levels(
        previous, new_step.coarse, A1, Qd, levels.coarsened, coarsest_nodes, max_levels)
    rows = [nodes_of_dofs(A1_rows), *operator_rows]
    for l, A_old in enumerate(previous.operators[:len(rows)]):  # appended rows are made anew, whatever the patch
        if rows[l] is not None:
            rows[l] = union(rows[l], np.arange(A_old.shape[0] // 3, ((A1, *operators)[l]).shape[0] // 3))
    rot_rows, rot_elems = rotation_map(new_step)
    changes = RowChanges(previous.token, tuple(rows), (None, *weight_rows))  # the fine transfer made whole
    return Hierarchy((P0, *prolongations), (A1, *operators), rot_rows, rot_elems, (new_step.weights, *weights),
                     dof_mask, (0.0, *lower), fine_coarsening=new_step, fine_lattice=fine, coarsenings=coarsenings,
                     coarsest_before=(previous.operators[-1], *previous.coarsest), changes=changes)


class _RefinedLevels:
    """The coarse levels' regrouping after a refinement, level after level (for :func:`patched_levels`): each
    level's copies that changed are the split elements of the next."""

    def __init__(self, old_level: Lattice, copy_parent: np.ndarray, coarse_source: np.ndarray,
                 changed: np.ndarray, gone: np.ndarray):
        self.old_level, self.parent, self.source = old_level, copy_parent, coarse_source
        self.changed, self.gone = changed, gone

    def coarsened(self, old_step: Coarsening, level: Lattice):
        refined = _refined_coarsening(old_step, self.old_level, level, self.parent, self.source, self.changed,
                                      self.gone)
        if refined is None:
            return None
        step, self.parent, self.source, self.changed, self.gone, reweighted, _ = refined
        self.old_level = old_step.coarse
        return step, reweighted


def _old_nodes(old_fine: Lattice, fine: Lattice, element_parent: np.ndarray) -> np.ndarray | None:
    """(N,) the old node each node of a refined (and maybe then cut) lattice is (-1: new): the old node at the
    same corner of the element's parent, where the two lie at one lattice point (every corner of an element the
    refinement kept, the parent's corners among a split one's children); where a cut cloned it, its lowest copy
    (the others are new). Not the node a refinement's transfer keeps by a unit row (simulate.refinement): an old
    hanging node whose first element is a split one's child takes its masters' mean there. Also returns the
    nodes several old nodes meet in (copies a cut had made, joined again by the refinement: the lowest is its old
    node, and the others are gone). None: an old node at no node."""
    old_corners = old_fine.elements[element_parent]
    same = np.all(fine.node_index[fine.elements] == old_fine.node_index[old_corners], axis=2)
    pairs = distinct(old_corners[same].astype(np.int64) * fine.n_nodes + fine.elements[same])
    old, new = np.divmod(pairs, fine.n_nodes)
    if distinct(old).size != old_fine.n_nodes:
        return None
    lowest = np.unique(old, return_index=True)[1]  # by old node, then new: each old node's lowest new one
    old, new = old[lowest], new[lowest]
    by_new = np.lexsort((old, new))
    first = np.unique(new[by_new], return_index=True)[1]  # each new node's lowest old one
    source = np.full(fine.n_nodes, -1, np.int64)
    source[new[by_new][first]] = old[by_new][first]
    joined = np.bincount(new, minlength=fine.n_nodes) > 1
    return source, joined


def _nontrivial(C):
    """A hanging-node matrix, or None where it is the identity (no node hangs)."""
    if C is None or (C.nnz == C.shape[0] and _identity_rows(C).all()):
        return None
    return C


def _rows_moved(W, node_source: np.ndarray, n_columns: int) -> sparse.csr_matrix:
    """(N, n_columns) the rows of ``W`` at the new numbers of their nodes (``node_source``: each new row's old
    one, -1: empty)."""
    at = np.flatnonzero(node_source >= 0)
    taken = take_rows(W, node_source[at])
    lengths = np.zeros(node_source.size, np.int64)
    lengths[at] = np.diff(taken.indptr)
    indptr = np.concatenate([[0], np.cumsum(lengths)])
    return sparse.csr_matrix((taken.data, taken.indices, indptr), shape=(node_source.size, n_columns))


def _refined_coarsening(step: Coarsening, old_fine: Lattice, fine: Lattice, element_parent: np.ndarray,
                        node_source: np.ndarray, changed_nodes: np.ndarray | None = None,
                        gone_elements: np.ndarray | None = None):
    """(coarsening, copy_parent, coarse_source, coarse_changed, gone_copies, reweighted, region) of ``fine``, a
    refinement of ``step``'s fine lattice ``old_fine``: each element of ``fine`` lies in the box of its
    ``element_parent``, each node is the old node ``node_source`` names (-1: new); ``changed_nodes``: nodes that
    several old ones meet in; ``gone_elements``: old elements no element is any more (merged into others).

    Where elements split (a box that is not their parent's), hold a new or changed node, or their old copy lost
    an element, the old copies holding them are regrouped as :func:`simulate.multigrid.coarsen` groups (the
    cell's pieces, a large element alone); each piece takes the lowest old copy among its elements, the first
    piece of each old copy keeps that copy's id, and the other pieces take the ids of old copies left without
    a piece, then appended ones. The corners of the pieces and of every copy meeting them (through a fine node,
    or at one of their old coarse nodes) are grouped again: a group takes the lowest old coarse node among its
    corners (its old node at that lattice point, where its copy had one there), once; the other groups take the
    ids of old coarse nodes left without a group, then appended ones. Also returns each copy's old copy, each
    coarse node's old node (-1: new, or an id taken over), the coarse nodes several old ones met in, the old
    copies gone (their ids taken over), the fine nodes whose weights were made anew and the fine elements
    regrouped. None: an old copy or coarse node left without a successor and no new one to take its id (a pure
    merge, which would leave a hole)."""
    old, cell = step.coarse, step.cell
    n_copies_old, n1_old = old.elements.shape[0], old.n_nodes
    E = fine.elements.shape[0]
    old_copy = step.element_copy[element_parent]
    new_node = node_source < 0
    touched_node = new_node if changed_nodes is None else (new_node | changed_nodes)
    split = (fine.size != old_fine.size[element_parent]) | np.any(fine.origin != old_fine.origin[element_parent],
                                                                  axis=1)
    split |= any_flagged(touched_node, fine.elements)
    if gone_elements is not None:  # a coarse level (ids kept): its appended copies and ids taken over are new too
        split[old_fine.elements.shape[0]:] = True
        split[gone_elements[gone_elements < E]] = True
    small = fine.size < cell
    key = cell_keys(fine.origin, cell, small)
    identity = node_source.size >= old_fine.n_nodes and not new_node[:old_fine.n_nodes].any() and np.array_equal(
        node_source[:old_fine.n_nodes], np.arange(old_fine.n_nodes))
    W_before = RowPatched.of(step.weights, (fine.n_nodes, n1_old), canonical=False) if identity else \
        _rows_moved(step.weights, node_source, n1_old)
    in_copy = np.zeros(n_copies_old, bool)
    in_copy[old_copy[split]] = True
    if gone_elements is not None and gone_elements.size:  # an old copy that lost an element: its pieces change
        in_copy[step.element_copy[gone_elements]] = True
    if not in_copy.any():
        return (Coarsening(old, old_copy, W_before, cell, key), np.arange(n_copies_old), np.arange(n1_old),
                np.zeros(n1_old, bool), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(E, bool))
    # 1. the old copies holding a split element, regrouped into their pieces as coarsening makes them
    region = in_copy[old_copy]
    reg = np.flatnonzero(region)
    alone = np.where(small, key, key.max(initial=-1) + 1 + np.arange(E))  # a large element: a cell alone
    piece = cell_pieces(fine.elements[reg], alone[reg])
    n_pieces = int(piece.max()) + 1
    first = np.full(n_pieces, reg.size, np.int64)
    np.minimum.at(first, piece, np.arange(reg.size))
    piece_parent = np.full(n_pieces, n_copies_old, np.int64)
    np.minimum.at(piece_parent, piece, old_copy[reg])  # a piece across old copies (they were joined): the lowest
    by_first = np.argsort(first)
    keeps = np.zeros(n_pieces, bool)
    keeps[by_first[np.unique(piece_parent[by_first], return_index=True)[1]]] = True
    extra = by_first[~keeps[by_first]]
    vacated = np.flatnonzero(in_copy & ~np.isin(np.arange(n_copies_old), piece_parent[keeps]))
    if vacated.size > extra.size:
        return None  # old copies merged away and no new copy to take their ids
    piece_copy = np.empty(n_pieces, np.int64)
    piece_copy[keeps] = piece_parent[keeps]
    piece_copy[extra] = np.concatenate([vacated, n_copies_old + np.arange(extra.size - vacated.size)])
    n_copies = n_copies_old + extra.size - vacated.size
    e_first = reg[first]
    box_origin = np.where(small[e_first, None], fine.origin[e_first] // cell * cell, fine.origin[e_first])
    box_size = np.where(small[e_first], cell, fine.size[e_first])
    copy_origin = np.concatenate([old.origin, np.zeros((n_copies - n_copies_old, 3), np.int64)])
    copy_size = np.concatenate([old.size, np.zeros(n_copies - n_copies_old, np.int64)])
    copy_origin[piece_copy], copy_size[piece_copy] = box_origin, box_size
    element_copy = old_copy.copy()
    element_copy[reg] = piece_copy[piece]

    # 2. the corners to group again: the pieces' (the old coarse node there of one of the piece's old copies,
    # where one had a corner there), and every corner of the copies that meet them
    point = box_origin[:, None, :] + CORNERS[None] * box_size[:, None, None]  # (pieces, 8, 3)
    dims = np.maximum(column_max(old.node_index), column_max(point.reshape(-1, 3))) + 1
    held = distinct(piece * n_copies_old + old_copy[reg])  # (piece, old copy) pairs
    h_piece, h_copy = np.divmod(held, n_copies_old)
    h_node = old.elements[h_copy].reshape(-1)
    h_key = np.repeat(h_piece, 8) * int(np.prod(dims)) + lattice_key(old.node_index[h_node], dims)
    order = np.lexsort((h_node, h_key))  # by key, then node: each key's lowest old node first
    h_key, h_node = h_key[order], h_node[order]
    p_key = np.repeat(np.arange(n_pieces), 8) * int(np.prod(dims)) + lattice_key(point.reshape(-1, 3), dims)
    at = np.minimum(np.searchsorted(h_key, p_key), h_key.size - 1)
    piece_old = np.where(h_key[at] == p_key, h_node[at], -1)
    in_region = np.zeros(fine.n_nodes, bool)
    in_region[fine.elements[reg]] = True
    meeting = any_flagged(in_region, fine.elements) & ~region
    affected = np.zeros(n1_old, bool)
    affected[old.elements[np.flatnonzero(in_copy)]] = True
    untouched = union(distinct(old_copy[meeting]), np.flatnonzero(~in_copy & any_flagged(affected, old.elements)))
    inst_copy = np.concatenate([np.repeat(piece_copy, 8), np.repeat(untouched, 8)])
    inst_corner = np.tile(np.arange(8), n_pieces + untouched.size)
    inst_old = np.concatenate([piece_old, old.elements[untouched].reshape(-1)])
    inst_untouched = np.concatenate([np.zeros(8 * n_pieces, bool), np.ones(8 * untouched.size, bool)])
    n_inst = inst_copy.size
    instance_of = np.full(n_copies * 8, -1, np.int64)
    instance_of[inst_copy * 8 + inst_corner] = np.arange(n_inst)
    involved = np.zeros(n_copies, bool)
    involved[inst_copy] = True
    elems = np.flatnonzero(involved[element_copy])
    pairs = distinct(fine.elements[elems].reshape(-1) * n_copies + np.repeat(element_copy[elems], 8))
    p_node, p_copy = np.divmod(pairs, n_copies)
    w = _trilinear(fine.node_index[p_node].astype(np.float64), copy_origin[p_copy], copy_size[p_copy])
    e_pair, e_corner = np.nonzero(w > 1e-12)  # every corner of an involved copy is an instance
    e_inst = instance_of[p_copy[e_pair] * 8 + e_corner]
    point_of = copy_origin[inst_copy] + CORNERS[inst_corner] * copy_size[inst_copy][:, None]
    n_comp, comp = corner_groups(p_node[e_pair], point_of[e_inst], e_inst, n_inst)
    with_old = inst_old >= 0
    comp_old = np.full(n_comp, n1_old, np.int64)
    np.minimum.at(comp_old, comp[with_old], inst_old[with_old])  # a group's lowest old node (n1_old: none)
    highest = np.full(n_comp, -1, np.int64)
    np.maximum.at(highest, comp[with_old], inst_old[with_old])
    several = (highest >= 0) & (highest != comp_old)  # groups that old coarse nodes met in
    # each old coarse node keeps its id for one group: a reached one with an untouched corner first
    rank = claim_order(comp, n_comp, e_inst, inst_untouched)
    ranked_old = rank[comp_old[rank] < n1_old]
    claims = np.zeros(n_comp, bool)
    claims[ranked_old[np.unique(comp_old[ranked_old], return_index=True)[1]]] = True
    fresh = rank[~claims[rank]]
    instanced = np.zeros(n1_old, bool)
    instanced[inst_old[with_old]] = True
    left = np.flatnonzero(instanced & ~np.isin(np.arange(n1_old), comp_old[claims]))  # old nodes without a group
    if left.size > fresh.size:
        return None  # old coarse nodes merged away and no new node to take their ids
    comp_id = np.where(claims, comp_old, -1)
    comp_id[fresh] = np.concatenate([left, n1_old + np.arange(fresh.size - left.size)])
    n1 = n1_old + fresh.size - left.size
    inst_id = comp_id[comp]
    elements = np.concatenate([old.elements, np.zeros((n_copies - n_copies_old, 8), np.int64)])
    elements[inst_copy, inst_corner] = inst_id
    if np.bincount(elements.reshape(-1), minlength=n1).min(initial=1) == 0:
        return None  # an old coarse node no copy has now
    node_index = np.concatenate([old.node_index, np.zeros((n1 - n1_old, 3), np.int64)])
    node_index[inst_id] = point_of

    # 3. the weights of the involved copies' fine nodes, from each node's first copy (they agree where copies meet)
    first_pair = np.unique(p_node, return_index=True)[1]
    keep_w = w[first_pair] > 1e-12
    rows = np.repeat(p_node[first_pair], 8).reshape(-1, 8)[keep_w]
    cols = elements[p_copy[first_pair]][keep_w]
    reweighted = p_node[first_pair]  # sorted
    if not in_sorted(np.flatnonzero(touched_node), reweighted).all():
        return None  # a new node outside the regrouped copies
    new_rows = sparse.csr_matrix((w[first_pair][keep_w], (np.searchsorted(reweighted, rows), cols)),
                                 shape=(reweighted.size, n1))
    W = RowPatched.of(W_before, canonical=False).replaced(reweighted, new_rows, shape=(fine.n_nodes, n1))
    coarse = Lattice(node_index, elements, copy_origin, copy_size)
    coarse_source = np.concatenate([np.arange(n1_old), np.full(n1 - n1_old, -1, np.int64)])
    coarse_source[left] = -1  # ids taken over by new nodes
    coarse_changed = np.zeros(n1, bool)
    coarse_changed[comp_id[several]] = True
    copy_parent = np.concatenate([np.arange(n_copies_old), np.zeros(n_copies - n_copies_old, np.int64)])
    copy_parent[piece_copy] = piece_parent
    return (Coarsening(coarse, element_copy, W, cell, key), copy_parent, coarse_source, coarse_changed, vacated,
            reweighted, region)


def _refined_operator_nodes(fine: Lattice, old_fine: Lattice, old_step: Coarsening, step: Coarsening,
                            node_source: np.ndarray, joined: np.ndarray, element_parent: np.ndarray,
                            region: np.ndarray,
                            reweighted: np.ndarray, C, C_old, dof_mask: np.ndarray, old_mask) -> np.ndarray:
    """The level-1 nodes (sorted) whose rows of P^T A P a refinement changes: those an element that changed
    interpolates from, through its nodes and their masters, before the refinement or after it. An element changed
    where it was regrouped (``region``) or holds a node that is new or whose weights, DoF mask or constraint row
    changed (a hanging node freed, a new one)."""
    kept = np.flatnonzero(node_source >= 0)
    source = node_source[kept]
    changed = (node_source < 0) | joined
    if old_mask is not None:
        changed[kept] |= np.any(dof_mask[kept] != np.asarray(old_mask)[source], axis=1)
    changed[kept] |= _constraint_rows_changed(C, C_old, node_source, kept)
    again = kept[in_sorted(kept, reweighted)]
    before = take_rows(old_step.weights, node_source[again])
    before = sparse.csr_matrix((before.data, before.indices, before.indptr), shape=(again.size, step.coarse.n_nodes))
    differ = abs(take_rows(step.weights, again) - before).tocsr()
    differ.eliminate_zeros()
    changed[again[np.diff(differ.indptr) > 0]] = True
    if C is not None:  # an element sees its hanging nodes through their masters
        changed |= (abs(C) @ changed.astype(np.float64)) > 0
    elements = region | any_flagged(changed, fine.elements)
    after = distinct(fine.elements[elements])
    before = distinct(old_fine.elements[distinct(element_parent[elements])])
    if C is not None:
        after = union(after, take_rows(C, after).indices)
    if C_old is not None:
        before = union(before, take_rows(C_old, before).indices)
    return union(union(take_rows(step.weights, after).indices, take_rows(old_step.weights, before).indices),
                 np.arange(old_step.coarse.n_nodes, step.coarse.n_nodes))


def _constraint_rows_changed(C, C_old, node_source: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """(len(kept),) bool: whether each kept node's constraint row differs from its old node's, masters compared
    by their old ids (a new master: changed)."""
    n, n_old = node_source.size, (C_old.shape[0] if C_old is not None else int(node_source.max(initial=-1)) + 1)
    new = (C if C is not None else sparse.identity(n, format="csr")).tocsr()
    old = (C_old if C_old is not None else sparse.identity(n_old, format="csr")).tocsr()
    rows = take_rows(new, kept)
    masters = node_source[rows.indices]
    gone = np.zeros(kept.size, bool)
    gone[np.repeat(np.arange(kept.size), np.diff(rows.indptr))[masters < 0]] = True
    mapped = sparse.csr_matrix((rows.data, np.maximum(masters, 0), rows.indptr), shape=(kept.size, old.shape[1]))
    differ = abs(mapped - take_rows(old, node_source[kept])).tocsr()
    differ.eliminate_zeros()
    return gone | (np.diff(differ.indptr) > 0)

