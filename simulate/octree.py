"""Material-aware octree domains (paper Sections 3-4, Figure 2), on the voxel lattice (NumPy/SciPy).

1. **Decomposition**: every face-connected component of one material is a sub-domain; components
   smaller than ``min_voxels`` join the neighbour that holds most of their faces (or void, if that
   is air) or are dropped, as the scene says.
2. **Octree**: leaves are cubes of 2^l voxels (l = 0..L) aligned to multiples of 2^l. A block can be
   a leaf when all its voxels belong to one sub-domain and none is marked: voxels on a sub-domain's
   boundary (a face neighbour in another sub-domain, void or outside) and voxels in refine regions
   are marked level 0. Each voxel's leaf is the largest admissible block holding it.
3. **2:1 balance** across faces and edges: a voxel whose face/edge neighbour lies in a leaf more
   than one level finer caps its own block's level, until no such pair is left.
4. **Hanging nodes**: a node at the midpoint of a coarser leaf's edge, or the centre of its face, is
   constrained to the mean of that edge's 2 (face's 4) corners; chains are closed, so every master
   is an independent node. ``Constraints`` holds the rows ``u_h = sum_k w_hk u_mk`` (CSR).

Lattice coordinates are in voxel-corner units: voxel (i, j, k) spans [i, i + 1] x ...; a node at
lattice point n sits at ``origin + direction @ (spacing * (n - 1/2))`` (simulate.voxel_mesh).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse

from simulate import hex8
from simulate.index_ranges import distinct
from simulate.model import Constraints, HexMesh

#: Lattice offsets of the 8 hex corners in VTK order (unit cube).
CORNER_OFFSETS = ((hex8.HEX_CORNERS + 1.0) / 2.0).astype(np.int64)
#: The 12 edges as pairs of corner indices (VTK order) and the 6 faces as corner quadruples.
EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))
FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
FACE_AND_EDGE_OFFSETS = tuple(
    (a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if 1 <= abs(a) + abs(b) + abs(c) <= 2
)


class OctreeError(ValueError):
    """The volume and the octree settings do not fit (the mesh stage turns this into an InputError)."""


@dataclass(frozen=True, eq=False)
class SubDomains:
    ids: np.ndarray  #: (nx, ny, nz) int32 sub-domain id per voxel, -1 for void
    material: np.ndarray  #: (D,) int32 material index of each sub-domain
    voxels: np.ndarray  #: (D,) int64 voxel count of each sub-domain
    adjacency: np.ndarray  #: (P, 2) int32 pairs of sub-domains that share faces (a < b)
    interface_faces: np.ndarray  #: (P,) int64 voxel faces each pair shares
    merged_voxels: int  #: voxels of small components given to a neighbour (or dropped)

    @property
    def count(self) -> int:
        return int(self.material.shape[0])


# ------------------------------------------------------------------------------- decomposition
def decompose(material_of_voxel: np.ndarray, min_voxels: int = 1, small: str = "merge") -> SubDomains:
    """Sub-domains of a (nx, ny, nz) int32 material-index map (-1 = void)."""
    from preprocess.cleanup import remove_islands

    mat = material_of_voxel
    before = mat.copy()
    materials = [int(m) for m in distinct(mat) if m >= 0]
    if min_voxels > 1:
        if small == "merge":
            mat = remove_islands(mat, dict.fromkeys(materials, min_voxels))
        else:
            for m in materials:
                pieces, n = ndimage.label(mat == m)
                sizes = np.bincount(pieces.ravel(), minlength=n + 1)
                tiny = sizes < min_voxels
                tiny[0] = False
                mat = np.where(tiny[pieces], -1, mat)
    merged = int(np.count_nonzero(before != mat))
    ids = np.full(mat.shape, -1, dtype=np.int32)
    material, voxels = [], []
    for m in (int(v) for v in distinct(mat) if v >= 0):
        pieces, n = ndimage.label(mat == m)
        sel = pieces > 0
        ids[sel] = pieces[sel] - 1 + len(material)
        material.extend([m] * n)
        voxels.extend(np.bincount(pieces.ravel(), minlength=n + 1)[1:].tolist())
    pairs = []
    for axis in range(3):
        a = np.moveaxis(ids, axis, 0)
        lo, hi = a[:-1].ravel(), a[1:].ravel()
        sel = (lo != hi) & (lo >= 0) & (hi >= 0)
        pairs.append(np.sort(np.stack([lo[sel], hi[sel]], axis=1), axis=1))
    allp = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int32)
    if allp.size:
        adjacency, faces = np.unique(allp, axis=0, return_counts=True)
    else:
        adjacency, faces = np.zeros((0, 2), np.int32), np.zeros(0, np.int64)
    return SubDomains(ids=ids, material=np.array(material, np.int32), voxels=np.array(voxels, np.int64),
                      adjacency=adjacency.astype(np.int32), interface_faces=faces.astype(np.int64),
                      merged_voxels=merged)


# --------------------------------------------------------------------------------------- octree
def boundary_voxels(ids: np.ndarray) -> np.ndarray:
    """Voxels of a sub-domain with a face neighbour in another sub-domain, in void, or outside."""
    solid = ids >= 0
    mark = np.zeros(ids.shape, bool)
    for axis in range(3):
        a = np.moveaxis(ids, axis, 0)
        m = np.moveaxis(mark, axis, 0)
        differ = a[:-1] != a[1:]
        m[:-1] |= differ
        m[1:] |= differ
        m[0] = True
        m[-1] = True
    return mark & solid


def max_level_for(shape) -> int:
    return int(np.floor(np.log2(max(shape))))


def leaf_levels(ids: np.ndarray, max_level: int, refine: np.ndarray | None = None) -> np.ndarray:
    """(nx, ny, nz) int8 level of the leaf holding each voxel (-1 for void), 2:1 balanced."""
    if max_level > max_level_for(ids.shape):
        raise OctreeError(f"max_level {max_level} makes leaves of {2**max_level} voxels, larger than the volume "
                          f"({' x '.join(map(str, ids.shape))} voxels); use at most {max_level_for(ids.shape)}")
    L = int(max_level)
    size = 1 << L
    padded_shape = tuple(int(-(-n // size) * size) for n in ids.shape)
    pid = np.full(padded_shape, -1, dtype=np.int32)
    pid[: ids.shape[0], : ids.shape[1], : ids.shape[2]] = ids
    solid = pid >= 0
    allowed = np.full(padded_shape, L, dtype=np.int8)
    marked = np.zeros(padded_shape, bool)
    marked[: ids.shape[0], : ids.shape[1], : ids.shape[2]] = boundary_voxels(ids)
    if refine is not None:
        marked[: ids.shape[0], : ids.shape[1], : ids.shape[2]] |= refine
    allowed[marked] = 0
    # uniformity per level does not change with balancing: compute once
    uniform = [solid]
    lo, hi = pid, pid
    for _ in range(1, L + 1):
        lo, hi = block_reduce(lo, np.minimum), block_reduce(hi, np.maximum)
        uniform.append((lo == hi) & (lo >= 0))
    out = balanced_levels(allowed, uniform, solid, L)
    return out[: ids.shape[0], : ids.shape[1], : ids.shape[2]]


def balanced_levels(allowed: np.ndarray, uniform: list[np.ndarray], solid: np.ndarray, L: int) -> np.ndarray:
    """Each cell's leaf level (-1 for void): the largest block no coarser than ``allowed`` anywhere in it and
    ``uniform`` at its level, capped until no face or edge neighbours are more than one level apart (the grid
    a multiple of 2**L; ``allowed`` is lowered in place)."""
    while True:
        levels = _levels_from(allowed, uniform, L)
        nb_min = np.full(allowed.shape, 127, dtype=np.int8)
        masked = np.where(solid, levels, 127).astype(np.int8)
        for off in FACE_AND_EDGE_OFFSETS:
            here, there = _shift_slices(off)
            np.minimum(nb_min[here], masked[there], out=nb_min[here])
        cap = np.minimum(nb_min.astype(np.int16) + 1, 127).astype(np.int8)
        too_coarse = solid & (levels > cap)
        if not too_coarse.any():
            return np.where(solid, levels, -1).astype(np.int8)
        allowed[too_coarse] = np.minimum(allowed[too_coarse], cap[too_coarse])


def block_reduce(a: np.ndarray, op) -> np.ndarray:
    n = [s // 2 for s in a.shape]
    return op.reduce(op.reduce(op.reduce(a.reshape(n[0], 2, n[1], 2, n[2], 2), axis=5), axis=3), axis=1)


def _levels_from(allowed: np.ndarray, uniform: list[np.ndarray], L: int) -> np.ndarray:
    levels = np.zeros(allowed.shape, dtype=np.int8)
    min_allowed = allowed
    for lev in range(1, L + 1):
        min_allowed = block_reduce(min_allowed, np.minimum)
        admissible = uniform[lev] & (min_allowed >= lev)
        if not admissible.any():
            break
        n = admissible.shape
        view = levels.reshape(n[0], 1 << lev, n[1], 1 << lev, n[2], 1 << lev)
        np.maximum(view, (admissible * lev).astype(np.int8)[:, None, :, None, :, None], out=view)
    return levels


def _shift_slices(off):
    here, there = [], []
    for o in off:
        here.append(slice(0, -1) if o > 0 else slice(1, None) if o < 0 else slice(None))
        there.append(slice(1, None) if o > 0 else slice(0, -1) if o < 0 else slice(None))
    return tuple(here), tuple(there)


def leaves(levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Leaf origins (E, 3) int64 (lattice, voxel units) and levels (E,) int8 from a leaf-level map."""
    origins, lev = [], []
    for lv in range(int(levels.max()) + 1):
        s = 1 << lv
        cand = np.argwhere(levels == lv)
        cand = cand[np.all(cand % s == 0, axis=1)]  # a leaf's first voxel is aligned to its size
        origins.append(cand)
        lev.append(np.full(len(cand), lv, np.int8))
    return np.concatenate(origins).astype(np.int64), np.concatenate(lev)


