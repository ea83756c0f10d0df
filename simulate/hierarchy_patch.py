"""A cut's and a refinement's local update of the geometric multigrid hierarchy (simulate.multigrid), instead of
building it anew.

A cut (simulate.cutting) keeps every element and its lattice box and clones nodes: the elements on one side of a
crack take the clones. Coarsening groups the small elements by cell and splits a cell into its connected pieces
(one coarse copy each), and a coarse node is a lattice point where copies meet through a fine node. A cut only
ever separates: a piece splits, copies that met through a cloned node may meet no more. So the update is local:

1. the cells holding an element on a cloned node are split into their pieces anew; each old copy's first piece
   keeps the copy's id, the others are appended;
2. the corners of those pieces, and the corners of other copies at the same coarse nodes, are grouped again by
   the fine nodes that reach them; each old coarse node keeps its id for one group (one with an untouched copy's
   corner first) and the others become new coarse nodes, appended;
3. the weights are recomputed for the fine nodes of the copies involved;
4. the level-1 Galerkin operator A_1 = P^T A P changes only in the rows and columns of the coarse nodes of step
   2 (Q): every fine entry the cut changed lies between fine nodes whose weights all fall on Q. Those rows are
   summed anew over the elements with a node that interpolates from Q, element by element as the whole build
   sums them (simulate.multigrid.fine_galerkin); the rest of A_1 is kept as it was.

Smoothed prolongations (P_s = (I - omega D^-1 A) P, multigrid_smoothing) are patched with the omega of before:
A_1 = P_s^T A P_s changes in the rows reached by P_s's changed rows, which lie one ring around A's and P's, and
those rows are summed from the fine operator assembled over the elements two rings around them only.

The levels below are patched the same way, level by level (:func:`_patched_levels`): a coarse node split at
one level is a cloned node for the next, a copy split off is an appended element, and the next operator's rows
and columns that change are summed anew from the sparse operator above (:func:`_patched_galerkin`). Where the
cut makes a level too large to stop at (it had the fewest nodes before), the levels below it are built anew:
they are the smallest. Each level keeps its cell edge (a level built anew picks its edge from the node counts,
which a cut changes a little; the tests compare the two where both pick the same). A patch is a pure function
of the hierarchy before and the cut model, so a resumed run that replays the cuts gets the same hierarchy bit
for bit. Rediscretised hierarchies, and a cut through an element as large as a coarse cell, are not patched
(None: the caller builds anew). A patched hierarchy names the rows it made anew in each level operator and each
weights matrix (Hierarchy.changes, multigrid.RowChanges): the device cycle converts only those and copies the
rest (simulate.preconditioner).

A refinement (simulate.refinement) splits elements and numbers the mesh anew, and may be followed by a cut on the
refined mesh: :func:`patch_refined_hierarchy` finds each node's old node at its element's parent's corner, then
regroups, level by level, the old copies holding a split element as coarsening groups them (a large element's
copy gives way to the cells its children fill; see :func:`_refined_coarsening`), the copies and coarse nodes
keeping their ids. The result spans the coarse spaces of the hierarchy built anew (tests/test_hierarchy_patch.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import sparse

from simulate.index_ranges import any_flagged, column_max, distinct, in_sorted, union
from simulate.octree import lattice_key
from simulate.row_patched import RowPatched, spliced_rows, take_rows, whole
from simulate.multigrid import (COARSEST_NODES, CORNERS, Coarsening, Hierarchy, Lattice, RowChanges, _expand3,
                                _identity_rows, _trilinear, assembled_operator, cell_keys, cell_pieces, corner_groups,
                                fine_galerkin, galerkin_levels, point_inverse_diagonal, rotation_map)


def patch_hierarchy(previous: Hierarchy, node_parent: np.ndarray, node_grid_index: np.ndarray, hexes: np.ndarray,
                    material: np.ndarray, scale: np.ndarray, K_elem: np.ndarray, mass: np.ndarray,
                    dof_mask: np.ndarray, constraints_matrix, c_mass: float, c_stiff: float,
                    coarsest_nodes: int = COARSEST_NODES, max_levels: int = 12) -> Hierarchy | None:
    """The hierarchy of the cut model from ``previous`` (its uncut one), or None where it cannot be patched.

    ``node_parent`` (N_new,): the node each node of the cut model copies (the identity over the old ones); the
    other arguments as simulate.multigrid.build_hierarchy takes them, of the cut model."""
    step = previous.fine_coarsening
    if step is None or previous.masked_transfers or previous.fine_lattice is None:
        return None
    node_parent = np.asarray(node_parent, np.int64)
    n_old = step.weights.shape[0]
    hexes = np.asarray(hexes, np.int64)
    fine = dataclasses.replace(previous.fine_lattice, node_index=np.asarray(node_grid_index, np.int64),
                               elements=hexes)
    clones = np.arange(n_old, fine.n_nodes)
    changed = distinct(np.concatenate([node_parent[clones], clones]))
    patched = patch_coarsening(step, fine, changed)
    if patched is None:
        return None
    new_step, Q, coarse_parent, copy_parent, reweighted = patched
    dof_mask = np.asarray(dof_mask, np.float64)
    old_mask = previous.fine_mask
    if old_mask is not None:  # a node whose support changed: its coarse nodes' rows change too
        # (flat: a reduction over each row's 3 values is several times slower at 1M nodes)
        moved = distinct(np.flatnonzero(dof_mask[:n_old].reshape(-1) != old_mask[:n_old].reshape(-1)) // 3)
        if moved.size:
            Q = union(Q, new_step.weights[moved].indices)
    C = constraints_matrix
    if C is not None and C.nnz == C.shape[0] and _identity_rows(C).all():
        C = None
    # P0 = diag(mask) kron(W, I3) made anew in the rows of the fine nodes reweighted or whose mask changed
    reweighted = union(reweighted, np.arange(n_old, fine.n_nodes))  # the appended fine nodes among them
    remade = reweighted if old_mask is None else union(reweighted, moved)  # the fine nodes
    n1 = new_step.weights.shape[1]
    P0_rows = (sparse.diags(dof_mask[remade].reshape(-1)) @ _expand3(take_rows(new_step.weights, remade))).tocsr()
    P0_rows.eliminate_zeros()
    P0 = RowPatched.of(previous.prolongations[0], canonical=False).replaced(_dofs(remade), P0_rows,
                                                          shape=(3 * fine.n_nodes, 3 * n1))
    smoothing = previous.smoothing or (0.0,)
    if smoothing[0]:  # on whole matrices (smoothing is for meshes small enough: multigrid.SMOOTHING_AUTO_ELEMENTS)
        seeds = changed if old_mask is None else union(changed, moved)
        A1, Qd, A1_rows = _patched_smoothed_operator(
            whole(previous.operators[0]), whole(previous.prolongations[0]), whole(P0), smoothing[0], seeds, fine,
            material, scale, K_elem, mass, dof_mask, C, c_mass, c_stiff)
    else:
        Qd = _dofs(Q)
        A1, A1_rows = _patched_operator(previous.operators[0], P0, Qd, fine, new_step, material, scale, K_elem,
                                        mass, dof_mask, C, c_mass, c_stiff)
    rot_rows, rot_elems = _rotation_map_spliced(previous.rotation_rows, previous.rotation_elements, new_step, Q)
    prolongations, operators, weights, lower, coarsenings, operator_rows, weight_rows = _patched_levels(
        previous, new_step.coarse, A1, Qd, _CutLevels(coarse_parent, copy_parent).coarsened, coarsest_nodes,
        max_levels)
    rows = [_nodes_of(A1_rows), *operator_rows]
    for l, A_old in enumerate(previous.operators[:len(rows)]):  # appended rows are made anew, whatever the patch
        if rows[l] is not None:
            rows[l] = union(rows[l], np.arange(A_old.shape[0] // 3, ((A1, *operators)[l]).shape[0] // 3))
    changes = RowChanges(previous.token, tuple(rows), (reweighted, *weight_rows))
    return Hierarchy((P0, *prolongations), (A1, *operators), rot_rows, rot_elems,
                     (new_step.weights, *weights), dof_mask, (smoothing[0], *lower),
                     fine_coarsening=new_step, fine_lattice=fine, coarsenings=coarsenings,
                     coarsest_before=(previous.operators[-1], *previous.coarsest), changes=changes)


def _rotation_map_spliced(rows: np.ndarray, elements: np.ndarray, step: Coarsening, Q: np.ndarray):
    """simulate.multigrid.rotation_map of ``step`` from that of the coarsening before (``rows``, ``elements``):
    a level-1 node's list of fine elements changes only where a copy with it as a corner changed, and every
    corner of a changed copy is among the coarse nodes ``Q`` (patch_coarsening's); those rows are listed anew
    (elements ascending, as rotation_map lists them), the others copied."""
    n1 = step.coarse.n_nodes
    is_q = np.zeros(n1, bool)
    is_q[Q] = True
    copy_at_q = any_flagged(is_q, step.coarse.elements)
    elems = np.flatnonzero(copy_at_q[step.element_copy])  # ascending
    corner = step.coarse.elements[step.element_copy[elems]]
    at_q = is_q[corner]
    node, elem = corner[at_q], np.repeat(elems, 8).reshape(-1, 8)[at_q]
    order = np.argsort(node, kind="stable")  # by node, each node's elements ascending
    local = np.searchsorted(Q, node[order])
    indptr = np.searchsorted(local, np.arange(Q.size + 1))
    fresh = sparse.csr_matrix((np.ones(local.size, np.int8), elem[order], indptr),
                              shape=(Q.size, step.element_copy.size))
    before = sparse.csr_matrix((np.ones(elements.size, np.int8), elements, rows),
                               shape=(rows.size - 1, step.element_copy.size))
    spliced = spliced_rows(before, Q, fresh, shape=(n1, step.element_copy.size))
    return spliced.indptr.astype(np.int32), spliced.indices.astype(np.int32)


class _CutLevels:
    """The coarse levels' coarsenings after a cut, level after level (for :func:`_patched_levels`): a coarse
    node split at one level is a cloned node for the next, a copy split off an appended element."""

    def __init__(self, node_parent: np.ndarray, element_parent: np.ndarray):
        self.node_parent, self.element_parent = node_parent, element_parent

    def coarsened(self, old_step: Coarsening, level: Lattice):
        split = np.flatnonzero(self.node_parent != np.arange(self.node_parent.size))
        changed = distinct(np.concatenate([split, self.node_parent[split]]))
        patched = patch_coarsening(old_step, level, changed, self.element_parent)
        if patched is None:
            return None
        step, _, self.node_parent, self.element_parent, reweighted = patched
        return step, reweighted


def _patched_levels(previous: Hierarchy, level: Lattice, A: sparse.csr_matrix, changed_dofs: np.ndarray,
                    coarsened, coarsest_nodes: int, max_levels: int):
    """The levels below level 1 (lattice ``level``, operator ``A`` changed in the rows and columns
    ``changed_dofs``) as simulate.multigrid.galerkin_levels returns them, each patched from ``previous``'s as
    level 1 is: its coarsening (``coarsened(old coarsening, level)``: (coarsening, the fine nodes reweighted), or
    None; _CutLevels', _RefinedLevels'), its transfer (smoothed ones in the rows that change), its Galerkin
    operator in the rows and columns that change. Where a level cannot be patched, or ``previous`` stopped above
    it, the rest is built anew. Also returns, per level, the operator's node rows and the weights' rows made anew
    (RowChanges; None: built anew)."""
    prolongations, operators, weights, smoothing, coarsenings = [], [], [], [], []
    operator_rows, weight_rows = [], []
    old_smoothing = previous.smoothing[1:]
    l = 0  # the transfer from level l + 1 to l + 2
    while level.n_nodes > coarsest_nodes and len(operators) < max_levels - 2:
        if l >= len(previous.coarsenings):
            break
        old_step = previous.coarsenings[l]
        n_old = old_step.weights.shape[0]
        patched = coarsened(old_step, level)
        if patched is None:
            break
        step, reweighted = patched
        omega = old_smoothing[l] if l < len(old_smoothing) else 0.0
        remade = union(reweighted, np.arange(n_old, level.n_nodes))
        P, A_next, changed_dofs, spliced = _patched_galerkin(previous.operators[l], A, changed_dofs, old_step, step,
                                                             level, remade, previous.prolongations[l + 1], omega,
                                                             previous.operators[l + 1])
        prolongations.append(P)
        operators.append(A_next)
        weights.append(step.weights)
        smoothing.append(omega)
        coarsenings.append(step)
        operator_rows.append(_nodes_of(spliced))
        weight_rows.append(remade)
        level, A = step.coarse, A_next
        l += 1
    else:
        return (tuple(prolongations), tuple(operators), tuple(weights), tuple(smoothing), tuple(coarsenings),
                tuple(operator_rows), tuple(weight_rows))
    # built anew from here (with the old smoothing weights where there were any)
    smooth = bool(previous.smoothing and previous.smoothing[0])
    rest = galerkin_levels(level, whole(A), coarsest_nodes, max_levels - len(operators),
                           old_smoothing[l:] if smooth else None)
    anew = (None,) * len(rest[1])
    return (tuple(prolongations) + rest[0], tuple(operators) + rest[1], tuple(weights) + rest[2],
            tuple(smoothing) + rest[3], tuple(coarsenings) + rest[4], tuple(operator_rows) + anew,
            tuple(weight_rows) + anew)


def _patched_galerkin(A_old, A, changed_dofs: np.ndarray, old_step: Coarsening, step: Coarsening,
                      level: Lattice, remade: np.ndarray, Ps_old, omega: float, G_old):
    """(P_s, G, changed, spliced) for a coarse level: the transfer P_s = (I - omega D^-1 A) P (P where omega is 0)
    and the next level's G = P_s^T A P_s after a patch, from their values before (``Ps_old``, ``G_old``), with
    ``A`` changed from ``A_old`` in the rows and columns ``changed_dofs`` and the trilinear P = W (x) I3 of
    ``step`` made anew from ``old_step``'s in the rows of the fine nodes ``remade`` (of ``level``; the appended
    ones among them); ``changed``: G's rows and columns made anew; ``spliced``: G's DoF rows that differ from
    ``G_old``'s (``changed`` and the rows with an entry in them).

    Rows of P_s change where A's do or (smoothed) where a neighbour's row of P does; an entry (q, r) of G changes
    only where a changed row of P_s, before or after, reaches q or r (every changed entry of A lies in a changed
    row of P_s, or of A where unsmoothed); those rows and columns of G are summed anew from A's rows one ring
    around P_s's columns, the rest kept. Trilinear (omega 0), every matrix is read by rows only (P_s is P, kept
    as the one before with ``remade``'s rows replaced); smoothed, on whole matrices."""
    n_old = old_step.weights.shape[0]
    n, nc = 3 * level.n_nodes, 3 * step.coarse.n_nodes
    nc_old = 3 * old_step.coarse.n_nodes
    rows = np.zeros(n, bool)
    rows[3 * n_old:] = True
    rows[changed_dofs] = True  # (unsmoothed: A's changed rows are P^T A P's through P's columns there)
    if omega:
        P, P_before = _expand3(whole(step.weights)), RowPatched.of(_expand3(whole(old_step.weights))).grown((n, nc))
        differ = abs(P_before.tocsr() - P).tocsr()
        differ.eliminate_zeros()
        rows[np.repeat(np.arange(n), np.diff(differ.indptr))] = True
        A, A_old = whole(A), RowPatched.of(A_old).grown((n, n)).tocsr()
        rows |= ((abs(A) + abs(A_old)) @ rows.astype(np.float64)) > 0  # one ring out: P_s = P - omega D^-1 A P
        r = np.flatnonzero(rows)
        new_rows = P[r] - sparse.diags(omega * point_inverse_diagonal(A)[r]) @ (A[r] @ P)
        Ps_before = RowPatched.of(Ps_old).grown((n, nc)).tocsr()
        pick = sparse.csr_matrix((np.ones(r.size), (r, np.arange(r.size))), shape=(n, r.size))
        Ps = (sparse.diags((~rows).astype(np.float64)) @ Ps_before + pick @ new_rows).tocsr()
        onto = None
    else:
        P_rows = _expand3(take_rows(step.weights, remade))
        Ps_before = RowPatched.of(Ps_old, (n, nc), canonical=False)
        Ps = Ps_before.replaced(_dofs(remade), P_rows)
        kept = remade[remade < n_old]  # the rows of P that differ are among these, and the appended ones
        differ = abs(take_rows(Ps_before, _dofs(kept)) - P_rows[:3 * kept.size]).tocsr()
        differ.eliminate_zeros()
        rows[_dofs(kept)[np.diff(differ.indptr) > 0]] = True
    r = np.flatnonzero(rows)
    Qc = union(take_rows(Ps, r).indices, take_rows(Ps_before, r).indices)
    Qc = union(Qc, np.arange(nc_old, nc))  # the new coarse DoFs
    if not omega:  # the rows of P with an entry in Qc lie among the fine nodes of the copies at Qc's nodes
        onto = _dofs(step.fine_nodes_onto(level.elements, _nodes_of(Qc)))
    G, spliced = _galerkin_rows_replaced(RowPatched.of(G_old).grown((nc, nc)), A, Ps, Qc, onto)
    return Ps, G, Qc, spliced


