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

The levels below are made again from the patched level 1 (8x and more smaller than the fine level). A patch is a
pure function of the hierarchy before and the cut model, so a resumed run that replays the cuts gets the same
hierarchy bit for bit. Smoothed or rediscretised hierarchies, and a cut through an element as large as a coarse
cell, are not patched (None: the caller builds anew).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import sparse

from simulate.multigrid import (COARSEST_NODES, CORNERS, Coarsening, Hierarchy, Lattice, _expand3, _trilinear,
                                cell_pieces, corner_groups,
                                _identity_rows, _with_unit_diagonal_on_empty, fine_galerkin, galerkin_levels,
                                rotation_map)


def patch_hierarchy(previous: Hierarchy, node_parent: np.ndarray, node_grid_index: np.ndarray, hexes: np.ndarray,
                    material: np.ndarray, scale: np.ndarray, K_elem: np.ndarray, mass: np.ndarray,
                    dof_mask: np.ndarray, constraints_matrix, c_mass: float, c_stiff: float,
                    coarsest_nodes: int = COARSEST_NODES, max_levels: int = 12) -> Hierarchy | None:
    """The hierarchy of the cut model from ``previous`` (its uncut one), or None where it cannot be patched.

    ``node_parent`` (N_new,): the node each node of the cut model copies (the identity over the old ones); the
    other arguments as simulate.multigrid.build_hierarchy takes them, of the cut model."""
    step = previous.fine_coarsening
    if step is None or previous.masked_transfers or any(previous.smoothing) or previous.fine_lattice is None:
        return None
    node_parent = np.asarray(node_parent, np.int64)
    n_old = step.weights.shape[0]
    hexes = np.asarray(hexes, np.int64)
    fine = dataclasses.replace(previous.fine_lattice, node_index=np.asarray(node_grid_index, np.int64),
                               elements=hexes)
    clones = np.arange(n_old, fine.n_nodes)
    changed = np.unique(np.concatenate([node_parent[clones], clones]))
    patched = patch_coarsening(step, fine, changed)
    if patched is None:
        return None
    new_step, Q = patched
    dof_mask = np.asarray(dof_mask, np.float64)
    old_mask = previous.fine_mask
    if old_mask is not None:  # a node whose support changed: its coarse nodes' rows change too
        moved = np.flatnonzero(np.any(dof_mask[:n_old] != old_mask[:n_old], axis=1))
        if moved.size:
            Q = np.union1d(Q, new_step.weights[moved].indices)
    C = constraints_matrix
    if C is not None and C.nnz == C.shape[0] and _identity_rows(C).all():
        C = None
    mask_flat = dof_mask.reshape(-1)
    P0 = (sparse.diags(mask_flat) @ _expand3(new_step.weights)).tocsr()
    P0.eliminate_zeros()
    A1 = _patched_operator(previous.operators[0], P0, _dofs(Q), fine, new_step, material, scale, K_elem, mass,
                           dof_mask, C, c_mass, c_stiff)
    rot_rows, rot_elems = rotation_map(new_step)
    prolongations, operators, weights = galerkin_levels(new_step.coarse, A1, coarsest_nodes, max_levels)
    return Hierarchy((P0, *prolongations), (A1, *operators), rot_rows, rot_elems,
                     (new_step.weights, *weights), dof_mask, (0.0,) * (len(operators) + 1),
                     fine_coarsening=new_step, fine_lattice=fine)


