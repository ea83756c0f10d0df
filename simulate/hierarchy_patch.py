"""A cut's local update of the geometric multigrid hierarchy (simulate.multigrid), instead of building it anew.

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

The levels below are patched the same way, level by level (:func:`patched_levels`): a coarse node split at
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

A refinement (simulate.refinement) numbers the mesh anew and is patched in simulate.refined_hierarchy_patch,
which shares this module's level-by-level patch (:func:`patched_levels`) and level-1 operator patch
(:func:`patched_operator`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import sparse

from simulate.index_ranges import any_flagged, distinct, union
from simulate.row_patched import RowPatched, spliced_rows, take_rows, whole
from simulate.multigrid import (COARSEST_NODES, CORNERS, Coarsening, Hierarchy, Lattice, RowChanges, _expand3,
                                copied_lattice_nodes, crack_neighbourhood, smoothing_weight,
                                _identity_rows, _trilinear, assembled_operator, cell_pieces, corner_groups,
                                fine_galerkin, galerkin_levels, point_inverse_diagonal)


def patch_hierarchy(previous: Hierarchy, node_parent: np.ndarray, node_grid_index: np.ndarray, hexes: np.ndarray,
                    material: np.ndarray, scale: np.ndarray, K_elem: np.ndarray, mass: np.ndarray,
                    dof_mask: np.ndarray, constraints_matrix, c_mass: float, c_stiff: float,
                    coarsest_nodes: int = COARSEST_NODES, max_levels: int = 12,
                    crack_rings: int = 0) -> Hierarchy | None:
    """The hierarchy of the cut model from ``previous`` (its uncut one), or None where it cannot be patched.

    ``node_parent`` (N_new,): the node each node of the cut model copies (the identity over the old ones);
    ``crack_rings``: smooth the fine transfer at every node a cut copied so far and this many element rings around
    them (SolverSettings.crack_smoothing; 0: not), where it is not smoothed everywhere; the other arguments as
    simulate.multigrid.build_hierarchy takes them, of the cut model."""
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
    P0 = RowPatched.of(previous.prolongations[0], canonical=False).replaced(node_dofs(remade), P0_rows,
                                                          shape=(3 * fine.n_nodes, 3 * n1))
    smoothing = previous.smoothing or (0.0,)
    everywhere = bool(smoothing[0]) and previous.fine_smoothing_nodes is None
    if previous.fine_smoothing_nodes is not None and not crack_rings:
        return None  # its A_1 holds the crack's smoothing, which a trilinear patch would keep in some rows only
    crack_core, smoothed = None, None
    if crack_rings and not everywhere:  # the fine transfer smoothed around the crack (SolverSettings.crack_smoothing)
        crack_core = union(previous.crack_core if previous.crack_core is not None else [], changed)
        smoothed = crack_neighbourhood(crack_core, hexes, crack_rings, fine.n_nodes)
    if everywhere or smoothed is not None:  # on whole matrices
        seeds = changed if old_mask is None else union(changed, moved)
        A1, Qd, A1_rows, omega = _patched_smoothed_operator(
            whole(previous.operators[0]), whole(previous.prolongations[0]), whole(P0), smoothing[0] or None, seeds,
            fine, material, scale, K_elem, mass, dof_mask, C, c_mass, c_stiff, smoothed,
            previous.fine_smoothing_nodes)
        smoothing = (omega, *smoothing[1:])
        B = None if smoothed is None else crack_smoothing_matrix(smoothed, fine.elements, material, scale, K_elem,
                                                                  mass, dof_mask, C, c_mass, c_stiff)
    else:
        B = None
        Qd = node_dofs(Q)
        A1, A1_rows = patched_operator(previous.operators[0], P0, Qd, fine, new_step, material, scale, K_elem,
                                        mass, dof_mask, C, c_mass, c_stiff)
    rot_rows, rot_elems = _rotation_map_spliced(previous.rotation_rows, previous.rotation_elements, new_step, Q)
    prolongations, operators, weights, lower, coarsenings, operator_rows, weight_rows = patched_levels(
        previous, new_step.coarse, A1, Qd, _CutLevels(coarse_parent, copy_parent).coarsened, coarsest_nodes,
        max_levels)
    rows = [nodes_of_dofs(A1_rows), *operator_rows]
    for l, A_old in enumerate(previous.operators[:len(rows)]):  # appended rows are made anew, whatever the patch
        if rows[l] is not None:
            rows[l] = union(rows[l], np.arange(A_old.shape[0] // 3, ((A1, *operators)[l]).shape[0] // 3))
    changes = RowChanges(previous.token, tuple(rows), (reweighted, *weight_rows))
    return Hierarchy((P0, *prolongations), (A1, *operators), rot_rows, rot_elems,
                     (new_step.weights, *weights), dof_mask, (smoothing[0], *lower),
                     fine_coarsening=new_step, fine_lattice=fine, coarsenings=coarsenings,
                     coarsest_before=(previous.operators[-1], *previous.coarsest), changes=changes,
                     fine_smoothing_nodes=smoothed, fine_smoothing_matrix=B, crack_core=crack_core)


def with_crack_smoothing(h: Hierarchy, node_grid_index: np.ndarray, hexes: np.ndarray, material: np.ndarray,
                         scale: np.ndarray, K_elem: np.ndarray, mass: np.ndarray, dof_mask: np.ndarray,
                         constraints_matrix, c_mass: float, c_stiff: float, crack_rings: int,
                         coarsest_nodes: int = COARSEST_NODES, max_levels: int = 12) -> Hierarchy:
    """``h``, a trilinear hierarchy built anew on a model a cut copied nodes of (after a refinement, or a cut
    :func:`patch_hierarchy` could not take), with its fine transfer smoothed around the crack as a patch would
    have left it (same rows, an omega of its own): level 1 made anew in the rows the smoothing changes, the levels
    below built anew. ``h`` itself where nothing was copied, or its fine transfer is smoothed already."""
    if not crack_rings or any(h.smoothing or ()) or h.fine_coarsening is None or h.masked_transfers:
        return h  # (before the sort below: every hierarchy built with the option off passes here)
    core = copied_lattice_nodes(node_grid_index)
    if core.size == 0:
        return h
    fine = h.fine_lattice
    smoothed = crack_neighbourhood(core, hexes, crack_rings, fine.n_nodes)
    C = constraints_matrix
    if C is not None and C.nnz == C.shape[0] and _identity_rows(C).all():
        C = None
    P0 = whole(h.prolongations[0])
    A1, _, _, omega = _patched_smoothed_operator(whole(h.operators[0]), P0, P0, None, np.zeros(0, np.int64), fine,
                                                 material, scale, K_elem, mass, dof_mask, C, c_mass, c_stiff,
                                                 smoothed)
    A1 = whole(A1)
    lower = galerkin_levels(h.fine_coarsening.coarse, A1, coarsest_nodes, max_levels)
    B = crack_smoothing_matrix(smoothed, hexes, material, scale, K_elem, mass, dof_mask, C, c_mass, c_stiff)
    return dataclasses.replace(h, prolongations=(h.prolongations[0], *lower[0]), operators=(A1, *lower[1]),
                               weights=(h.weights[0], *lower[2]), smoothing=(omega, *lower[3]),
                               coarsenings=lower[4], fine_smoothing_nodes=smoothed, fine_smoothing_matrix=B,
                               crack_core=core)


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
    """The coarse levels' coarsenings after a cut, level after level (for :func:`patched_levels`): a coarse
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