def patch_coarsening(step: Coarsening, fine: Lattice, changed: np.ndarray, element_parent: np.ndarray | None = None):
    """(coarsening, Q, node_parent, copy_parent, reweighted): ``step`` made for ``fine`` (the cut lattice: the
    element boxes of before, new connectivity, elements appended that copy ``element_parent``'s boxes) where the
    nodes ``changed`` (split ones and their new copies) were cut; Q the coarse nodes whose operator rows change;
    the parents of the coarse nodes and copies (the identity over the old ones), which the level below is patched
    with; the fine nodes whose weights were made anew (sorted; the other rows of the weights are kept).
    None: a cut element is as large as a coarse cell (not a small element of one)."""
    old = step.coarse
    cell = step.cell
    n_copies_old, n1_old = old.elements.shape[0], old.n_nodes
    n_elements_old = step.element_copy.shape[0]
    old_copy = step.element_copy
    if fine.elements.shape[0] > n_elements_old:  # appended elements sit in their parents' copies before the cut
        old_copy = np.concatenate([old_copy, old_copy[np.asarray(element_parent, np.int64)[n_elements_old:]]])
    is_changed = np.zeros(fine.n_nodes, bool)
    is_changed[changed] = True
    touched = any_flagged(is_changed, fine.elements)
    touched[n_elements_old:] = True
    if not touched.any():
        return (dataclasses.replace(step, weights=RowPatched.of(step.weights, (fine.n_nodes, n1_old))),
                np.zeros(0, np.int64), np.arange(n1_old), np.arange(n_copies_old), np.zeros(0, np.int64))
    small = fine.size < cell
    if not small[touched].all() or cell <= 0:
        return None
    # 1. the cells holding a touched element, split into their pieces anew
    key = step.keys_for(fine, element_parent)
    region = small & np.isin(key, distinct(key[touched]))
    old_copies = distinct(old_copy[region])
    if not np.array_equal(np.isin(old_copy, old_copies), region):
        return None  # a copy of those cells holds an element of another cell: not a coarsening this code made
    reg = np.flatnonzero(region)
    piece = cell_pieces(fine.elements[reg], key[reg])
    n_pieces = int(piece.max()) + 1
    first = np.full(n_pieces, reg.size, np.int64)
    np.minimum.at(first, piece, np.arange(reg.size))
    piece_parent = old_copy[reg][first]
    if np.any(old_copy[reg] != piece_parent[piece]):
        return None  # a piece across two old copies: cuts only separate, so this is not a cut of this lattice
    by_first = np.argsort(first)
    keeps = np.zeros(n_pieces, bool)
    keeps[by_first[np.unique(piece_parent[by_first], return_index=True)[1]]] = True
    extra = by_first[~keeps[by_first]]
    piece_copy = np.empty(n_pieces, np.int64)
    piece_copy[keeps] = piece_parent[keeps]
    piece_copy[extra] = n_copies_old + np.arange(extra.size)
    n_copies = n_copies_old + extra.size
    copy_origin = np.concatenate([old.origin, old.origin[piece_parent[extra]]])
    copy_size = np.concatenate([old.size, old.size[piece_parent[extra]]])
    element_copy = old_copy.copy()
    element_copy[reg] = piece_copy[piece]

    # 2. the corners to group again: every corner of the pieces, and the other copies' corners at their nodes
    affected = np.zeros(n1_old, bool)
    affected[old.elements[old_copies]] = True
    others = np.ones(n_copies_old, bool)
    others[old_copies] = False
    untouched = np.flatnonzero(others & any_flagged(affected, old.elements))
    at_affected = affected[old.elements[untouched]]
    inst_copy = np.concatenate([np.repeat(piece_copy, 8), np.repeat(untouched, 8)[at_affected.reshape(-1)]])
    inst_corner = np.concatenate([np.tile(np.arange(8), n_pieces),
                                  np.tile(np.arange(8), untouched.size)[at_affected.reshape(-1)]])
    inst_old = np.concatenate([old.elements[piece_parent].reshape(-1), old.elements[untouched][at_affected]])
    inst_untouched = np.concatenate([np.zeros(8 * n_pieces, bool), np.ones(int(at_affected.sum()), bool)])
    n_inst = inst_copy.size
    instance_of = np.full(n_copies * 8, -1, np.int64)
    instance_of[inst_copy * 8 + inst_corner] = np.arange(n_inst)
    # the fine nodes of the copies involved, each with its weights on its copy's corners
    involved = np.zeros(n_copies, bool)
    involved[piece_copy] = True
    involved[untouched] = True
    elems = np.flatnonzero(involved[element_copy])
    pairs = distinct(fine.elements[elems].reshape(-1) * n_copies + np.repeat(element_copy[elems], 8))
    p_node, p_copy = np.divmod(pairs, n_copies)
    w = _trilinear(fine.node_index[p_node].astype(np.float64), copy_origin[p_copy], copy_size[p_copy])
    reach = (w > 1e-12) & (instance_of[p_copy[:, None] * 8 + np.arange(8)] >= 0)
    e_pair, e_corner = np.nonzero(reach)
    e_inst = instance_of[p_copy[e_pair] * 8 + e_corner]
    point = copy_origin[inst_copy] + CORNERS[inst_corner] * copy_size[inst_copy][:, None]
    n_comp, comp = corner_groups(p_node[e_pair], point[e_inst], e_inst, n_inst)
    comp_old = np.full(n_comp, -1, np.int64)
    comp_old[comp] = inst_old
    if np.any(comp_old[comp] != inst_old):
        return None  # a group across two old coarse nodes: not a refinement of the old grouping
    reached = np.zeros(n_comp, bool)
    reached[comp[e_inst]] = True
    with_untouched = np.zeros(n_comp, bool)
    with_untouched[comp[inst_untouched]] = True
    lowest = np.full(n_comp, n_inst, np.int64)
    np.minimum.at(lowest, comp, np.arange(n_inst))
    # each old coarse node keeps its id for one group: a reached one with an untouched corner first
    rank = np.lexsort((lowest, ~with_untouched, ~reached))
    claims = np.zeros(n_comp, bool)
    claims[rank[np.unique(comp_old[rank], return_index=True)[1]]] = True
    comp_id = np.where(claims, comp_old, -1)
    fresh = rank[~claims[rank]]
    comp_id[fresh] = n1_old + np.arange(fresh.size)
    n1 = n1_old + fresh.size
    inst_id = comp_id[comp]
    elements = np.concatenate([old.elements, np.zeros((extra.size, 8), np.int64)])
    elements[inst_copy, inst_corner] = inst_id
    node_index = np.concatenate([old.node_index, np.zeros((fresh.size, 3), np.int64)])
    node_index[inst_id] = point

    # 3. the weights of the involved copies' fine nodes, from each node's first copy (they agree where copies meet)
    first_pair = np.unique(p_node, return_index=True)[1]
    keep_w = w[first_pair] > 1e-12
    rows = np.repeat(p_node[first_pair], 8).reshape(-1, 8)[keep_w]
    cols = elements[p_copy[first_pair]][keep_w]
    reweighted = p_node[first_pair]  # sorted: the fine nodes whose weights are made anew, the others kept
    new_rows = sparse.csr_matrix((w[first_pair][keep_w], (np.searchsorted(reweighted, rows), cols)),
                                 shape=(reweighted.size, n1))
    W = RowPatched.of(step.weights, canonical=False).replaced(reweighted, new_rows, shape=(fine.n_nodes, n1))
    Q = union(np.flatnonzero(affected), np.arange(n1_old, n1))
    coarse = Lattice(node_index, elements, copy_origin, copy_size)
    node_parent = np.concatenate([np.arange(n1_old), comp_old[fresh]])
    copy_parent = np.concatenate([np.arange(n_copies_old), piece_parent[extra]])
    return Coarsening(coarse, element_copy, W, cell, key), Q, node_parent, copy_parent, reweighted


