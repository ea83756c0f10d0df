"""Deflation of the rigid motions of small stiff clusters (``solver.deflation``): a wrapper around any
preconditioner of the PCG (Jacobi, multigrid, AMG) for segmentations where stiff tissue touches the rest
through edges and corners.

Why: in a voxel segmentation a stiff material (white matter at 1e9 Pa among grey matter at 5e4 and CSF at 1e3)
breaks into many face-connected clusters that hang on each other or on the main body by one edge or one corner:
on the MNI152 octree at 6 mm, 78 clusters of white matter, 66 of them single voxels. Each can turn about its
hinge held only by the soft tissue around it: six modes per cluster whose energy is the soft tissue's while
their nodes' diagonal is the stiff tissue's, so that D^-1 A has eigenvalues ~1e-6 there. No smoother reduces
them (a node's move is stiff) and a coarse cell spanning several tissues does not represent them. The power
iteration of one V-cycle converges onto them (tests/test_deflation.py). A static solve there: 440 multigrid CG
iterations, 160 with them deflated (host, benchmarks/RESULTS.md "Real data").

What: Z (3N x 6k) holds the six rigid-body modes (simulate.amg.rigid_body_modes) of each of the k clusters, on
the cluster's nodes, masked to the DoFs the solve solves for and orthonormalised per cluster; with the rest-state
operator A_0, E = Z^T A_0 Z (dense, inverted once in float64). The preconditioner is the balancing (A-DEF2,
Tang, Nabben, Vuik & Erlangga 2009) form

    M_D^-1 = (I - Z E^-1 Z^T A_0) M^-1 (I - A_0 Z E^-1 Z^T) + Z E^-1 Z^T,

which is symmetric and positive definite for any SPD M and any symmetric A_0 with E SPD (so CG stays valid
also when the step's operator is the rotated one, not A_0), and which needs no special start vector.

Which clusters (:func:`stiff_clusters`): for every material, the face-connected components (elements sharing
four nodes) of its elements that touch (share a node with) an element at least ``ratio`` times softer, the main
body of a tissue included (on the MNI152 octree at 6 mm: 126 multigrid CG iterations without the 2,698-element
main white-matter body, 101 with it). A node shared by several clusters (a hinge) takes 1/m of each one's modes,
a partition of unity: then a mechanism (every cluster rigid, the hinges continuous) lies in the span exactly
(on the chains of tests/test_deflation.py: multigrid 647 CG iterations without the weights, 51 with them).

Co-rotation: the warped operator R K R^T has the rest modes turned as its near-null space, so at every
rotation update each cluster's modes are turned by its rotation (the polar part of the sum of its elements'
rotations) and A_R Z and E probed again with the matrix-free operator (TurnedModes, once per state for the
cycles of every precision). Stale rest
modes under a 1.2 rad rotation did not converge in 20,000 iterations where turned ones took 303
(tests/test_deflation.py); in the 6 mm MNI152 load step the solves after the first took 366-431 iterations
with stale modes, 147-165 refreshed.

Set-up on the host (NumPy/SciPy; the products A Z by probing the caller's matrix-free operator, one product per
colour of clusters with disjoint supports and per mode); the device part with warp.sparse BSR products of 3x6
blocks, E^-1 applied in float64.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import warp as wp
import warp.sparse as wps
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from simulate.amg import rigid_body_modes
from simulate.index_ranges import any_flagged, distinct
from simulate.multigrid import dense_spd_inverse
from simulate.kernels import multigrid as mgk
from simulate.kernels import smoothing as vk
from simulate.preconditioner import run_as_graph

__all__ = ["DEFLATION_RATIO", "FRAGMENT_ELEMENTS", "DeflatedPreconditioner", "DeflationSpace", "TurnedModes",
           "StiffComponents", "build_deflation", "stiff_clusters", "stiff_components"]

#: a cluster is deflated when it touches an element this many times softer (the MNI152 case: WM 1e9 in GM 5e4,
#: contrast 2e4; GM in CSF, contrast 50, is left to the smoother)
DEFLATION_RATIO = 100.0
#: deflate only where some cluster is this small (a fragment hinged on the rest, as segmentations make): a
#: stiff body that is all one piece (the steak's bone) is the coarse levels' work, and each refresh of the
#: modes under rotation costs 6 products per colour and their host transfers
FRAGMENT_ELEMENTS = 64
#: at most this many deflation vectors (6 per cluster): E^-1 is dense (8 B x this^2 = 288 MB at the limit)
DEFLATION_MAX_VECTORS = 6000
WIDTH = 6  #: modes per cluster


def _components(hexes: np.ndarray, n_nodes: int, shared: int) -> np.ndarray:
    """Component label per element of the graph 'elements share at least ``shared`` nodes'."""
    m = hexes.shape[0]
    EN = sparse.csr_matrix((np.ones(8 * m), (np.repeat(np.arange(m), 8), hexes.reshape(-1))), shape=(m, n_nodes))
    S = (EN @ EN.T).tocoo()
    keep = S.data >= shared
    G = sparse.csr_matrix((np.ones(int(keep.sum())), (S.row[keep], S.col[keep])), shape=(m, m))
    return connected_components(G, directed=False)[1]


@dataclass(frozen=True, eq=False)
class StiffComponents:
    """What :func:`stiff_clusters` reads of a mesh, kept so that a cut updates it where it cut
    (:meth:`after_cut`): each node's softest modulus around it (``softest``) and, for the elements of the
    materials that touch an element ``ratio`` times softer somewhere, their face-connected component of their
    material (``label``, ids unique over materials; -1 for the other materials' elements, which a cut never makes
    stiff: it only separates, so a node's softest neighbour never gets softer)."""

    hexes: np.ndarray  #: (E, 8) node ids (int64 as found, the cut mesh's int32 after a cut)
    material: np.ndarray  #: (E,)
    moduli: np.ndarray  #: Young's modulus per material index
    ratio: float
    softest: np.ndarray  #: (N,)
    label: np.ndarray  #: (E,) int64
    #: (E,) bool: the element touches one at least ``ratio`` times softer (through a node)
    touches: np.ndarray | None = None

    def __post_init__(self):
        if self.touches is None:
            object.__setattr__(self, "touches", _touches_softer(self.softest, self.hexes,
                                                                self.moduli[self.material], self.ratio))

    def _wanted(self):
        """Per material that has clusters: (its elements, their labels, the clusters' labels in order)."""
        for mi in distinct(self.material):
            elements = np.flatnonzero(self.material == mi)
            if elements.size == 0 or self.label[elements[0]] < 0:
                continue
            touches = self.touches[elements]
            if not touches.any():
                continue
            label = self.label[elements]
            wanted = distinct(label[touches])
            first = np.full(int(label.max()) + 1, elements.size, np.int64)
            np.minimum.at(first, label, np.arange(elements.size))
            yield elements, label, wanted[np.argsort(first[wanted])]  # by smallest element: connected_components'

    def _sizes(self) -> np.ndarray:
        return np.bincount(self.label[self.label >= 0]) if (self.label >= 0).any() else np.zeros(0, np.int64)

    def smallest(self) -> int | None:
        """The element count of the smallest cluster (None: no cluster), without listing them."""
        sizes = self._sizes()
        counts = [int(sizes[wanted].min()) for _, _, wanted in self._wanted() if wanted.size]
        return min(counts) if counts else None

    def clusters(self, max_elements: int | None = None) -> list[np.ndarray]:
        """Element ids of every face-connected cluster of one material that touches an element at least ``ratio``
        times softer (and has at most ``max_elements`` elements, when given), in a fixed order (material, then
        smallest element id)."""
        sizes = self._sizes()
        return [elements[label == c] for elements, label, wanted in self._wanted() for c in wanted
                if max_elements is None or sizes[c] <= max_elements]

    def after_cut(self, hexes: np.ndarray, node_parent: np.ndarray) -> StiffComponents:
        """These components for the cut mesh ``hexes`` (the same elements, nodes cloned and appended,
        ``node_parent`` naming where each came from): the softest modulus anew at the cloned nodes and their
        clones, and the components that hold an element on one of them split anew; the rest kept. Equal to
        :func:`stiff_components` of the cut mesh but for the labels' numbering (clusters() gives the same)."""
        hexes = np.asarray(hexes)  # as given (int32 from a cut): not copied to int64, a pass over the body
        node_parent = np.asarray(node_parent, np.int64)
        n_old, n = self.softest.size, node_parent.size
        changed = np.zeros(n, bool)
        changed[n_old:] = True
        changed[node_parent[n_old:]] = True
        touched = np.flatnonzero(any_flagged(changed, hexes))
        softest = np.concatenate([self.softest, np.empty(n - n_old)])
        softest[changed] = np.inf  # every element around a changed node is among the touched ones
        np.minimum.at(softest, hexes[touched].reshape(-1),
                      np.repeat(np.asarray(self.moduli, np.float64)[self.material[touched]], 8))
        label = self.label.copy()
        affected = distinct(label[touched])
        affected = affected[affected >= 0]
        if affected.size:
            redo = np.flatnonzero(np.isin(label, affected))
            next_id = int(label.max()) + 1
            for mi in distinct(self.material[redo]):
                e = redo[self.material[redo] == mi]
                sub = _components(hexes[e], n, shared=4)
                label[e] = next_id + sub
                next_id += int(sub.max()) + 1
        touches = self.touches.copy()  # anew where a node's softest modulus can have changed: the touched elements
        touches[touched] = _touches_softer(softest, hexes[touched], self.moduli[self.material[touched]], self.ratio)
        return StiffComponents(hexes, self.material, self.moduli, self.ratio, softest, label, touches)


def _touches_softer(softest: np.ndarray, hexes: np.ndarray, modulus: np.ndarray, ratio: float) -> np.ndarray:
    """(E,) bool: the softest modulus at an element's nodes is at least ``ratio`` times below its ``modulus``. The
    minimum is taken corner by corner (a pass per corner, not a reduction over each row's 8 values: 26 ms against
    56 ms for 750k elements)."""
    lowest = np.take(softest, hexes[:, 0])
    for corner in range(1, hexes.shape[1]):
        np.minimum(lowest, np.take(softest, hexes[:, corner]), out=lowest)
    return lowest * ratio <= modulus


def stiff_components(hexes: np.ndarray, material: np.ndarray, moduli: np.ndarray, n_nodes: int,
                     ratio: float = DEFLATION_RATIO) -> StiffComponents:
    """The StiffComponents of a mesh (``moduli``: Young's modulus per material index)."""
    hexes = np.asarray(hexes, np.int64)
    material = np.asarray(material)
    moduli = np.asarray(moduli, np.float64)
    # the softest modulus each node touches
    softest = np.full(n_nodes, np.inf)
    np.minimum.at(softest, hexes.reshape(-1), np.repeat(moduli[material], 8))
    label = np.full(material.shape[0], -1, np.int64)
    components = StiffComponents(hexes, material, moduli, float(ratio), softest, label)
    next_id = 0
    for mi in distinct(material):
        elements = np.flatnonzero(material == mi)
        if not components.touches[elements].any():
            continue
        sub = _components(hexes[elements], n_nodes, shared=4)
        label[elements] = next_id + sub
        next_id += int(sub.max()) + 1
    return components


def stiff_clusters(hexes: np.ndarray, material: np.ndarray, moduli: np.ndarray, n_nodes: int,
                   ratio: float = DEFLATION_RATIO, max_elements: int | None = None) -> list[np.ndarray]:
    """Element ids of every face-connected cluster of one material that touches an element at least ``ratio``
    times softer (and has at most ``max_elements`` elements, when given), in a fixed order (material, then
    smallest element id). ``moduli``: Young's modulus per material index."""
    return stiff_components(hexes, material, moduli, n_nodes, ratio).clusters(max_elements)


@dataclass(frozen=True, eq=False)
class DeflationSpace:
    """The rest state's deflation data (host, float64), for :class:`DeflatedPreconditioner`.

    ``Z`` (3N x 6k) the modes; ``AZ`` = A_0 Z and ``E_inverse`` = (Z^T A_0 Z)^-1; ``clusters`` the element ids of
    each cluster (for its rotation), ``supports`` the nodes where A Z of each cluster can be nonzero (its nodes'
    elements' nodes, hanging ones through their masters), ``colours`` clusters whose supports do not overlap,
    probed with one product per mode."""

    Z: sparse.csr_matrix
    AZ: sparse.csr_matrix
    E_inverse: np.ndarray
    clusters: tuple[np.ndarray, ...]
    supports: tuple[np.ndarray, ...]
    colours: tuple[np.ndarray, ...]
    dof_mask: np.ndarray  #: (3N,) 1 on the DoFs the solve solves for
    setup_s: float = 0.0

    @property
    def n_clusters(self) -> int:
        return len(self.clusters)

    @property
    def cluster_elements(self) -> tuple[int, ...]:
        """Elements per cluster."""
        return tuple(int(e.size) for e in self.clusters)

    @property
    def n_vectors(self) -> int:
        return int(self.Z.shape[1])


def _supports(hexes: np.ndarray, cluster_nodes: list[np.ndarray], n: int, constraints_matrix) -> list[np.ndarray]:
    """Per cluster the rows where C^T K C Z_c can be nonzero (see DeflationSpace)."""
    EN = sparse.csr_matrix((np.ones(hexes.size), (np.repeat(np.arange(hexes.shape[0]), 8), hexes.reshape(-1))),
                           shape=(hexes.shape[0], n))
    C = None if constraints_matrix is None else sparse.csr_matrix(constraints_matrix)
    out = []
    for nodes in cluster_nodes:
        x = np.zeros(n)
        x[nodes] = 1.0
        if C is not None:
            x = C @ x  # the hanging nodes that interpolate from the cluster
        y = EN.T @ (EN @ (x != 0).astype(np.float64))  # the nodes of the elements around them
        if C is not None:
            y = C.T @ y + y  # hanging rows go to their masters (and keep their own, which the mask zeroes)
        out.append(np.flatnonzero(y))
    return out


def _colour(supports: list[np.ndarray], n: int) -> list[np.ndarray]:
    """Greedy colouring: clusters of one colour have disjoint supports (their products can share one probe)."""
    taken: list[np.ndarray] = []
    members: list[list[int]] = []
    for c, rows in enumerate(supports):
        for k, t in enumerate(taken):
            if not t[rows].any():
                t[rows] = True
                members[k].append(c)
                break
        else:
            t = np.zeros(n, bool)
            t[rows] = True
            taken.append(t)
            members.append([c])
    return [np.array(m, np.int64) for m in members]


def probe_products(Z: sparse.csr_matrix, supports, colours, apply, n: int) -> tuple[sparse.csr_matrix, np.ndarray]:
    """(A Z, (Z^T A Z)^-1) with one product ``apply`` (x (N, 3) -> A x) per colour and mode: the probe is the sum of
    the colour's clusters' columns of that mode, and each cluster keeps the product on its own support."""
    Zc = sparse.csc_matrix(Z)
    rows, cols, vals = [], [], []
    for members in colours:
        for m in range(WIDTH):
            idx = WIDTH * members + m
            probe = np.asarray(Zc[:, idx].sum(axis=1)).reshape(n, 3)
            y = np.asarray(apply(probe), np.float64).reshape(n, 3)
            for c in members:
                sup = supports[c]
                dof = (3 * sup[:, None] + np.arange(3)).reshape(-1)
                rows.append(dof)
                cols.append(np.full(dof.size, WIDTH * c + m))
                vals.append(y[sup].reshape(-1))
    AZ = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=Z.shape)
    E = (Z.T @ AZ).toarray()
    return AZ, dense_spd_inverse(E)


