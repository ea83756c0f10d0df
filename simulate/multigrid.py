"""The geometric multigrid hierarchy over the hex lattice, built on the host (NumPy/SciPy).

Coarse levels aggregate the fine lattice 2x2x2 (voxel grids and octrees alike): the elements smaller
than a coarse cell are grouped by the cell that holds them, and the group is split into its connected
pieces (elements sharing a node), one coarse cell *copy* per piece, as Dick et al. (2011) do for cuts:
two pieces that touch only through void never share a coarse node, so the hierarchy never glues them.
Elements as large as a cell or larger pass through as their own copy. A fine node is interpolated
trilinearly from the corners of a copy that holds it; corners of two copies at one lattice point are
one coarse node when some fine node interpolates from both (the copies meet there), else two.

The prolongation P maps coarse nodes to the fine level's *independent* DoFs (its rows are zero on
prescribed and hanging DoFs, whose values the operator does not solve for), and the coarse operators
are Galerkin products P^T A P of the rest-state operator (R = I), which keeps every level symmetric
positive definite and material-aware at any stiffness contrast without a coarse material model.
Co-rotation reaches the coarse levels through one rotation per level-1 node (the polar part of the
rotations of the fine elements it interpolates): A_1(R) ~ D A_1(I) D^T, exact for a rigid rotation
(simulate.preconditioner applies it).

The fine Galerkin product is summed element by element: an element whose nodes are all independent
contributes W^T K_e W to its copy (W its 8x8 trilinear weights; elements of one material, size and
position in their cell share one product), the others (on supports or next to hanging nodes) go
through a sparse product of their own.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import linalg, sparse
from scipy.sparse import csgraph

from simulate.index_ranges import all_flagged, any_flagged, column_max, distinct, unique_rows
from simulate.row_patched import canonical_csr, take_rows, whole

#: stop coarsening at this many nodes (the coarsest level is solved by a dense factorisation)
COARSEST_NODES = 400
#: a coarsening that keeps more than this fraction of the nodes is not worth a level: aggregate wider
_MIN_REDUCTION = 0.6


@dataclass(frozen=True, eq=False)
class Lattice:
    """One level's elements as lattice boxes: what coarsening needs of a mesh."""

    node_index: np.ndarray  #: (N, 3) int64 lattice position of each node
    elements: np.ndarray  #: (E, 8) int64 node ids
    origin: np.ndarray  #: (E, 3) int64 lowest lattice corner of each element
    size: np.ndarray  #: (E,) int64 edge in lattice units

    @staticmethod
    def of_mesh(node_grid_index: np.ndarray, hexes: np.ndarray) -> Lattice:
        g = np.asarray(node_grid_index, np.int64)
        h = np.asarray(hexes, np.int64)
        corners = g[h]
        origin = corners.min(axis=1)
        size = (corners.max(axis=1) - origin)[:, 0]
        return Lattice(g, h, origin, size)

    @property
    def n_nodes(self) -> int:
        return int(self.node_index.shape[0])


@dataclass(frozen=True, eq=False)
class Coarsening:
    """One coarsening step: the copies made from a level's elements and the interpolation."""

    coarse: Lattice  #: the copies as the next level's elements
    element_copy: np.ndarray  #: (E,) copy each fine element went into
    weights: sparse.csr_matrix  #: (N_fine, N_coarse) trilinear weights (every fine node, hanging included)
    cell: int  #: the cell edge (lattice units) the small elements were grouped by
    #: (E,) :func:`cell_keys` of the fine elements (-1: larger than a cell), made once: a cut keeps every element's
    #: box and a copy appended at a coarser level its parent's, so a patch carries them (at 1M elements the keys
    #: anew were 14 ms of the fine level's 47 ms patch on the CPU)
    cell_key: np.ndarray

    def keys_for(self, fine: Lattice, element_parent: np.ndarray | None = None) -> np.ndarray:
        """The cell keys of ``fine``'s elements: this step's, and for elements appended past them their
        ``element_parent``'s."""
        n = self.cell_key.shape[0]
        if fine.elements.shape[0] == n:
            return self.cell_key
        return np.concatenate([self.cell_key, self.cell_key[np.asarray(element_parent, np.int64)[n:]]])

    def fine_nodes_onto(self, fine_elements: np.ndarray, coarse_nodes: np.ndarray) -> np.ndarray:
        """The fine nodes (sorted) of the elements (``fine_elements``: the fine level's, (E, 8)) whose copy has a
        corner among ``coarse_nodes``: every fine node whose weights reach one of them (a node's weights lie on
        the corners of a copy holding one of its elements), and some more. The rows of the weights to read for
        their columns ``coarse_nodes``, instead of the whole matrix."""
        at = np.zeros(self.coarse.n_nodes, bool)
        at[np.asarray(coarse_nodes, np.int64)] = True
        copies = any_flagged(at, self.coarse.elements)
        return distinct(fine_elements[copies[self.element_copy]])