def hanging_constraints(hexes: np.ndarray, origins: np.ndarray, level: np.ndarray, node_key: np.ndarray,
                        dims: np.ndarray) -> Constraints:
    """Rows for the nodes at coarse leaves' edge midpoints and face centres (``node_key`` sorted lattice keys)."""
    rows_node, rows_master = [], []
    coarse = np.flatnonzero(level > 0)
    if coarse.size == 0:
        return Constraints.empty()
    size = (np.int64(1) << level[coarse].astype(np.int64))[:, None]
    corners = origins[coarse][:, None, :] + CORNER_OFFSETS[None, :, :] * size[:, :, None]  # (C, 8, 3)
    for group in (EDGES, FACES):
        idx = np.array(group)
        points = corners[:, idx, :].sum(axis=2) // idx.shape[1]  # (C, G, 3) midpoints / centres
        key = lattice_key(points.reshape(-1, 3), dims)
        pos = np.clip(np.searchsorted(node_key, key), 0, len(node_key) - 1)
        found = node_key[pos] == key
        if not found.any():
            continue
        masters = hexes[coarse][:, idx].reshape(-1, idx.shape[1])  # (C * G, k)
        rows_node.append(pos[found])
        rows_master.append(masters[found])
    if not rows_node:
        return Constraints.empty()
    n_nodes = len(node_key)
    r, c, w = [], [], []
    for nodes, masters in zip(rows_node, rows_master, strict=True):
        nodes, first = np.unique(nodes, return_index=True)
        masters = masters[first]
        k = masters.shape[1]
        r.append(np.repeat(nodes, k))
        c.append(masters.reshape(-1))
        w.append(np.full(nodes.size * k, 1.0 / k))
    r, c, w = np.concatenate(r), np.concatenate(c), np.concatenate(w)
    hanging = distinct(r)
    P = sparse.csr_matrix((w, (r, c)), shape=(n_nodes, n_nodes))
    is_h = np.zeros(n_nodes, bool)
    is_h[hanging] = True
    ident = sparse.diags((~is_h).astype(np.float64))
    P = (P + ident).tocsr()
    for _ in range(64):  # close chains: a master that is itself hanging is replaced by its masters
        if P[hanging][:, hanging].nnz == 0:
            break
        P = (P @ P).tocsr()
        P.eliminate_zeros()
    sub = P[hanging].tocsr()
    sub.sort_indices()
    if sub[:, hanging].count_nonzero():
        raise OctreeError("hanging-node chains did not close")
    return Constraints(node=hanging.astype(np.int32), row_ptr=sub.indptr.astype(np.int32),
                       master=sub.indices.astype(np.int32), weight=sub.data.astype(np.float64))