def build_deflation(nodes: np.ndarray, hexes: np.ndarray, material: np.ndarray, moduli: np.ndarray,
                    dof_mask: np.ndarray, constraints_matrix, apply, ratio: float = DEFLATION_RATIO,
                    max_vectors: int = DEFLATION_MAX_VECTORS,
                    components: StiffComponents | None = None) -> DeflationSpace | None:
    """The deflation space of the operator A_0 (``apply``: x (N, 3) -> A_0 x, the rest state's product on the DoFs
    of ``dof_mask``, (N, 3), 1 where the solve solves for it), or None when the mesh has no stiff cluster of at
    most FRAGMENT_ELEMENTS elements.
    ``moduli``: E per material; ``constraints_matrix``: the (N, N) hanging-node interpolation or None. Raises
    ValueError when the clusters would need more than ``max_vectors`` vectors. ``components``: the mesh's
    StiffComponents where the caller has them (after a cut: updated from those before), else found here."""
    t0 = time.perf_counter()
    n = int(np.asarray(nodes).shape[0])
    if components is None:
        components = stiff_components(hexes, material, moduli, n, ratio)
    smallest = components.smallest()
    if smallest is None or smallest > FRAGMENT_ELEMENTS:
        return None  # (known from the sizes: the clusters are listed only where some are deflated)
    hexes = np.asarray(hexes, np.int64)
    clusters = components.clusters()
    if WIDTH * len(clusters) > max_vectors:
        raise ValueError(f"solver.deflation: {len(clusters)} stiff clusters need {WIDTH * len(clusters)} vectors, "
                         f"more than {max_vectors} (set solver.deflation: off)")
    mask = np.asarray(dof_mask, np.float64)
    cluster_nodes = [distinct(hexes[e]) for e in clusters]
    # a node shared by several clusters (a hinge) takes 1/m of each one's modes: a partition of unity over the
    # clusters, so that a mechanism (each cluster rigid, the hinges continuous) is in the span exactly
    multiplicity = np.bincount(np.concatenate(cluster_nodes), minlength=n).astype(np.float64)
    rows, cols, vals = [], [], []
    for c, cn in enumerate(cluster_nodes):
        weight = (mask[cn] / multiplicity[cn, None])
        B = rigid_body_modes(np.asarray(nodes)[cn], weight).reshape(len(cn) * 3, WIDTH)
        # orthonormal per cluster; a mode the mask removes (a clamped cluster) becomes a zero column
        w, V = np.linalg.eigh(B.T @ B)
        live = w > 1e-10 * max(float(w.max()), 1e-300)
        Q = B @ (V[:, live] / np.sqrt(w[live]))
        Q = np.concatenate([Q, np.zeros((Q.shape[0], WIDTH - Q.shape[1]))], axis=1)
        dof = (3 * cn[:, None] + np.arange(3)).reshape(-1)
        r, k = np.nonzero(Q)
        rows.append(dof[r])
        cols.append(WIDTH * c + k)
        vals.append(Q[r, k])
    Z = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                          shape=(3 * n, WIDTH * len(clusters)))
    supports = _supports(hexes, cluster_nodes, n, constraints_matrix)
    colours = _colour(supports, n)
    AZ, E_inv = probe_products(Z, supports, colours, apply, n)
    return DeflationSpace(Z, AZ, E_inv, tuple(clusters), tuple(supports), tuple(colours), mask.reshape(-1),
                          time.perf_counter() - t0)