def patch_coarsening(step: Coarsening, fine: Lattice, changed: np.ndarray) -> tuple[Coarsening, np.ndarray] | None:
    """``step`` made for ``fine`` (the cut lattice: the same element boxes, new connectivity) where the nodes
    ``changed`` (cloned ones and their clones) were cut, and the coarse nodes whose operator rows change (Q).
    None: a cut element is as large as a coarse cell (not a small element of one)."""
    old = step.coarse
    cell = step.cell
    n_copies_old, n1_old = old.elements.shape[0], old.n_nodes
    is_changed = np.zeros(fine.n_nodes, bool)
    is_changed[changed] = True
    touched = is_changed[fine.elements].any(axis=1)
    if not touched.any():
        return dataclasses.replace(step, weights=_resized(step.weights, fine.n_nodes, n1_old)), np.zeros(0, np.int64)
    small = fine.size < cell
    if not small[touched].all() or cell <= 0:
        return None
    # 1. the cells holding a touched element, split into their pieces anew
    cell_index = fine.origin // cell
    dims = cell_index.max(axis=0) + 1
    key = np.where(small, np.ravel_multi_index(cell_index.T, dims), -1)
    region = small & np.isin(key, np.unique(key[touched]))
    old_copies = np.unique(step.element_copy[region])
    if not np.array_equal(np.isin(step.element_copy, old_copies), region):
        return None  # a copy of those cells holds an element of another cell: not a coarsening this code made
    reg = np.flatnonzero(region)
    piece = cell_pieces(fine.elements[reg], key[reg])
    n_pieces = int(piece.max()) + 1
    first = np.full(n_pieces, reg.size, np.int64)
    np.minimum.at(first, piece, np.arange(reg.size))
    piece_parent = step.element_copy[reg][first]
    if np.any(step.element_copy[reg] != piece_parent[piece]):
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
    element_copy = step.element_copy.copy()
    element_copy[reg] = piece_copy[piece]

    # 2. the corners to group again: every corner of the pieces, and the other copies' corners at their nodes
    affected = np.zeros(n1_old, bool)
    affected[old.elements[old_copies]] = True
    others = np.ones(n_copies_old, bool)
    others[old_copies] = False
    untouched = np.flatnonzero(others & affected[old.elements].any(axis=1))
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
    pairs = np.unique(fine.elements[elems].reshape(-1) * n_copies + np.repeat(element_copy[elems], 8))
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
    W_old = step.weights.tocoo()
    stays = ~np.isin(W_old.row, p_node[first_pair])
    W = sparse.csr_matrix((np.concatenate([W_old.data[stays], w[first_pair][keep_w]]),
                           (np.concatenate([W_old.row[stays], rows]), np.concatenate([W_old.col[stays], cols]))),
                          shape=(fine.n_nodes, n1))
    Q = np.union1d(np.flatnonzero(affected), np.arange(n1_old, n1))
    coarse = Lattice(node_index, elements, copy_origin, copy_size)
    return Coarsening(coarse, element_copy, W, cell), Q


def _patched_operator(A_old: sparse.csr_matrix, P0: sparse.csr_matrix, Qd: np.ndarray, fine: Lattice,
                      step: Coarsening, material, scale, K_elem, mass, dof_mask, C, c_mass: float,
                      c_stiff: float) -> sparse.csr_matrix:
    """A_1 with its rows and columns ``Qd`` (DoFs) made anew from the elements around them, the rest as in
    ``A_old``. Row q of P^T A P sums the elements with a node that interpolates from q (the fine nodes F of P's
    columns Qd), element by element as simulate.multigrid.fine_galerkin sums them all."""
    n1d = P0.shape[1]
    A_old = _resized(A_old, n1d, n1d)
    P_Q = P0.tocsc()[:, Qd]
    near = np.zeros(fine.n_nodes, bool)
    near[np.unique(P_Q.indices // 3)] = True
    if C is not None:  # an element sees a hanging node through its masters: the hanging nodes of F count too
        reach = np.unique(_expand3(C).tocsc()[:, _dofs(np.flatnonzero(near))].indices // 3)
        near[reach] = True
    elements = np.flatnonzero(near[fine.elements].any(axis=1))
    select = sparse.csr_matrix((np.ones(Qd.size), (np.arange(Qd.size), Qd)), shape=(Qd.size, n1d))
    K = fine_galerkin(fine, step, K_elem, material, scale, dof_mask, C, n1d // 3, elements=elements)
    R = c_stiff * (select @ K)
    if c_mass:
        masked_mass = np.repeat(np.asarray(mass, np.float64), 3) * np.asarray(dof_mask, np.float64).reshape(-1)
        R = R + c_mass * (P_Q.T @ sparse.diags(masked_mass) @ P0)
    R = sparse.csr_matrix(R)
    keep = np.ones(n1d)
    keep[Qd] = 0.0
    Z = sparse.diags(keep)
    R_full = (select.T @ R).tocsr()
    A = (Z @ A_old @ Z + R_full + (R_full @ Z).T).tocsr()
    return _with_unit_diagonal_on_empty(A)


def _dofs(nodes: np.ndarray) -> np.ndarray:
    return (3 * np.asarray(nodes, np.int64)[:, None] + np.arange(3)).reshape(-1)


def _resized(A: sparse.spmatrix, rows: int, cols: int) -> sparse.csr_matrix:
    """``A`` grown to (rows, cols) with empty rows and columns appended."""
    A = sparse.csr_matrix(A)
    if A.shape == (rows, cols):
        return A
    indptr = np.concatenate([A.indptr, np.full(rows - A.shape[0], A.indptr[-1], A.indptr.dtype)])
    return sparse.csr_matrix((A.data, A.indices, indptr), shape=(rows, cols))