def patched_levels(previous: Hierarchy, level: Lattice, A: sparse.csr_matrix, changed_dofs: np.ndarray,
                    coarsened, coarsest_nodes: int, max_levels: int):
    """The levels below level 1 (lattice ``level``, operator ``A`` changed in the rows and columns
    ``changed_dofs``) as simulate.multigrid.galerkin_levels returns them, each patched from ``previous``'s as
    level 1 is: its coarsening (``coarsened(old coarsening, level)``: (coarsening, the fine nodes reweighted), or
    None; _CutLevels' after a cut, simulate.refined_hierarchy_patch's after a refinement), its transfer (smoothed
    ones in the rows that change), its Galerkin operator in the rows and columns that change. Where a level
    cannot be patched, or ``previous`` stopped above it, the rest is built anew. Also returns, per level, the
    operator's node rows and the weights' rows made anew (RowChanges; None: built anew)."""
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
        operator_rows.append(nodes_of_dofs(spliced))
        weight_rows.append(remade)
        level, A = step.coarse, A_next
        l += 1
    else:
        return (tuple(prolongations), tuple(operators), tuple(weights), tuple(smoothing), tuple(coarsenings),
                tuple(operator_rows), tuple(weight_rows))
    # built anew from here (with the old smoothing weights where there were any)
    smooth = bool(previous.smoothing and previous.smoothing[0]) and previous.fine_smoothing_nodes is None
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
        Ps = Ps_before.replaced(node_dofs(remade), P_rows)
        kept = remade[remade < n_old]  # the rows of P that differ are among these, and the appended ones
        differ = abs(take_rows(Ps_before, node_dofs(kept)) - P_rows[:3 * kept.size]).tocsr()
        differ.eliminate_zeros()
        rows[node_dofs(kept)[np.diff(differ.indptr) > 0]] = True
    r = np.flatnonzero(rows)
    Qc = union(take_rows(Ps, r).indices, take_rows(Ps_before, r).indices)
    Qc = union(Qc, np.arange(nc_old, nc))  # the new coarse DoFs
    if not omega:  # the rows of P with an entry in Qc lie among the fine nodes of the copies at Qc's nodes
        onto = node_dofs(step.fine_nodes_onto(level.elements, nodes_of_dofs(Qc)))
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
    # each old coarse node keeps its id for one group: a reached one with an untouched corner first
    rank = claim_order(comp, n_comp, e_inst, inst_untouched)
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