def rotated_modes(Z: sparse.csr_matrix, R_cluster: np.ndarray, dof_mask: np.ndarray) -> sparse.csr_matrix:
    """Z with each cluster's columns turned by its rotation, node block by node block (R Z_c: the rigid modes
    of the warped operator R K R^T are the rest ones turned), masked to ``dof_mask`` (3N,) again."""
    coo = sparse.coo_matrix(Z)
    node, comp, cluster = coo.row // 3, coo.row % 3, coo.col // WIDTH
    rows, cols, vals = [], [], []
    for d in range(3):  # entry (3i + comp, col) feeds rows 3i + d with R[d, comp]
        rows.append(3 * node + d)
        cols.append(coo.col)
        vals.append(R_cluster[cluster, d, comp] * coo.data)
    out = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=Z.shape)
    out.sum_duplicates()
    return (sparse.diags(np.asarray(dof_mask, np.float64)) @ out).tocsr()


class _BlockPattern:
    """A warp.sparse BSR matrix whose blocks (every (block row, block column) pair given, zero ones kept) stay
    where they are: :meth:`set` writes new values into the same arrays, so that CUDA graphs captured with the
    matrix (the PCG's iteration blocks hold the preconditioner's launches) stay valid."""

    def __init__(self, block_rows: np.ndarray, block_cols: np.ndarray, shape: tuple[int, int],
                 blocksize: tuple[int, int], dtype, device):
        order = np.lexsort((block_cols, block_rows))  # CSR order: the order warp.sparse stores them in
        self.rows, self.cols = block_rows[order].astype(np.int64), block_cols[order].astype(np.int64)
        self.blocksize, self.dtype = blocksize, dtype
        scalar = wp.dtype_from_numpy(np.dtype(dtype))
        self.block = wp.types.matrix(blocksize, scalar)
        self.matrix = wps.bsr_zeros(shape[0] // blocksize[0], shape[1] // blocksize[1], block_type=self.block,
                                    device=device)
        wps.bsr_set_from_triplets(self.matrix, wp.array(self.rows.astype(np.int32), dtype=wp.int32, device=device),
                                  wp.array(self.cols.astype(np.int32), dtype=wp.int32, device=device),
                                  wp.zeros(self.rows.size, dtype=self.block, device=device),
                                  prune_numerical_zeros=False)
        br, bc = blocksize
        self._ri = (br * self.rows[:, None, None] + np.arange(br)[None, :, None] + 0 * np.arange(bc)).reshape(-1)
        self._ci = (bc * self.cols[:, None, None] + 0 * np.arange(br)[None, :, None] + np.arange(bc)).reshape(-1)

    def set(self, M) -> None:
        """The blocks' values from the scipy (or dense) matrix M; M must be zero outside the pattern."""
        if sparse.issparse(M):
            v = np.asarray(sparse.csr_matrix(M)[self._ri, self._ci]).reshape(-1)
        else:
            v = np.asarray(M)[self._ri, self._ci]
        self.matrix.values[: self.rows.size].assign(
            np.ascontiguousarray(v.reshape(-1, *self.blocksize), dtype=self.dtype))