def _patched_operator(A_old, P0: RowPatched, Qd: np.ndarray, fine: Lattice, step: Coarsening, material, scale,
                      K_elem, mass, dof_mask, C, c_mass: float, c_stiff: float) -> tuple[RowPatched, np.ndarray]:
    """(A_1, spliced): A_1 with its rows and columns ``Qd`` (DoFs) made anew from the elements around them, the
    rest as in ``A_old``; spliced: its DoF rows that differ from A_old's. Row q of P^T A P sums the elements with a
    node that interpolates from q (the fine nodes F of P's columns Qd), element by element as
    simulate.multigrid.fine_galerkin sums them all. P is read by the rows of the copies at Qd's nodes only."""
    n1d = P0.shape[1]
    candidates = _dofs(step.fine_nodes_onto(fine.elements, _nodes_of(Qd)))
    P_near = take_rows(P0, candidates)
    P_Q = P_near[:, Qd]
    near = np.zeros(fine.n_nodes, bool)
    near[candidates[np.diff(P_Q.indptr) > 0] // 3] = True
    if C is not None:  # an element sees a hanging node through its masters: the hanging nodes of F count too
        reach = distinct(_expand3(C).tocsc()[:, _dofs(np.flatnonzero(near))].indices // 3)
        near[reach] = True
    elements = np.flatnonzero(any_flagged(near, fine.elements))
    K = fine_galerkin(fine, step, K_elem, material, scale, dof_mask, C, n1d // 3, elements=elements)
    R = c_stiff * K[Qd]
    if c_mass:
        nodes = candidates[::3] // 3
        masked_mass = np.repeat(np.asarray(mass, np.float64)[nodes], 3) * np.asarray(dof_mask,
                                                                                      np.float64)[nodes].reshape(-1)
        R = R + c_mass * (P_Q.T.tocsr() @ sparse.diags(masked_mass) @ P_near)
    return _with_rows_replaced(RowPatched.of(A_old).grown((n1d, n1d)), Qd, R)


def _patched_smoothed_operator(A_old: sparse.csr_matrix, P0_old: sparse.csr_matrix, P0: sparse.csr_matrix,
                               omega: float, seeds: np.ndarray, fine: Lattice, material, scale, K_elem, mass,
                               dof_mask, C, c_mass: float,
                               c_stiff: float) -> tuple[sparse.csr_matrix, np.ndarray, np.ndarray]:
    """(A_1, Q_s, spliced): A_1 = P_s^T A P_s of the smoothed prolongation P_s = (I - omega D^-1 A) P0 after a
    cut, with the old omega, made anew in the rows and columns where it changed and kept elsewhere; spliced: its
    DoF rows that differ from A_old's.

    The fine operator A changes only in the rows one ring around ``seeds`` (cloned nodes, their clones, nodes
    whose mask changed): Ra. A row of P_s changes where A's row or a neighbour's row of P0 changed: Rs. An entry
    (q, r) of A_1 changes only if a changed row of P_s reaches q or r (before or after the cut): Q_s, the columns
    of P0 one ring around Rs. The columns Q_s of P_s lie one ring around P0's, F; their rows of P_s need A one ring
    further, S2: A is assembled only over the elements reaching S2."""
    n, n1d = P0.shape[0] // 3, P0.shape[1]
    A_old = RowPatched.of(A_old).grown((n1d, n1d))
    incidence = sparse.csr_matrix((np.ones(fine.elements.size), (np.repeat(np.arange(fine.elements.shape[0]), 8),
                                   fine.elements.reshape(-1))), shape=(fine.elements.shape[0], n))
    depends = abs(C).tocsr() if C is not None else None  # depends[i, s] != 0: node i follows node s

    def followers(nodes):  # the nodes that move with ``nodes`` (themselves and their hanging nodes)
        return nodes if depends is None else (depends @ nodes.astype(np.float64)) > 0

    def ring(nodes):  # the nodes the operator couples to ``nodes`` (themselves included)
        near = (incidence.T @ (incidence @ followers(nodes).astype(np.float64))) > 0
        return near if depends is None else (depends.T @ near.astype(np.float64)) > 0

    def columns(P, nodes):  # the coarse DoFs of P's rows at ``nodes``
        return distinct(P[_dofs(np.flatnonzero(nodes))].indices)

    seed = np.zeros(n, bool)
    seed[seeds] = True
    n_old = P0_old.shape[0] // 3
    n1_old = P0_old.shape[1]
    differ = abs(P0[:3 * n_old, :n1_old] - P0_old).tocsr()
    differ.eliminate_zeros()
    grown = np.zeros(n, bool)
    grown[distinct(np.concatenate([np.repeat(np.arange(3 * n_old), np.diff(differ.indptr)),
                                    P0[:3 * n_old, n1_old:].tocoo().row])) // 3] = True
    grown[n_old:] = True
    changed_rows = ring(seed) | ring(grown)
    reach = ring(changed_rows)
    Qd = union(columns(P0, reach), columns(P0_old, reach[:n_old]))
    F = ring(np.isin(np.arange(n), distinct(P0.tocsc()[:, Qd].indices // 3)))
    S2 = ring(F)
    elements = np.flatnonzero((incidence @ followers(S2).astype(np.float64)) > 0)
    A = assembled_operator(fine.elements[elements], material[elements], scale[elements], K_elem, mass, dof_mask, C,
                           c_mass, c_stiff)
    rows = sparse.diags(np.repeat(S2, 3).astype(np.float64))
    A_rows = (rows @ A).tocsr()  # exact on S2, dropped elsewhere
    Ps = (rows @ P0 - omega * (sparse.diags(point_inverse_diagonal(A)) @ (A_rows @ P0))).tocsr()  # exact on S2
    # P_s's columns Qd lie in F, and A P_s[:, Qd] in S2, where A_rows is exact
    A1, spliced = _galerkin_rows_replaced(A_old, A_rows, Ps, Qd)
    return A1, Qd, spliced


def _galerkin_rows_replaced(G_old: RowPatched, A, Ps, changed: np.ndarray,
                            onto: np.ndarray | None = None) -> tuple[RowPatched, np.ndarray]:
    """(G, spliced): G_old with the rows and columns ``changed`` of P_s^T A P_s summed anew (A P_s[:, changed]
    first: thin); spliced: G's DoF rows that differ from G_old's. ``onto``: rows of P_s holding every entry in the
    columns ``changed`` (sorted): A and P_s are then read by rows, those and the ones A couples to them (A is
    structurally symmetric), summed in the same order as on the whole matrices; None: whole matrices."""
    if onto is None:
        A, Ps = whole(A), whole(Ps)
        Y = A @ Ps[:, changed]
        return _with_rows_replaced(G_old, changed, Y.T @ Ps)
    ring = distinct(take_rows(A, onto).indices)  # the rows of A with an entry in the columns ``onto``
    Y = take_rows(A, ring)[:, onto] @ take_rows(Ps, onto)[:, changed]  # A P_s[:, changed] in the rows ``ring``
    return _with_rows_replaced(G_old, changed, Y.T @ take_rows(Ps, ring))


def _with_rows_replaced(A: RowPatched, rows: np.ndarray, R) -> tuple[RowPatched, np.ndarray]:
    """(the symmetric ``A`` with its rows and columns ``rows`` replaced by ``R`` (len(rows), n) and its transpose,
    and a unit diagonal where a replaced row is left without one (a coarse DoF nothing interpolates from); the rows
    that differ from A's, sorted).

    Only the replaced rows and their neighbours (the rows with an entry in a replaced column, before or after)
    change: they are made as a small matrix and replace A's rows (RowPatched: nothing of A copied). The whole
    matrix was once summed with the update (and the zeros removed after it): at 1M elements the row splice took
    a tenth of that (benchmarks/RESULTS.md, "Grown on the device; the level operators spliced"), and keeping A
    beside its new rows none of it."""
    n = A.shape[0]
    rows = np.asarray(rows, np.int64)
    replaced = np.zeros(n, bool)
    replaced[rows] = True
    R = sparse.coo_matrix(R)
    r, c = rows[R.row], R.col.astype(np.int64)
    affected = np.zeros(n, bool)
    affected[rows] = True
    affected[take_rows(A, rows).indices] = True  # symmetric: the rows with an entry in a replaced column
    affected[c] = True
    touched = np.flatnonzero(affected)
    # the touched rows anew: their entries outside the replaced columns (none for a replaced row), R, R mirrored
    T = take_rows(A, touched)
    t_rows = np.repeat(touched, np.diff(T.indptr))
    t_cols = T.indices.astype(np.int64)
    stays = ~replaced[t_rows] & ~replaced[t_cols]
    off = ~replaced[c]  # R's entries outside the replaced block appear twice: in the row and, mirrored, the column
    has_diagonal = np.zeros(n, bool)
    has_diagonal[r[(r == c) & (R.data != 0.0)]] = True
    empty = rows[~has_diagonal[rows]]  # a unit diagonal there: a coarse DoF nothing interpolates from
    local = np.searchsorted(touched, np.concatenate([t_rows[stays], r, c[off], empty]))
    B = sparse.csr_matrix((np.concatenate([T.data[stays], R.data, R.data[off], np.ones(empty.size)]),
                           (local, np.concatenate([t_cols[stays], c, r[off], empty]))), shape=(touched.size, n))
    B.eliminate_zeros()  # canonical already (made from triplets), with R's exact zeros dropped as before
    return A.replaced(touched, B), touched


def _nodes_of(dofs: np.ndarray) -> np.ndarray:
    """The nodes (sorted) of DoF rows."""
    return distinct(np.asarray(dofs, np.int64) // 3)


def _dofs(nodes: np.ndarray) -> np.ndarray:
    return (3 * np.asarray(nodes, np.int64)[:, None] + np.arange(3)).reshape(-1)


# ------------------------------------------------------------------------------------------ after a refinement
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
    Qd = _dofs(Q)
    A1, A1_rows = _patched_operator(previous.operators[0], RowPatched.of(P0, canonical=False), Qd, fine, new_step,
                                    material, scale, K_elem, mass, dof_mask, C, c_mass, c_stiff)
    levels = _RefinedLevels(step.coarse, copy_parent, coarse_source, coarse_changed, gone)
    prolongations, operators, weights, lower, coarsenings, operator_rows, weight_rows = _patched_levels(
        previous, new_step.coarse, A1, Qd, levels.coarsened, coarsest_nodes, max_levels)
    rows = [_nodes_of(A1_rows), *operator_rows]
    for l, A_old in enumerate(previous.operators[:len(rows)]):  # appended rows are made anew, whatever the patch
        if rows[l] is not None:
            rows[l] = union(rows[l], np.arange(A_old.shape[0] // 3, ((A1, *operators)[l]).shape[0] // 3))
    rot_rows, rot_elems = rotation_map(new_step)
    changes = RowChanges(previous.token, tuple(rows), (None, *weight_rows))  # the fine transfer made whole
    return Hierarchy((P0, *prolongations), (A1, *operators), rot_rows, rot_elems, (new_step.weights, *weights),
                     dof_mask, (0.0, *lower), fine_coarsening=new_step, fine_lattice=fine, coarsenings=coarsenings,
                     coarsest_before=(previous.operators[-1], *previous.coarsest), changes=changes)


class _RefinedLevels:
    """The coarse levels' regrouping after a refinement, level after level (for :func:`_patched_levels`): each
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
    reached = np.zeros(n_comp, bool)
    reached[comp[e_inst]] = True
    with_untouched = np.zeros(n_comp, bool)
    with_untouched[comp[inst_untouched]] = True
    lowest = np.full(n_comp, n_inst, np.int64)
    np.minimum.at(lowest, comp, np.arange(n_inst))
    # each old coarse node keeps its id for one group: a reached one with an untouched corner first
    rank = np.lexsort((lowest, ~with_untouched, ~reached))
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