def patched_operator(A_old, P0: RowPatched, Qd: np.ndarray, fine: Lattice, step: Coarsening, material, scale,
                      K_elem, mass, dof_mask, C, c_mass: float, c_stiff: float) -> tuple[RowPatched, np.ndarray]:
    """(A_1, spliced): A_1 with its rows and columns ``Qd`` (DoFs) made anew from the elements around them, the
    rest as in ``A_old``; spliced: its DoF rows that differ from A_old's. Row q of P^T A P sums the elements with a
    node that interpolates from q (the fine nodes F of P's columns Qd), element by element as
    simulate.multigrid.fine_galerkin sums them all. P is read by the rows of the copies at Qd's nodes only."""
    n1d = P0.shape[1]
    candidates = node_dofs(step.fine_nodes_onto(fine.elements, nodes_of_dofs(Qd)))
    P_near = take_rows(P0, candidates)
    P_Q = P_near[:, Qd]
    near = np.zeros(fine.n_nodes, bool)
    near[candidates[np.diff(P_Q.indptr) > 0] // 3] = True
    if C is not None:  # an element sees a hanging node through its masters: the hanging nodes of F count too
        reach = distinct(_expand3(C).tocsc()[:, node_dofs(np.flatnonzero(near))].indices // 3)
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
                               omega: float | None, seeds: np.ndarray, fine: Lattice, material, scale, K_elem, mass,
                               dof_mask, C, c_mass: float, c_stiff: float, smoothed: np.ndarray | None = None,
                               smoothed_before: np.ndarray | None = None):
    """(A_1, Q_s, spliced, omega): A_1 = P_s^T A P_s of the smoothed prolongation P_s = (I - omega D^-1 A) P0
    after a cut, with the old omega, made anew in the rows and columns where it changed and kept elsewhere;
    spliced: its DoF rows that differ from A_old's.

    ``smoothed`` (bool per fine node): smooth only those rows, P_s = (I - omega S D^-1 A) P0 with S their
    indicator (a crack's neighbourhood); ``smoothed_before`` the rows A_old's P_s smoothed (all False: A_old is
    the trilinear P0_old^T A P0_old). A row whose flag changed is a changed row of P_s. ``omega`` None (the
    first smoothed rows): 4 / (3 lambda_max) of D^-1 A on those rows (multigrid.smoothing_weight).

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
        return distinct(P[node_dofs(np.flatnonzero(nodes))].indices)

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
    if smoothed is not None:
        before = np.zeros(n, bool)
        if smoothed_before is not None:
            before[:smoothed_before.size] = smoothed_before
        changed_rows |= smoothed != before
    reach = ring(changed_rows)
    Qd = union(columns(P0, reach), columns(P0_old, reach[:n_old]))
    F = ring(np.isin(np.arange(n), distinct(P0.tocsc()[:, Qd].indices // 3)))
    S2 = ring(F)
    elements = np.flatnonzero((incidence @ followers(S2).astype(np.float64)) > 0)
    A = assembled_operator(fine.elements[elements], material[elements], scale[elements], K_elem, mass, dof_mask, C,
                           c_mass, c_stiff)
    rows = sparse.diags(np.repeat(S2, 3).astype(np.float64))
    A_rows = (rows @ A).tocsr()  # exact on S2, dropped elsewhere
    dinv = point_inverse_diagonal(A)
    if smoothed is not None:
        on = np.repeat(smoothed, 3)
        if omega is None:  # from the smoothed rows this patch assembled exactly (a principal submatrix)
            exact = np.flatnonzero(on & np.repeat(S2, 3))
            omega = smoothing_weight(A[exact][:, exact].tocsr())
        dinv = dinv * on
    Ps = (rows @ P0 - omega * (sparse.diags(dinv) @ (A_rows @ P0))).tocsr()  # exact on S2
    # P_s's columns Qd lie in F, and A P_s[:, Qd] in S2, where A_rows is exact
    A1, spliced = _galerkin_rows_replaced(A_old, A_rows, Ps, Qd)
    return A1, Qd, spliced, omega


def crack_smoothing_matrix(smoothed: np.ndarray, hexes: np.ndarray, material, scale, K_elem, mass, dof_mask, C,
                           c_mass: float, c_stiff: float) -> sparse.csr_matrix:
    """B = S D^-1 A (3N x 3N): the rows of the rest-state fine operator A (multigrid.assembled_operator) at the
    nodes ``smoothed`` (bool (N,); S their indicator), scaled by its point Jacobi inverse, zero elsewhere
    (Hierarchy.fine_smoothing_matrix). A is assembled over the elements that reach those rows only: those with a
    node among them, or with a hanging node that follows one."""
    reach = smoothed
    if C is not None:
        reach = (abs(C).tocsr() @ smoothed.astype(np.float64)) > 0
    elements = np.flatnonzero(any_flagged(reach, hexes))
    A = assembled_operator(hexes[elements], material[elements], scale[elements], K_elem, mass, dof_mask, C,
                           c_mass, c_stiff)
    on = np.repeat(smoothed, 3).astype(np.float64)
    B = (sparse.diags(on * point_inverse_diagonal(A)) @ A).tocsr()
    B.eliminate_zeros()
    return B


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


def claim_order(comp: np.ndarray, n_comp: int, reached: np.ndarray, untouched: np.ndarray) -> np.ndarray:
    """(n_comp,) the groups of a coarsening patch's corner instances (``comp``: each instance's group) in the
    order they claim their old coarse nodes' ids: first those holding an instance a fine node reaches
    (``reached``: instances), then those holding an untouched copy's corner (``untouched``: instances, or a mask
    over them), then by their lowest instance. A cut's patch and a refinement's share it, so that both give the
    ids as the other would."""
    is_reached = np.zeros(n_comp, bool)
    is_reached[comp[reached]] = True
    with_untouched = np.zeros(n_comp, bool)
    with_untouched[comp[untouched]] = True
    lowest = np.full(n_comp, comp.size, np.int64)
    np.minimum.at(lowest, comp, np.arange(comp.size))
    return np.lexsort((lowest, ~with_untouched, ~is_reached))


def nodes_of_dofs(dofs: np.ndarray) -> np.ndarray:
    """The nodes (sorted) of DoF rows."""
    return distinct(np.asarray(dofs, np.int64) // 3)


def node_dofs(nodes: np.ndarray) -> np.ndarray:
    """The DoF rows (3 per node, in node order) of ``nodes``."""
    return (3 * np.asarray(nodes, np.int64)[:, None] + np.arange(3)).reshape(-1)
