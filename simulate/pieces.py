"""Connected pieces of a hexahedral mesh and whether the boundary conditions hold each one (NumPy/SciPy).

A piece is a set of elements joined through shared nodes (26-connectivity of voxels: a shared corner
is enough, as the stiffness matrix couples it) and, in octree meshes, through hanging-node rows
(``u_h = sum w u_m`` ties a hanging node to its masters). A piece is *held* when its prescribed DoFs
stop all 6 rigid-body motions: the rank of the rigid modes (3 translations, 3 rotations) restricted
to those DoFs is 6. Rank 0: nothing holds it (a static solve is singular, a dynamic one lets it fall);
1..5: partly held, a mechanism (e.g. one fixed node leaves the 3 rotations about it free).

Pieces are numbered from 1 by decreasing element count (ties: the piece of the lower element id).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from simulate import hex8
from simulate.model import Constraints, HexMesh


@dataclass(frozen=True, eq=False)
class Pieces:
    element_piece: np.ndarray  #: (E,) int32 piece index (0-based; piece k is "piece k + 1" in messages)
    node_piece: np.ndarray  #: (N,) int32 piece index of each node, -1 for a node of no element
    elements: np.ndarray  #: (P,) int64 element count of each piece, decreasing
    volume: np.ndarray  #: (P,) float64 rest volume [m^3]
    lo: np.ndarray  #: (P, 3) float64 bounding box minimum of the piece's nodes [m]
    hi: np.ndarray  #: (P, 3) float64 bounding box maximum [m]
    labels: tuple[tuple[int, ...], ...]  #: sorted label values of each piece's elements

    @property
    def count(self) -> int:
        return int(self.elements.shape[0])


@dataclass(frozen=True, eq=False)
class HoldReport:
    rank: np.ndarray  #: (P,) int rank of the rigid modes on the piece's prescribed DoFs (0..6)
    prescribed: np.ndarray  #: (P,) int64 prescribed DoFs in the piece

    @property
    def held(self) -> np.ndarray:
        return self.rank == 6

    @property
    def unheld(self) -> np.ndarray:
        return self.rank == 0

    @property
    def partly(self) -> np.ndarray:
        return (self.rank > 0) & (self.rank < 6)

    def status(self, k: int) -> str:
        r = int(self.rank[k])
        return "held" if r == 6 else "unheld" if r == 0 else "partly held"


def find_pieces(mesh: HexMesh, constraints: Constraints | None = None) -> Pieces:
    """The connected pieces of ``mesh`` (elements joined through shared nodes and hanging-node rows)."""
    n, hexes = mesh.n_nodes, np.asarray(mesh.hexes, dtype=np.int64)
    e = hexes.shape[0]
    if e == 0:
        raise ValueError("the mesh has no element")
    # each element as a star from its first node: 7 edges per element join its 8 nodes
    rows = [np.repeat(hexes[:, 0], 7)]
    cols = [hexes[:, 1:].reshape(-1)]
    if constraints is not None and constraints.count:
        counts = np.diff(np.asarray(constraints.row_ptr, dtype=np.int64))
        rows.append(np.repeat(np.asarray(constraints.node, dtype=np.int64), counts))
        cols.append(np.asarray(constraints.master, dtype=np.int64))
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = sparse.coo_matrix((np.ones(r.size, dtype=np.int8), (r, c)), shape=(n, n)).tocsr()
    _, component = csgraph.connected_components(graph, directed=False)
    element_component = component[hexes[:, 0]]
    # renumber: by decreasing element count, ties by first element
    comps, first, counts = np.unique(element_component, return_index=True, return_counts=True)
    order = np.lexsort((first, -counts))
    rank_of = np.full(int(component.max()) + 1, -1, dtype=np.int64)
    rank_of[comps[order]] = np.arange(comps.size)
    element_piece = rank_of[element_component].astype(np.int32)
    node_piece = rank_of[component].astype(np.int32)  # -1 for nodes of no element
    p = comps.size
    elements = counts[order].astype(np.int64)

    vol_ref = abs(hex8.element_volume(mesh.reference_hex))
    element_volume = vol_ref * np.ldexp(1.0, 3 * np.asarray(mesh.level, dtype=np.int64))
    volume = np.bincount(element_piece, weights=element_volume, minlength=p)

    on = np.flatnonzero(node_piece >= 0)
    by = on[np.argsort(node_piece[on], kind="stable")]
    starts = np.searchsorted(node_piece[by], np.arange(p))
    x = np.asarray(mesh.nodes, dtype=np.float64)[by]
    lo, hi = np.minimum.reduceat(x, starts, axis=0), np.maximum.reduceat(x, starts, axis=0)

    label = np.asarray(mesh.label, dtype=np.int64)
    pairs = np.unique(np.stack([element_piece.astype(np.int64), label], axis=1), axis=0)
    cut = np.searchsorted(pairs[:, 0], np.arange(1, p))
    labels = tuple(tuple(int(v) for v in chunk) for chunk in np.split(pairs[:, 1], cut))
    return Pieces(element_piece=element_piece, node_piece=node_piece, elements=elements, volume=volume,
                  lo=lo, hi=hi, labels=labels)


def hold_report(pieces: Pieces, mesh: HexMesh, free_mask: np.ndarray) -> HoldReport:
    """For each piece, the rank (0..6) of the rigid-body modes restricted to its prescribed DoFs
    (``free_mask`` (N, 3): 0 = prescribed, as simulate.boundary.resolve gives it)."""
    free_mask = np.asarray(free_mask)
    p = pieces.count
    node, comp = np.nonzero(free_mask == 0)
    piece = pieces.node_piece[node].astype(np.int64)
    keep = piece >= 0
    node, comp, piece = node[keep], comp[keep], piece[keep]
    prescribed = np.bincount(piece, minlength=p).astype(np.int64)
    rank = np.zeros(p, dtype=np.int64)
    if node.size == 0:
        return HoldReport(rank=rank, prescribed=prescribed)
    # rigid mode j at DoF (i, d): translations e_d; rotations (w x (x_i - c))_d, with x scaled by the
    # piece's size so that the 6 columns are alike in magnitude
    centre = 0.5 * (pieces.lo + pieces.hi)
    size = np.maximum(np.linalg.norm(pieces.hi - pieces.lo, axis=1), 1e-300)
    y = (np.asarray(mesh.nodes, dtype=np.float64)[node] - centre[piece]) / size[piece][:, None]
    modes = np.zeros((node.size, 6))
    modes[np.arange(node.size), comp] = 1.0
    # rotation about axis a moves component d by (e_a x y)_d
    for a in range(3):
        e_a = np.zeros(3)
        e_a[a] = 1.0
        modes[:, 3 + a] = np.cross(e_a, y)[np.arange(node.size), comp]
    gram = np.zeros((p, 6, 6))
    for i in range(6):
        for j in range(i, 6):
            gram[:, i, j] = gram[:, j, i] = np.bincount(piece, weights=modes[:, i] * modes[:, j], minlength=p)
    has = prescribed > 0
    eig = np.linalg.eigvalsh(gram[has])
    top = eig.max(axis=1, keepdims=True)
    rank[has] = np.count_nonzero(eig > 1e-10 * top, axis=1)
    return HoldReport(rank=rank, prescribed=prescribed)