def lattice_key(points: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """Row-major index of lattice points (..., 3) in a grid of ``dims`` points."""
    return (points[..., 0] * dims[1] + points[..., 1]) * dims[2] + points[..., 2]


@dataclass(frozen=True, eq=False)
class OctreeMesh:
    mesh: HexMesh
    subdomains: SubDomains
    subdomain: np.ndarray  #: (E,) int32 sub-domain of each element
    constraints: Constraints
    boundary_elements: np.ndarray  #: (B,) int32 level-0 elements on a sub-domain boundary


def octree_hex_mesh(material_of_voxel: np.ndarray, labels: np.ndarray, spacing, origin, direction,
                    max_level: int, refine: np.ndarray | None = None, min_voxels: int = 1,
                    small: str = "merge") -> OctreeMesh:
    """Decompose, build the balanced octree, number nodes and constrain hanging ones."""
    spacing = np.asarray(spacing, dtype=np.float64)
    direction = np.asarray(direction, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    subdomains = decompose(material_of_voxel, min_voxels, small)
    ids = subdomains.ids
    if subdomains.count == 0:
        raise OctreeError("no solid voxels left: every voxel is void")
    levels = leaf_levels(ids, max_level, refine)
    origins, level = leaves(levels)
    size = (np.int64(1) << level.astype(np.int64))[:, None, None]
    corner_lattice = origins[:, None, :] + CORNER_OFFSETS[None, :, :] * size  # (E, 8, 3)
    dims = np.array(ids.shape, dtype=np.int64) + 1
    flat = lattice_key(corner_lattice.reshape(-1, 3), dims)
    used, inverse = np.unique(flat, return_inverse=True)
    hexes = inverse.reshape(-1, 8).astype(np.int32)
    node_lattice = np.stack(np.unravel_index(used, tuple(dims)), axis=-1).astype(np.int64)
    constraints = hanging_constraints(hexes, origins, level, used, dims)

    nodes = origin + ((node_lattice - 0.5) * spacing) @ direction.T
    reference_hex = (CORNER_OFFSETS * spacing) @ direction.T
    if np.linalg.det(direction) < 0.0:  # a left-handed map turns VTK order inside out: mirror it back
        hexes = hexes[:, hex8.MIRROR_XI]
        reference_hex = reference_hex[hex8.MIRROR_XI]
    reference_hex = reference_hex - reference_hex[0]
    first = tuple(origins.T)
    subdomain = ids[first].astype(np.int32)
    material = subdomains.material[subdomain]
    bmask = boundary_voxels(ids)
    boundary_elements = np.flatnonzero((level == 0) & bmask[first]).astype(np.int32)
    mesh = HexMesh(nodes=nodes, hexes=hexes, material=material.astype(np.int32),
                   label=labels[first].astype(np.int32), level=level.astype(np.int8),
                   node_grid_index=node_lattice.astype(np.int32), reference_hex=reference_hex)
    return OctreeMesh(mesh=mesh, subdomains=subdomains, subdomain=subdomain, constraints=constraints,
                      boundary_elements=boundary_elements)