def _trilinear(points: np.ndarray, origin: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(K, 8) weights of points in boxes (origin, size) on the box corners in CORNERS order."""
    t = (points - origin) / size[:, None].astype(np.float64)
    w = np.ones((points.shape[0], 8))
    for c, off in enumerate(CORNERS):
        for d in range(3):
            w[:, c] *= t[:, d] if off[d] else 1.0 - t[:, d]
    return w


#: lattice offsets of a copy's corners (unit cube), the order copies store their corner nodes in
CORNERS = np.array([[i, j, k] for k in (0, 1) for j in (0, 1) for i in (0, 1)], dtype=np.int64)


def cell_keys(origin: np.ndarray, cell: int, small: np.ndarray) -> np.ndarray:
    """(E,) int64: one key per lattice cell of edge ``cell`` (lattice units) for each ``small`` element (its lowest
    corner ``origin`` in it), -1 for the others. The cell's index is read column by column (index_ranges.
    column_max), not by ravel_multi_index and a strided max (1M elements: 20 ms of it)."""
    index = np.where(np.asarray(small)[:, None], origin // cell, 0)
    dims = column_max(index) + 1 if index.shape[0] else np.ones(3, np.int64)
    return np.where(small, (index[:, 0] * dims[1] + index[:, 1]) * dims[2] + index[:, 2], -1)


def coarsen(fine: Lattice, cell: int) -> Coarsening:
    """Aggregate ``fine`` into cells of edge ``cell`` (lattice units), one copy per connected piece."""
    E = fine.elements.shape[0]
    small = fine.size < cell
    cell_key = cell_keys(fine.origin, cell, small)
    key = np.where(small, cell_key, cell_key.max(initial=0) + 1 + np.arange(E))  # a large element: a cell alone
    copy = cell_pieces(fine.elements, key)
    node_of = fine.elements.reshape(-1)
    elem_of = np.repeat(np.arange(E), 8)
    n_copies = int(copy.max(initial=-1)) + 1
    first = np.full(n_copies, E, np.int64)
    np.minimum.at(first, copy, np.arange(E))
    copy_origin = np.where(small[first, None], fine.origin[first] // cell * cell, fine.origin[first])
    copy_size = np.where(small[first], cell, fine.size[first])

    # (fine node, copy) incidences and the node's weights on that copy's corners
    pair_key = node_of * n_copies + copy[elem_of]
    pairs = distinct(pair_key)
    p_node, p_copy = pairs // n_copies, pairs % n_copies
    w = _trilinear(fine.node_index[p_node].astype(np.float64), copy_origin[p_copy], copy_size[p_copy])
    # corner instances (copy, corner) -> one coarse node per lattice point where copies meet through a node
    inst = p_copy[:, None] * 8 + np.arange(8)[None, :]
    corner_point = copy_origin[:, None, :] + CORNERS[None] * copy_size[:, None, None]  # (C, 8, 3)
    point_of_inst = corner_point.reshape(-1, 3)
    nz = w > 1e-12
    rows = np.repeat(np.arange(len(pairs)), 8)[nz.reshape(-1)]
    inst_nz = inst.reshape(-1)[nz.reshape(-1)]
    n_inst = n_copies * 8
    root = corner_groups(p_node[rows], point_of_inst[inst_nz], inst_nz, n_inst)[1]
    # keep only instances some fine node reaches
    used = np.zeros(n_inst, bool)
    used[inst_nz] = True
    roots_used, coarse_of_root = np.unique(root[used], return_inverse=True)
    coarse_of_inst = np.full(n_inst, -1, np.int64)
    coarse_of_inst[np.flatnonzero(used)] = coarse_of_root
    # instances never reached (corners no fine node interpolates from) still name a node: the root's
    lookup = np.full(root.max(initial=0) + 1, -1, np.int64)
    lookup[roots_used] = np.arange(roots_used.size)
    unreached = ~used
    coarse_of_inst[unreached] = lookup[root[unreached]]
    n_coarse = int(roots_used.size)
    # unreached corners whose root is unreached too get fresh ids (copies need 8 corner nodes)
    fresh = coarse_of_inst < 0
    if fresh.any():
        u_roots, inv = np.unique(root[fresh], return_inverse=True)
        coarse_of_inst[fresh] = n_coarse + inv
        n_coarse += u_roots.size
    coarse_nodes = coarse_of_inst.reshape(n_copies, 8)
    node_index = np.zeros((n_coarse, 3), np.int64)
    node_index[coarse_nodes.reshape(-1)] = point_of_inst
    # one weight row per fine node: from its first copy (they agree where the copies meet)
    first_pair = np.unique(p_node, return_index=True)[1]
    sel = nz[first_pair]
    r = np.repeat(p_node[first_pair], 8).reshape(-1, 8)[sel]
    c = coarse_of_inst[inst[first_pair]][sel]
    W = sparse.csr_matrix((w[first_pair][sel], (r, c)), shape=(fine.n_nodes, n_coarse))
    coarse = Lattice(node_index, coarse_nodes, copy_origin, copy_size)
    return Coarsening(coarse, copy, W, cell, cell_key)


def cell_pieces(elements: np.ndarray, key: np.ndarray) -> np.ndarray:
    """(E,) the connected piece of each element (E, 8) within its cell ``key``: elements of one cell that share a
    node are one piece (numbered over all cells)."""
    E = elements.shape[0]
    node_of = elements.reshape(-1)
    elem_of = np.repeat(np.arange(E), 8)
    order = np.lexsort((key[elem_of], node_of))
    n_s, e_s = node_of[order], elem_of[order]
    same = (n_s[1:] == n_s[:-1]) & (key[e_s[1:]] == key[e_s[:-1]])
    graph = sparse.coo_matrix((np.ones(int(same.sum())), (e_s[:-1][same], e_s[1:][same])), shape=(E, E))
    return csgraph.connected_components(graph, directed=False)[1].astype(np.int64)


def corner_groups(node: np.ndarray, point: np.ndarray, instance: np.ndarray,
                  n_instances: int) -> tuple[int, np.ndarray]:
    """(count, group of each corner instance): the corner instances one fine node reaches at one lattice point are one
    coarse node. ``node``, ``point`` (K, 3), ``instance``: the (fine node, the instance's lattice point, instance)
    of every nonzero weight."""
    order = np.lexsort((point[:, 2], point[:, 1], point[:, 0], node))
    a, b = instance[order][:-1], instance[order][1:]
    n_s, pt_s = node[order], point[order]
    same = (n_s[1:] == n_s[:-1]) & np.all(pt_s[1:] == pt_s[:-1], axis=1)
    graph = sparse.coo_matrix((np.ones(int(same.sum())), (a[same], b[same])), shape=(n_instances, n_instances))
    return csgraph.connected_components(graph, directed=False)


def _expand3(W: sparse.spmatrix, dof_mask: np.ndarray | None = None) -> sparse.csr_matrix:
    """Scalar node weights -> DoF-wise (x, y, z interleaved) weights, rows masked by ``dof_mask``."""
    P = sparse.kron(sparse.csr_matrix(W), sparse.identity(3, format="csr"), format="csr")
    if dof_mask is not None:
        P = sparse.diags(np.asarray(dof_mask, np.float64).reshape(-1)) @ P
    return P.tocsr()


def assemble_elements(hexes: np.ndarray, blocks: np.ndarray, n_nodes: int) -> sparse.csr_matrix:
    """(3N, 3N) sum of element matrices ``blocks`` (E, 8, 8, 3, 3) on nodes ``hexes`` (E, 8).

    Summed as 3x3 node blocks (one sort of E * 64 block keys, then BSR to CSR), not as E * 576 scalar COO
    entries: measured 1.7 s instead of 12.8 s at 97k elements (CPU), equal to round-off."""
    hexes = np.asarray(hexes, np.int64)
    rows = np.repeat(hexes, 8, axis=1).reshape(-1)
    cols = np.tile(hexes, (1, 8)).reshape(-1)
    key = rows * n_nodes + cols
    order = np.argsort(key, kind="stable")  # stable: the sums' order, so the result, is fixed
    sorted_key = key[order]
    if sorted_key.size == 0:
        return sparse.csr_matrix((3 * n_nodes, 3 * n_nodes))
    start = np.flatnonzero(np.concatenate([[True], sorted_key[1:] != sorted_key[:-1]]))
    data = np.add.reduceat(np.asarray(blocks, np.float64).reshape(-1, 3, 3)[order], start, axis=0)
    block_row, block_col = np.divmod(sorted_key[start], n_nodes)
    indptr = np.searchsorted(block_row, np.arange(n_nodes + 1))
    return sparse.bsr_matrix((data, block_col, indptr), shape=(3 * n_nodes, 3 * n_nodes)).tocsr()


#: each hierarchy's own number (Hierarchy.token): what a patched one names its source by, without keeping it alive
_TOKENS = itertools.count()


@dataclass(frozen=True, eq=False)
class RowChanges:
    """Which rows of a patched hierarchy's matrices may differ from those of the hierarchy it was patched from
    (``source``: that one's token). Per operator (``operator_rows``, node rows) and per weights (``weight_rows``,
    fine-node rows): the rows made anew, sorted, every appended row among them; None where the level was built
    anew. Every other row equals the row of the same index before, entry for entry, so that a consumer holding
    the matrices before (the device cycle, simulate.preconditioner) copies those and converts only these."""

    source: int
    operator_rows: tuple[np.ndarray | None, ...]
    weight_rows: tuple[np.ndarray | None, ...]


@dataclass(frozen=True, eq=False)
class Hierarchy:
    """Prolongations and Galerkin operators of the levels below the (matrix-free) fine one.

    ``prolongations[l]`` maps level l+1 to level l (level 0 the fine one), DoF-wise (3 per node);
    ``operators[l]`` is level l+1's operator. The coarsest level's operator is factorised by the
    consumer. ``rotation_rows``/``rotation_elements``: for each level-1 node, the fine elements whose
    rotations make its own (CSR)."""

    prolongations: tuple[sparse.csr_matrix, ...]
    operators: tuple[sparse.csr_matrix, ...]
    rotation_rows: np.ndarray
    rotation_elements: np.ndarray
    #: the same prolongations as node weights (scalar, fine nodes x coarse nodes) and the fine level's DoF
    #: mask: prolongations[0] = mask * (weights[0] (x) I3), prolongations[l] = weights[l] (x) I3 below
    weights: tuple[sparse.csr_matrix, ...] = ()
    fine_mask: np.ndarray | None = None
    #: prolongation smoothing (smoothed aggregation's P = (I - omega D^-1 A) P_trilinear, D the point
    #: diagonal) per transfer, 0.0 where unsmoothed. The fine transfer (index 0) is smoothed on the fly by the
    #: consumer with the fine operator (``prolongations[0]`` is then the trilinear one); the coarser ones are
    #: smoothed in ``prolongations[l]`` already (their ``weights`` no longer describe them).
    smoothing: tuple[float, ...] = ()
    #: the fine nodes where the fine transfer is smoothed (smoothing[0]), bool (N,): a crack's nodes and the rings
    #: around them (:func:`crack_neighbourhood`); None: every node (or none, where smoothing[0] is 0)
    fine_smoothing_nodes: np.ndarray | None = None
    #: with ``fine_smoothing_nodes``: B = S D^-1 A (3N x 3N, rows only there), the rest-state fine operator's
    #: Jacobi-scaled rows, so that P_s = (I - smoothing[0] B) prolongations[0]: what the device cycle applies
    fine_smoothing_matrix: sparse.csr_matrix | None = None
    #: the nodes at a lattice point a cut copied (sorted ids): the crack that ``fine_smoothing_nodes`` grows from
    crack_core: np.ndarray | None = None
    #: the prolongations carry DoF masks on both sides (a rediscretised hierarchy's Dirichlet DoFs on every
    #: level): the consumer applies them as matrices, not through ``weights``
    masked_transfers: bool = False
    #: the fine level's coarsening (copies, element -> copy, weights): what a cut patches (:func:`patch_hierarchy`)
    fine_coarsening: Coarsening | None = None
    fine_lattice: Lattice | None = None  #: the fine level's element boxes (a cut keeps them)
    #: the coarsening of level l into level l + 1 for l = 1, 2, ... (Galerkin hierarchies): what a cut patches below
    coarsenings: tuple[Coarsening, ...] = ()
    #: the hierarchy a cut patched this one from: its coarsest operator, inverse and reference residual
    #: (:attr:`coarsest`). The coarsest inverse is then updated where rows changed instead of made anew
    coarsest_before: tuple[sparse.csr_matrix, np.ndarray, float] | None = None
    #: after a cut's patch: the rows that differ from the hierarchy before (None: built anew)
    changes: RowChanges | None = None
    #: this hierarchy's number (unique in the process; a replaced copy gets its own)
    token: int = field(init=False, default_factory=lambda: next(_TOKENS))

    @cached_property
    def coarsest(self) -> tuple[np.ndarray, float]:
        """(the dense inverse of the coarsest operator, the probe residual of the last inverse made anew in its chain
        of cuts), made once per hierarchy: after a cut, the inverse before is updated (:func:`updated_spd_inverse`,
        within UPDATE_GROWTH of that residual) where it can be, else made anew (:func:`dense_spd_inverse`). A pure
        function of the chain of hierarchies: a resumed run that replays its cuts makes the run's inverse bit for
        bit."""
        S = whole(self.operators[-1])
        if self.coarsest_before is not None:
            S_old, inverse_old, reference = self.coarsest_before
            if reference <= UPDATE_CEILING:
                updated = updated_spd_inverse(S_old, inverse_old, S, max(UPDATE_RESIDUAL, UPDATE_GROWTH * reference))
                if updated is not None:
                    return updated, reference
        inverse = dense_spd_inverse(S.toarray())
        return inverse, probe_residual(S, inverse)

    def fine_nodes_onto(self, transfer: int, coarse_nodes: np.ndarray) -> np.ndarray | None:
        """Coarsening.fine_nodes_onto of the transfer ``transfer`` (0: fine level to level 1); None where this
        hierarchy keeps no coarsening for it (rediscretised)."""
        steps = (self.fine_coarsening, *self.coarsenings)
        if transfer >= len(steps) or steps[transfer] is None or self.fine_lattice is None:
            return None
        fine_elements = self.fine_lattice.elements if transfer == 0 else steps[transfer - 1].coarse.elements
        return steps[transfer].fine_nodes_onto(fine_elements, coarse_nodes)

    @property
    def coarsest_inverse(self) -> np.ndarray:
        return self.coarsest[0]

    @property
    def n_levels(self) -> int:
        """Levels including the fine one."""
        return len(self.operators) + 1

    def level_nodes(self) -> list[int]:
        return [self.prolongations[0].shape[0] // 3] + [A.shape[0] // 3 for A in self.operators]


def fine_galerkin(lattice: Lattice, step: Coarsening, K_elem, material: np.ndarray, scale: np.ndarray,
                  dof_mask: np.ndarray, C: sparse.csr_matrix | None, n_coarse: int,
                  elements: np.ndarray | None = None) -> sparse.csr_matrix:
    """P^T C^T K C P of the fine stiffness, P = mask * W (DoF-wise), summed element by element (over
    ``elements`` only where given: a cut's patch sums the elements around the coarse nodes it recomputes).

    ``K_elem`` (M, 8, 8, 3, 3): reference element stiffness per material (element e's is scale_e K[m_e])."""
    hexes = lattice.elements
    chosen = np.arange(hexes.shape[0]) if elements is None else distinct(np.asarray(elements, np.int64))
    # plain: every node free and none hanging (the shared products apply), looked at on the chosen elements only
    plain = all_flagged(np.all(dof_mask > 0, axis=1), hexes[chosen])
    if C is not None:
        plain &= all_flagged(_identity_rows(C), hexes[chosen])
    copy_nodes = step.coarse.elements  # (C, 8)
    out = sparse.csr_matrix((3 * n_coarse, 3 * n_coarse))
    idx = chosen[plain]
    if idx.size:
        copy = step.element_copy[idx]
        size = lattice.size[idx]
        # elements of one material, size, node order and position in a copy of one size share W^T K W
        offsets = (lattice.node_index[hexes[idx]] - lattice.origin[idx, None, :]) // size[:, None, None]
        pattern = (offsets.reshape(idx.size, 24) << np.arange(24)).sum(axis=1)
        ratio = step.coarse.size[copy] // size
        pos = (lattice.origin[idx] - step.coarse.origin[copy]) // size[:, None]
        first, inv = unique_rows(np.stack([pattern, material[idx], size, ratio, pos[:, 0], pos[:, 1], pos[:, 2]],
                                          axis=1))
        e_rep = idx[first]
        pts = lattice.node_index[hexes[e_rep]].reshape(-1, 3).astype(np.float64)
        c_rep = copy[first]
        Wr = _trilinear(pts, np.repeat(step.coarse.origin[c_rep], 8, axis=0),
                        np.repeat(step.coarse.size[c_rep], 8)).reshape(-1, 8, 8)  # (U, 8 nodes, 8 corners)
        K = K_elem[material[e_rep]] * scale[e_rep, None, None, None, None]  # (U, 8, 8, 3, 3)
        T = np.einsum("uia,uijxy,ujb->uabxy", Wr, K, Wr, optimize=True).reshape(first.size, -1)
        # coarse element matrices: the count of each shared product per copy times the product
        copies, local = np.unique(copy, return_inverse=True)
        S = sparse.csr_matrix((np.ones(idx.size), (local, inv)), shape=(copies.size, first.size))
        Kc = np.asarray(S @ T).reshape(copies.size, 8, 8, 3, 3)
        out = out + assemble_elements(copy_nodes[copies], Kc, n_coarse)
    rest = chosen[~plain]
    if rest.size:
        out = out + _galerkin_of_elements(hexes[rest], K_elem[material[rest]] * scale[rest, None, None, None, None],
                                          step.weights, dof_mask, C, n_coarse)
    return out.tocsr()


def _galerkin_of_elements(hexes: np.ndarray, blocks: np.ndarray, weights, dof_mask: np.ndarray,
                          C: sparse.csr_matrix | None, n_coarse: int) -> sparse.csr_matrix:
    """(3 n_coarse, 3 n_coarse) P^T A P of the elements ``hexes`` (K, 8) with matrices ``blocks`` alone, P = C mask W
    (DoF-wise) read in the rows of their nodes and of those nodes' masters only: a refinement's patch sums ~20k
    such elements of a 122k-element mesh, where P made over every node cost most of the patch's time."""
    nodes, local = np.unique(np.asarray(hexes, np.int64), return_inverse=True)
    A = assemble_elements(local.reshape(-1, 8), blocks, nodes.size)
    mask = np.asarray(dof_mask, np.float64)
    if C is None:
        masters, C_near = nodes, None
    else:  # the element sees its hanging nodes through their masters
        C_rows = canonical_csr(C)[nodes]
        masters = distinct(C_rows.indices)
        C_near = C_rows[:, masters]
    W = take_rows(weights, masters)
    P = sparse.diags(mask[masters].reshape(-1)) @ _expand3(W)
    if C_near is not None:
        P = _expand3(C_near) @ P
    P = sparse.csr_matrix(P)
    return sparse.csr_matrix(P.T @ A @ P, shape=(3 * n_coarse, 3 * n_coarse))


def _identity_rows(C: sparse.csr_matrix) -> np.ndarray:
    """Nodes whose constraint row is themselves with weight 1 (not hanging)."""
    n = C.shape[0]
    ok = np.diff(C.indptr) == 1
    at = np.minimum(C.indptr[:-1], max(C.nnz - 1, 0))
    return ok & (C.indices[at] == np.arange(n)) & (C.data[at] == 1.0)


def build_hierarchy(node_grid_index: np.ndarray, hexes: np.ndarray, material: np.ndarray, scale: np.ndarray,
                    K_elem: np.ndarray, mass: np.ndarray, dof_mask: np.ndarray, constraints_matrix,
                    c_mass: float, c_stiff: float, coarsest_nodes: int = COARSEST_NODES,
                    max_levels: int = 12, smooth: bool = False, coarse: str = "galerkin",
                    lame: np.ndarray | None = None, K_lame: np.ndarray | None = None,
                    smoothing_weights: tuple[float, ...] = ()) -> Hierarchy:
    """The geometric hierarchy of the operator c_mass M + c_stiff C^T K C restricted to ``dof_mask``.

    ``mass``: (N,) lumped nodal masses as the fine operator has them (hanging masses on their masters);
    ``dof_mask`` (N, 3): 1 on the DoFs the fine solve solves for (0 on prescribed and hanging ones);
    ``constraints_matrix``: the (N, N) hanging-node interpolation (simulate.model.Constraints.matrix);
    ``smooth``: smooth every prolongation once with damped Jacobi (operator-dependent interpolation: a
    one-voxel stiff layer costs 54 instead of 16 CG iterations without it at 27k elements, contrast 1e4,
    benchmarks/RESULTS.md); it assembles the fine operator on the host (about 14 KB per element).
    ``coarse``: "galerkin" (P^T A P) or "rediscretised" (:func:`rediscretised_operator`, which needs ``lame``
    (M, 2) per material and ``K_lame`` (2, 8, 8, 3, 3), the level-0 element's stiffness for lambda = 1, mu = 0 and
    lambda = 0, mu = 1); the mass term and the smoothed option stay Galerkin.
    ``smoothing_weights``: omega per smoothed transfer where given (a cut keeps its hierarchy's: see
    simulate.hierarchy_patch), by power iteration for the others."""
    if coarse not in ("galerkin", "rediscretised"):
        raise ValueError(f"coarse operator {coarse!r}: expected galerkin or rediscretised")
    if coarse == "rediscretised" and smooth:
        raise ValueError("a rediscretised hierarchy has no smoothed prolongations: use the Galerkin one")
    fine = Lattice.of_mesh(node_grid_index, hexes)
    C = constraints_matrix
    if C is not None and C.nnz == C.shape[0] and _identity_rows(C).all():
        C = None
    cell = 2 * int(fine.size.min(initial=1))
    step = coarsen(fine, cell)
    while step.coarse.n_nodes > _MIN_REDUCTION * fine.n_nodes and cell < 2 * int(fine.size.max(initial=1)):
        cell *= 2
        step = coarsen(fine, cell)
    n1 = step.coarse.n_nodes
    mask_flat = np.asarray(dof_mask, np.float64).reshape(-1)
    P0 = (sparse.diags(mask_flat) @ _expand3(step.weights)).tocsr()
    P0.eliminate_zeros()
    smoothing = []
    if smooth:
        A_fine = assembled_operator(hexes, material, scale, K_elem, mass, dof_mask, C, c_mass, c_stiff)
        P0_smooth, omega = smoothed_prolongation(A_fine, P0, _given(smoothing_weights, 0))
        A1 = _with_unit_diagonal_on_empty((P0_smooth.T @ A_fine @ P0_smooth).tocsr())
        smoothing.append(omega)
        del A_fine
    elif coarse == "rediscretised":
        pattern, unit = fine_pattern(fine), float(fine.size[0] / scale[0]) if fine.size.size else 1.0
        copy_of_fine = step.element_copy
        mask = coarse_mask(step.weights, np.asarray(dof_mask, np.float64), P0)
        P0 = (P0 @ sparse.diags(mask.reshape(-1))).tocsr()  # a clamped coarse DoF takes no correction
        P0.eliminate_zeros()
        M = P0.T @ sparse.diags(np.repeat(mass, 3) * mask_flat) @ P0 if c_mass else None
        K1 = rediscretised_operator(step.coarse, material_mix(fine, copy_of_fine, step.coarse, material, lame),
                                    K_lame, pattern, unit)
        A1 = _masked(c_stiff * K1 + (c_mass * M if c_mass else 0.0), mask)
        smoothing.append(0.0)
    else:
        A1 = c_stiff * fine_galerkin(fine, step, K_elem, material, scale, dof_mask, C, n1)
        if c_mass:
            A1 = A1 + c_mass * (P0.T @ sparse.diags(np.repeat(mass, 3) * mask_flat) @ P0)
        A1 = _with_unit_diagonal_on_empty(A1.tocsr())
        smoothing.append(0.0)
    rot_rows, rot_elems = rotation_map(step)

    if coarse == "galerkin":
        lower = galerkin_levels(step.coarse, A1, coarsest_nodes, max_levels,
                                smoothing_weights[1:] if smooth else None)
        return Hierarchy((P0, *lower[0]), (A1, *lower[1]), rot_rows, rot_elems, (step.weights.tocsr(), *lower[2]),
                         np.asarray(dof_mask, np.float64), tuple(smoothing) + lower[3],
                         fine_coarsening=step, fine_lattice=fine, coarsenings=lower[4])
    # rediscretised: every level's stiffness from the fine elements' materials, the transfers masked
    prolongations, operators, weights = [P0], [A1], [step.weights.tocsr()]
    level = step.coarse
    while level.n_nodes > coarsest_nodes and len(operators) < max_levels - 1:
        nxt = next_coarsening(level)
        if nxt is None:
            break  # nothing left to aggregate
        copy_of_fine = nxt.element_copy[copy_of_fine]
        P = (sparse.diags(mask.reshape(-1)) @ _expand3(nxt.weights)).tocsr()
        mask = coarse_mask(nxt.weights, mask, P)
        P = (P @ sparse.diags(mask.reshape(-1))).tocsr()
        P.eliminate_zeros()
        M = P.T @ M @ P if c_mass else None  # the mass stays Galerkin: lumped masses carried down
        K_next = rediscretised_operator(nxt.coarse, material_mix(fine, copy_of_fine, nxt.coarse, material, lame),
                                        K_lame, pattern, unit)
        prolongations.append(P)
        operators.append(_masked(c_stiff * K_next + (c_mass * M if c_mass else 0.0), mask))
        weights.append(nxt.weights.tocsr())
        smoothing.append(0.0)
        level = nxt.coarse
    return Hierarchy(tuple(prolongations), tuple(operators), rot_rows, rot_elems, tuple(weights),
                     np.asarray(dof_mask, np.float64), tuple(smoothing), masked_transfers=True,
                     fine_coarsening=step, fine_lattice=fine)


def galerkin_levels(level: Lattice, A: sparse.csr_matrix, coarsest_nodes: int, max_levels: int,
                    smoothing_weights: tuple[float, ...] | None = None):
    """(prolongations, operators, weights, smoothing, coarsenings) of the Galerkin levels below ``level``
    (operator ``A``), until ``coarsest_nodes`` or ``max_levels`` levels in all (the fine one and ``level``
    counted). Trilinear transfers, or smoothed ones where ``smoothing_weights`` is given (omega per transfer;
    power iteration past its end)."""
    prolongations, operators, weights, smoothing, coarsenings = [], [], [], [], []
    while level.n_nodes > coarsest_nodes and len(operators) < max_levels - 2:
        nxt = next_coarsening(level)
        if nxt is None:
            break  # nothing left to aggregate
        P = _expand3(nxt.weights)
        omega = 0.0
        if smoothing_weights is not None:
            P, omega = smoothed_prolongation(A, P, _given(smoothing_weights, len(operators)))
        A = _with_unit_diagonal_on_empty((P.T @ A @ P).tocsr())
        prolongations.append(P)
        operators.append(A)
        weights.append(nxt.weights.tocsr())
        smoothing.append(omega)
        coarsenings.append(nxt)
        level = nxt.coarse
    return tuple(prolongations), tuple(operators), tuple(weights), tuple(smoothing), tuple(coarsenings)


def _given(values: tuple[float, ...], index: int) -> float | None:
    return float(values[index]) if index < len(values) and values[index] > 0 else None


def next_coarsening(level: Lattice) -> Coarsening | None:
    """The coarsening of ``level`` by the smallest cell that reduces it enough (None: nothing left to aggregate)."""
    cell = 2 * int(level.size.min(initial=1))
    nxt = coarsen(level, cell)
    while nxt.coarse.n_nodes > _MIN_REDUCTION * level.n_nodes and cell < 2 * int(level.size.max(initial=1)):
        cell *= 2
        nxt = coarsen(level, cell)
    return None if nxt.coarse.n_nodes > _MIN_REDUCTION * level.n_nodes else nxt


def rotation_map(step: Coarsening) -> tuple[np.ndarray, np.ndarray]:
    """(rows, elements) CSR: for each level-1 node, the fine elements of the copies that have it as a corner
    (their rotations make the node's own)."""
    corner = step.coarse.elements[step.element_copy].reshape(-1)  # element-major: a stable sort keeps e ascending
    # a counting sort by node (SciPy's COO to CSR, in C), stable: a copy's 8 corners are 8 nodes, so no (node,
    # element) pair comes twice; 5x faster than NumPy's stable argsort of 8M int64 corners at 1M elements
    by_node = sparse.csr_matrix((np.ones(corner.size, np.int8), (corner, np.arange(corner.size))),
                                shape=(step.coarse.n_nodes, max(corner.size, 1)))
    return by_node.indptr.astype(np.int32), (by_node.indices // 8).astype(np.int32)


def fine_pattern(lattice: Lattice) -> np.ndarray:
    """(8,) the CORNERS index of each node of an element in the mesh's node order (one order for all)."""
    offsets = (lattice.node_index[lattice.elements] - lattice.origin[:, None, :]) // lattice.size[:, None, None]
    corner = offsets[..., 0] + 2 * offsets[..., 1] + 4 * offsets[..., 2]
    if corner.size and not (corner == corner[:1]).all():
        raise ValueError("the elements have more than one node order: no rediscretised coarse operator")
    return corner[0] if corner.size else np.arange(8)


def material_mix(fine: Lattice, copy_of_fine: np.ndarray, coarse: Lattice, material: np.ndarray,
                 lame: np.ndarray) -> np.ndarray:
    """(C, 2) Voigt (volume-weighted) mean (lambda, mu) of the fine elements in each coarse copy, void as 0."""
    fraction = (fine.size.astype(np.float64) / coarse.size[copy_of_fine]) ** 3
    mix = np.zeros((coarse.elements.shape[0], 2))
    np.add.at(mix, copy_of_fine, fraction[:, None] * np.asarray(lame, np.float64)[material])
    return mix


def rediscretised_operator(coarse: Lattice, mix: np.ndarray, K_lame: np.ndarray, pattern: np.ndarray,
                           unit: float) -> sparse.csr_matrix:
    """The stiffness of the coarse copies as hexahedra of their own, each of its (lambda, mu) ``mix``.

    ``K_lame`` (2, 8, 8, 3, 3): the level-0 element's stiffness for (lambda, mu) = (1, 0) and (0, 1), nodes in
    the mesh's order, which ``pattern`` maps to CORNERS; a box ``size / unit`` times the level-0 one has that
    many times its stiffness. Hanging corners of copies of two sizes are not tied: on an octree's coarse levels
    this operator has cracks the Galerkin one has not."""
    K = np.zeros_like(K_lame)
    K[:, pattern[:, None], pattern[None, :]] = K_lame
    size = coarse.size.astype(np.float64) / unit
    blocks = size[:, None, None, None, None] * (mix[:, 0, None, None, None, None] * K[0]
                                               + mix[:, 1, None, None, None, None] * K[1])
    return assemble_elements(coarse.elements, blocks, coarse.n_nodes)


def coarse_mask(weights: sparse.csr_matrix, fine_mask: np.ndarray, P: sparse.csr_matrix) -> np.ndarray:
    """(N_coarse, 3) the DoFs a rediscretised coarse level solves for: a coarse node at the lattice point of a
    fine node takes that node's mask (injection: a clamped face stays clamped); any other is free where some
    fine DoF interpolates from it (``P``'s column is not empty)."""
    n_coarse = weights.shape[1]
    reached = (np.diff(sparse.csc_matrix(P).indptr) > 0).reshape(n_coarse, 3).astype(np.float64)
    W = weights.tocoo()
    at = W.data > 1.0 - 1e-12
    mask = reached.copy()
    coincident = np.zeros(n_coarse, bool)
    coincident[W.col[at]] = True
    mask[coincident] = 1.0
    np.minimum.at(mask, W.col[at], np.asarray(fine_mask, np.float64).reshape(-1, 3)[W.row[at]])
    return mask * reached


def _masked(A: sparse.spmatrix, mask: np.ndarray) -> sparse.csr_matrix:
    """mask A mask with a unit row on every masked or empty DoF."""
    m = sparse.diags(mask.reshape(-1))
    return _with_unit_diagonal_on_empty((m @ sparse.csr_matrix(A) @ m).tocsr())


def symmetric_pinv(S: np.ndarray, rtol: float = 1e-12) -> np.ndarray:
    """Pseudo-inverse of the symmetric positive semi-definite S (eigenvalues below rtol * the largest dropped):
    symmetric, and zero on S's null space (coarse DoFs of candidates pyamg dropped)."""
    w, V = np.linalg.eigh(0.5 * (S + np.swapaxes(S, -1, -2)))
    top = np.max(np.abs(w), axis=-1, keepdims=True)
    keep = w > rtol * np.maximum(top, 1e-300)
    inv = np.where(keep, 1.0 / np.where(keep, w, 1.0), 0.0)
    P = (V * inv[..., None, :]) @ np.swapaxes(V, -1, -2)
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def dense_spd_inverse(S: np.ndarray) -> np.ndarray:
    """Inverse of the symmetric positive (semi-)definite coarsest operator on its live DoFs (nonzero diagonal; the
    rows of candidates pyamg dropped are zero and stay so): L^-T L^-1 from the Cholesky factor, the eigenvalue
    pseudo-inverse where Cholesky fails (a singular level). Symmetric either way.

    LAPACK's potrf + potri is 2.3x faster here (1,029 DoFs: 52 ms against 118-126 ms, one BLAS thread,
    benchmarks.bench_coarsest_inverse) and as accurate, but kept out: the float32 run of bench_hard_cases' nu = 0.49
    hex8-bbar case, whose coarsest operator is nearly singular, then took 1,009 CG iterations instead of 93 (the
    inverse's rounding alone; with LAPACK's trtri for L^-1, 344). Iteration counts that hang on the last bits of
    the coarsest inverse are a fragility of that case, not fixed here (benchmarks/RESULTS.md, "The coarsest
    inverse")."""
    S = 0.5 * (S + S.T)
    live = np.flatnonzero(np.diag(S) > 0.0)
    sub = S[np.ix_(live, live)]
    try:
        L_inv = np.linalg.inv(np.linalg.cholesky(sub))
        inv = L_inv.T @ L_inv
    except np.linalg.LinAlgError:
        inv = symmetric_pinv(sub)
    out = np.zeros_like(S)
    out[np.ix_(live, live)] = 0.5 * (inv + inv.T)
    return out


#: an update of the coarsest inverse is taken where its probe residual |S (S^-1 v) - v| / |v| stays within
#: UPDATE_GROWTH times that of the last inverse made anew in its chain of cuts (or below UPDATE_RESIDUAL); the
#: residual of a factorisation anew is ~1e-14 on bench_cut's blocks and 2.9e-7 on the Armadillo's (condition
#: number 1.3e10), so a fixed bar would refuse every update of the one or let the other drift
UPDATE_RESIDUAL = 1e-10
UPDATE_GROWTH = 10.0
#: an inverse made anew with a probe residual above this (a pseudo-inverse: the operator is singular) is not updated
UPDATE_CEILING = 1e-4
#: and where at most this fraction of the coarsest DoFs changed (the update costs about 4 n^2 k against n^3 / 2)
UPDATE_SHARE = 0.25


def changed_rows(S_old: sparse.spmatrix, S: sparse.spmatrix) -> np.ndarray:
    """(n,) bool: rows C of ``S`` whose rows and columns hold every entry that differs from ``S_old`` (the first
    rows): the appended ones, those whose diagonal changed, and for any entry left, the one of its row and column
    with more entries changed. Outside C x C, S and S_old agree bit for bit."""
    S_old, S = whole(S_old), whole(S)
    n_old, n = S_old.shape[0], S.shape[0]
    differ = sparse.coo_matrix(S[:n_old, :n_old] - S_old)
    differ.eliminate_zeros()
    r, c = differ.row, differ.col
    changed = np.zeros(n, bool)
    changed[n_old:] = True
    changed[r[r == c]] = True
    count = np.bincount(r, minlength=n_old)
    left = ~changed[r] & ~changed[c]
    changed[np.where(count[r] >= count[c], r, c)[left]] = True
    return changed


def probe_residual(S: sparse.spmatrix, inverse: np.ndarray, seed: int = 0) -> float:
    """|S (inverse v) - v| / |v| for a random v on S's live DoFs (nonzero diagonal): how well ``inverse`` inverts."""
    live = np.flatnonzero(S.diagonal() > 0.0)
    v = np.zeros(S.shape[0])
    v[live] = np.random.default_rng(seed).standard_normal(live.size)
    return float(np.linalg.norm(S @ (inverse @ v) - v) / max(np.linalg.norm(v), 1e-300))


def updated_spd_inverse(S_old: sparse.spmatrix, inverse_old: np.ndarray, S: sparse.spmatrix,
                        tolerance: float = UPDATE_RESIDUAL, seed: int = 0) -> np.ndarray | None:
    """:func:`dense_spd_inverse` of ``S`` from that of ``S_old``, where ``S`` is ``S_old`` with some rows and
    columns changed and others appended (a cut's patched coarsest level), in O(n^2 k) for k changed rows; None
    where it cannot be (another size, a singular one before or after, too many rows changed, an update whose
    probe residual (:func:`probe_residual`) is above ``tolerance``): the caller inverts anew.

    The rows kept, R (:func:`changed_rows`: the others), have the same entries among themselves in S and S_old, bit
    for bit. Their block's inverse comes from the old inverse B as B_RR - B_RO B_OO^-1 B_OR (O: the old rows that
    changed), and S^-1 from it by the Schur complement of the changed rows C: T = S_CC - S_CR X S_RC with
    X = S_RR^-1, S^-1 = [[X + Y T^-1 Y^T, -Y T^-1], [.., T^-1]] for Y = X S_RC. That downdate cancels digits where
    S is ill-conditioned (a spectrum spread evenly over 1e8 can lose five); the probe residual is what guards it."""
    S_old, S = whole(S_old), whole(S)
    n_old, n = S_old.shape[0], S.shape[0]
    if n < n_old or inverse_old.shape != (n_old, n_old) or S.shape != (n, n):
        return None
    changed = changed_rows(S_old, S)
    diag_old, diag = S_old.diagonal(), S.diagonal()
    live_old, live = diag_old > 0.0, diag > 0.0
    k = int(changed.sum())
    if k == 0:
        return inverse_old.copy()
    if k > UPDATE_SHARE * n:
        return None
    keep = ~changed & live
    old_changed = np.flatnonzero(changed[:n_old] & live_old)
    new_changed = np.flatnonzero(changed & live)
    # in full n x n indexing, rows and columns outside ``keep`` zero where X acts: no n^2 gathers, only products
    B = np.zeros((n, n))
    B[:n_old, :n_old] = inverse_old
    try:  # X = S_RR^-1 = B_RR - W^T W, W = L^-1 B_OR with L L^T = B_OO (B's live block inverts S_old's)
        B_or = B[old_changed] * keep
        L = np.linalg.cholesky(B[np.ix_(old_changed, old_changed)])
        W = linalg.solve_triangular(L, B_or, lower=True) if old_changed.size else np.zeros((0, n))
        S_rc = S[:, new_changed].toarray() * keep[:, None]
        Y = (B @ S_rc) * keep[:, None] - W.T @ (W @ S_rc)  # X S_RC
        T = S[new_changed][:, new_changed].toarray() - S_rc.T @ Y
        L_T_inv = np.linalg.inv(np.linalg.cholesky(0.5 * (T + T.T)))
    except np.linalg.LinAlgError:
        return None
    T_inv = L_T_inv.T @ L_T_inv
    YT = Y @ T_inv
    B[changed] = 0.0
    B[:, changed] = 0.0
    out = B - W.T @ W + YT @ Y.T
    rows = -YT.T
    rows[:, new_changed] = T_inv
    out[new_changed] = rows
    out[:, new_changed] = rows.T
    out = 0.5 * (out + out.T)
    return out if probe_residual(S, out, seed) <= tolerance else None


def copied_lattice_nodes(node_index: np.ndarray) -> np.ndarray:
    """The nodes (sorted ids) that share their lattice point with another node: a cut's clones and the nodes they
    copy (simulate.cutting appends a clone at its parent's lattice point)."""
    index = np.asarray(node_index, np.int64)
    if index.shape[0] == 0:
        return np.zeros(0, np.int64)
    span = index.max(axis=0) - index.min(axis=0) + 1
    key = ((index[:, 2] - index[:, 2].min()) * span[1] + index[:, 1] - index[:, 1].min()) * span[0] \
        + index[:, 0] - index[:, 0].min()
    order = np.argsort(key, kind="stable")
    k = key[order]
    shared = np.zeros(k.size, bool)
    same = k[1:] == k[:-1]
    shared[1:] |= same
    shared[:-1] |= same
    return np.sort(order[shared])


def crack_neighbourhood(core: np.ndarray, hexes: np.ndarray, rings: int, n_nodes: int) -> np.ndarray:
    """Bool (N,): the nodes ``core`` and those ``rings`` rings of elements around them (a ring: every node of an
    element with a node already in)."""
    near = np.zeros(n_nodes, bool)
    near[np.asarray(core, np.int64)] = True
    for _ in range(rings):
        if not near.any():
            break
        near[np.asarray(hexes)[any_flagged(near, hexes)]] = True
    return near


def point_inverse_diagonal(A: sparse.csr_matrix) -> np.ndarray:
    """1 / diag(A), 1 where the diagonal is not positive (masked DoFs): the Jacobi inverse."""
    d = A.diagonal()
    out = np.ones_like(d)
    np.divide(1.0, d, out=out, where=d > 0)
    return out


def smoothing_weight(A: sparse.csr_matrix, iterations: int = 30, seed: int = 0) -> float:
    """omega = 4 / (3 lambda_max(D^-1 A)) (smoothed aggregation's choice), lambda by power iteration."""
    dinv = point_inverse_diagonal(A)
    x = np.random.default_rng(seed).standard_normal(A.shape[0])
    lam = 1.0
    for _ in range(iterations):
        x /= np.linalg.norm(x)
        x = dinv * (A @ x)
        lam = float(np.linalg.norm(x))
    return 4.0 / (3.0 * lam)


def smoothed_prolongation(A: sparse.csr_matrix, P: sparse.csr_matrix,
                          omega: float | None = None) -> tuple[sparse.csr_matrix, float]:
    """(I - omega D^-1 A) P and omega (:func:`smoothing_weight` where not given)."""
    if omega is None:
        omega = smoothing_weight(A)
    dinv = point_inverse_diagonal(A)
    return (P - omega * (sparse.diags(dinv) @ (A @ P))).tocsr(), omega


def assembled_operator(hexes, material, scale, K_elem, mass, dof_mask, C, c_mass: float,
                       c_stiff: float) -> sparse.csr_matrix:
    """mask (c_mass M + c_stiff C^T K C) mask, assembled (3N x 3N): the fine operator without its identity
    rows on masked DoFs."""
    n = int(np.asarray(dof_mask).shape[0])
    blocks = K_elem[material] * np.asarray(scale)[:, None, None, None, None]
    K = assemble_elements(np.asarray(hexes, np.int64), blocks, n)
    if C is not None:
        C3 = _expand3(C)
        K = (C3.T @ K @ C3).tocsr()
    m = sparse.diags(np.asarray(dof_mask, np.float64).reshape(-1))
    A = c_stiff * K
    if c_mass:
        A = A + c_mass * sparse.diags(np.repeat(mass, 3))
    return (m @ A @ m).tocsr()


def _with_unit_diagonal_on_empty(A: sparse.csr_matrix) -> sparse.csr_matrix:
    """Coarse DoFs no fine DoF interpolates from (all prescribed) get a decoupled unit row."""
    d = A.diagonal()
    empty = d == 0.0
    if empty.any():
        A = A + sparse.diags(empty.astype(np.float64))
    return A.tocsr()