class TurnedModes:
    """The deflation's host matrices as the rotations leave them: ``Z``, ``AZ`` = A_R Z, ``E_inverse``, and a
    ``version`` that grows with every refresh. :meth:`update` turns each cluster's modes by its rotation and probes
    A_R Z and E anew with ``apply_current`` (x (N, 3) -> the current operator's A x, float64), unless no cluster's
    rotation changed. One object serves the preconditioners of every precision, so a state is probed once.

    A_R Z depends on the rotations of the elements around a cluster too, so a threshold on the clusters' own turn
    does not do: at 0.01 rad the 6 mm MNI152 load step took 1,200 CG iterations, refreshed at every update 1,042.
    Cost of a refresh: 6 products per colour (3 mm: 147 clusters, 8 colours, 48 products) and E^-1 on the host:
    1.35 s on the 2-core CPU, against about 100 s for one of the solves it serves."""

    def __init__(self, space: DeflationSpace, apply_current, device):
        self.space, self.apply_current = space, apply_current
        self.Z, self.AZ, self.E_inverse = space.Z, space.AZ, space.E_inverse
        self.version = 0
        # each cluster's rotation: the polar part of the sum of its elements' (simulate.kernels.multigrid)
        self._rows = wp.array(np.concatenate([[0], np.cumsum([e.size for e in space.clusters])]).astype(np.int32),
                              dtype=wp.int32, device=device)
        self._elements = wp.array(np.concatenate(space.clusters).astype(np.int32), dtype=wp.int32, device=device)
        self._R_cluster = wp.zeros(space.n_clusters, dtype=wp.mat33d, device=device)
        self._R_used = np.tile(np.eye(3), (space.n_clusters, 1, 1))

    def update(self, R_elem: wp.array) -> None:
        mgk.node_rotations(R_elem, self._rows, self._elements, self._R_cluster)
        R_c = self._R_cluster.numpy().copy()  # on the CPU numpy() is a view of the array the kernel rewrites
        if np.array_equal(R_c, self._R_used):  # at rest, or the same state again: nothing turned
            return
        space = self.space
        self.Z = rotated_modes(space.Z, R_c, space.dof_mask)
        self.AZ, self.E_inverse = probe_products(self.Z, space.supports, space.colours, self.apply_current,
                                                 space.Z.shape[0] // 3)
        self._R_used = R_c
        self.version += 1


class DeflatedPreconditioner:
    """``apply(r, z)``: z = M_D^-1 r (module docstring) around the preconditioner ``inner`` (``apply(r, z)``) on
    (N,) vec3 arrays of ``scalar``.

    :meth:`update_rotations` passes the element rotations on to ``inner`` and to ``modes`` (a :class:`TurnedModes`,
    shared between precisions; or one of its own made from ``apply_current``), and takes the modes' new values
    when they changed (in place: graphs captured with the matrices stay valid). Without either the modes stay the
    rest state's."""

    def __init__(self, inner, space: DeflationSpace, n: int, scalar, device, apply_current=None,
                 modes: TurnedModes | None = None):
        if space.Z.shape[0] != 3 * n:
            raise ValueError(f"DeflatedPreconditioner: the space has {space.Z.shape[0] // 3} nodes, the vectors {n}")
        self.inner, self.space, self.n = inner, space, n
        self.device = device = wp.get_device(device)
        self.scalar = scalar
        if modes is None and apply_current is not None:
            modes = TurnedModes(space, apply_current, device)
        self.modes = modes
        self._version = 0
        dt = np.float32 if scalar == wp.float32 else np.float64
        k = space.n_vectors // WIDTH
        vec6 = wp.types.vector(WIDTH, scalar)
        vec6d = wp.types.vector(WIDTH, wp.float64)
        self._t, self._u = wp.zeros(k, dtype=vec6, device=device), wp.zeros(k, dtype=vec6, device=device)
        self._t64, self._u64 = wp.zeros(k, dtype=vec6d, device=device), wp.zeros(k, dtype=vec6d, device=device)
        self._r1 = wp.zeros(n, dtype=wp.types.vector(3, scalar), device=device)
        self.refreshes = 0  #: how often this preconditioner took turned modes
        # block patterns: (node, cluster) over each cluster's nodes (Z) and support (A Z); E^-1 dense
        Zc = sparse.csc_matrix(space.Z)
        z_nodes = [distinct(Zc[:, WIDTH * c:WIDTH * (c + 1)].nonzero()[0] // 3) for c in range(k)]
        zr = np.concatenate(z_nodes)
        zc = np.concatenate([np.full(len(x), c) for c, x in enumerate(z_nodes)])
        ar = np.concatenate(space.supports)
        ac = np.concatenate([np.full(len(x), c) for c, x in enumerate(space.supports)])
        shape = space.Z.shape
        self._Z = _BlockPattern(zr, zc, shape, (3, WIDTH), dt, device)
        self._Zt = _BlockPattern(zc, zr, shape[::-1], (WIDTH, 3), dt, device)
        self._AZ = _BlockPattern(ar, ac, shape, (3, WIDTH), dt, device)
        self._AZt = _BlockPattern(ac, ar, shape[::-1], (WIDTH, 3), dt, device)
        ei, ej = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
        self._E_inv = _BlockPattern(ei.reshape(-1), ej.reshape(-1), (k * WIDTH, k * WIDTH), (WIDTH, WIDTH), np.float64,
                                    device)
        self._set(space.Z, space.AZ, space.E_inverse)
        self._graphs: dict = {}

    def _set(self, Z, AZ, E_inverse) -> None:
        self._Z.set(Z)
        self._Zt.set(Z.T.tocsr())
        self._AZ.set(AZ)
        self._AZt.set(AZ.T.tocsr())
        self._E_inv.set(E_inverse)

    def update_rotations(self, R_elem: wp.array) -> None:
        update = getattr(self.inner, "update_rotations", None)
        if update is not None:
            update(R_elem)
        if self.modes is None:
            return
        self.modes.update(R_elem)
        if self.modes.version != self._version:
            self._set(self.modes.Z, self.modes.AZ, self.modes.E_inverse)
            self._version = self.modes.version
            self.refreshes += 1

    def apply(self, r: wp.array, z: wp.array) -> None:
        """z = M_D^-1 r (replayed as a CUDA graph where it can be: simulate.preconditioner.run_as_graph)."""
        run_as_graph(self.device, self._graphs, self._apply, r, z)

    def _coarse(self, t: wp.array, u: wp.array) -> None:
        """u = E^-1 t, in float64."""
        if self.scalar == wp.float64:
            wps.bsr_mv(self._E_inv.matrix, t, u, alpha=1.0, beta=0.0)
            return
        vk.to_float64(t, self._t64)
        wps.bsr_mv(self._E_inv.matrix, self._t64, self._u64, alpha=1.0, beta=0.0)
        vk.from_float64(self._u64, u)

    def _apply(self, r: wp.array, z: wp.array) -> None:
        t, u = self._t, self._u
        wps.bsr_mv(self._Zt.matrix, r, t, alpha=1.0, beta=0.0)  # t = Z^T r
        self._coarse(t, u)  # u = E^-1 Z^T r
        wp.copy(self._r1, r)
        wps.bsr_mv(self._AZ.matrix, u, self._r1, alpha=-1.0, beta=1.0)  # r1 = (I - A Z E^-1 Z^T) r
        self.inner.apply(self._r1, z)  # y = M^-1 r1
        wps.bsr_mv(self._AZt.matrix, z, t, alpha=-1.0, beta=1.0)  # t = Z^T r - (A Z)^T y
        self._coarse(t, u)
        wps.bsr_mv(self._Z.matrix, u, z, alpha=1.0, beta=1.0)  # z = y + Z E^-1 (Z^T r - Z^T A y)
