"""Refining an octree mesh where a blade passes, during a run (the cutting issue's "refine to level 0"), on the
host (NumPy/SciPy).

A blade cuts only faces between two level-0 elements (simulate.cutting). When its sweep crosses a coarser
element, :func:`refine` splits that element to level 0, splits its neighbours as far as the 2:1 balance
asks, and hands back the refined model with:

- ``element_parent``: the element of the model before that each element lies in;
- ``transfer``: the (N_new, N_old) matrix that carries nodal fields (displacement, velocity, rest positions)
  over. A node's row is the trilinear interpolation, inside the old element its incident element lies in,
  at the node's lattice point: a node that was there before keeps its value exactly (a unit row), and a new
  one takes the old element's field there. The old fields satisfy the old hanging-node rows, so the carried
  ones satisfy the new rows too.

- what the next sweep's find needs of the refined model, so that it does not pass over every element again:
  its shared faces, its face-adjacent pairs with a coarse member and its cell lattice. The faces of the uncut
  refined mesh come from its cells' owners (same-size neighbours share a face), not by sorting every quad.

An earlier cut survives a refinement: its faces (pairs of level-0 elements that share a lattice quad but not
its nodes) are found on the current model, the refined mesh is numbered as if uncut, and every cut face is
separated again at once (simulate.cutting.clone_nodes). Level-0 elements stay as they are, so the cut faces
are there in the refined mesh. Each node is cloned per group of its incident elements that the cut faces
separate, which is what the cuts made one by one gave.

Children inherit material, label and sub-domain, and their volumes sum to their parent's exactly (powers of
two), so every label's mass is conserved. The result is a function of the model and the element list only,
so a resumed run that refines the same elements gets the same model.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from simulate import cutting
from simulate.boundary import HEX_FACES
from simulate.index_ranges import distinct
from simulate.model import HexMesh, Model
from simulate.octree import balanced_levels, block_reduce, hanging_constraints, lattice_key, leaves


class RefinementError(ValueError):
    """A mesh that is not on a lattice of aligned octree cubes (nothing to refine it by)."""


@dataclass(frozen=True, eq=False)
class Refinement:
    """A refined model and how its nodes and elements come from the model before."""

    model: Model
    element_parent: np.ndarray  #: (E_new,) int64 the old element each element lies in
    transfer: sparse.csr_matrix  #: (N_new, N_old) nodal fields carried over: x_new = transfer @ x_old
    node_source: np.ndarray  #: (N_new,) int64 the old node a node keeps (a unit row of transfer), -1 for new ones
    refined: np.ndarray  #: (K,) int64 the old elements asked for (refined to level 0)
    allowed_groups: np.ndarray  #: (N_new,) the element groups each node may join (cutting.check_topology)
    cut_pairs: np.ndarray  #: (F, 2) int64 the cut faces as pairs of (level-0) elements of the refined model
    #: the refined model's shared faces (cutting.shared_faces of its hexes, made from the uncut ones' as a cut's)
    faces: cutting.FacePairs
    coarse_pairs: np.ndarray  #: (P, 2) int64 its face-adjacent pairs with a coarse member (coarse_neighbour_pairs)
    lattice: CellLattice  #: its elements as lattice cubes (cell_lattice of its mesh; a cut keeps it)


@dataclass(frozen=True, eq=False)
class CellLattice:
    """A mesh's elements as aligned cubes on the cell lattice (cell = a level-0 element's edge)."""

    unit: int  #: lattice units per cell (node_grid_index = unit * cell corner)
    origin: np.ndarray  #: (E, 3) int64 each element's first cell
    size: np.ndarray  #: (E,) int64 its edge in cells, 2**level
    pattern: np.ndarray  #: (8, 3) int64 corner offsets (0/1) of the element node order


def cell_lattice(mesh: HexMesh) -> CellLattice:
    """``mesh``'s elements as aligned cubes of the cell lattice (a pass over the elements: a caller that keeps the
    elements, as a cut does, keeps it)."""
    grid = np.asarray(mesh.node_grid_index, np.int64)
    corners = grid[np.asarray(mesh.hexes, np.int64)]  # (E, 8, 3)
    lo = corners.min(axis=1)
    extent = corners.max(axis=1) - lo  # (E, 3)
    size = np.left_shift(np.int64(1), np.asarray(mesh.level, np.int64))
    unit = int(extent[0, 0] // size[0]) if mesh.n_elements else 1
    pattern = (corners[0] - lo[0]) // max(extent[0, 0], 1)
    ok = unit > 0 and np.all(extent == (unit * size)[:, None]) and np.all(lo % unit == 0) \
        and np.all(corners == lo[:, None, :] + pattern[None] * extent[:, :1, None]) \
        and np.all((lo // unit) % size[:, None] == 0)
    if not ok:
        raise RefinementError("the mesh's elements are not aligned lattice cubes of its levels (node_grid_index)")
    return CellLattice(unit, lo // unit, size, pattern)


#: the most levels below the voxel a mesh is subdivided by (each is 8x the cells of the refinement's lattice)
MAX_BELOW_VOXEL = 3


def subdivided(model: Model, k: int) -> Model:
    """``model`` with its finest level ``k`` levels below its elements (scene key cutting.refine_below_voxel):
    the same elements, nodes and fields, each element's level raised by k over a reference element 2**-k the
    edge, the lattice 2**k as fine, and ``mesh.voxel_level`` raised by k. Every element's stiffness
    (2**level K_ref, K_ref linear in the edge) and mass are unchanged, to rounding (1e-15 relative);
    :func:`refine` can then split an element below the voxel size."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k <= MAX_BELOW_VOXEL:
        raise ValueError(f"k: levels below the voxel, an integer 0..{MAX_BELOW_VOXEL}, got {k!r}")
    mesh = model.mesh
    if k == 0:
        return model
    grid = np.asarray(mesh.node_grid_index, np.int64) << k
    if grid.size and int(grid.max()) > np.iinfo(np.int32).max:
        raise RefinementError(f"the lattice {k} levels finer does not fit int32 node_grid_index")
    level = np.asarray(mesh.level, np.int64) + k
    new_mesh = dataclasses.replace(mesh, level=level.astype(np.int8), node_grid_index=grid.astype(np.int32),
                                   reference_hex=np.ldexp(np.asarray(mesh.reference_hex, np.float64), -k),
                                   voxel_level=int(mesh.voxel_level) + k)
    return dataclasses.replace(model, mesh=new_mesh)


def elements_in_cells(mesh: HexMesh, cells: np.ndarray) -> np.ndarray:
    """(K,) int64 the elements covering at least one of ``cells`` (a bool grid over the mesh's cell lattice,
    cell (i, j, k) the level-0 element at lattice cell (i, j, k); cells outside the mesh are ignored)."""
    owner = _cell_owner(cell_lattice(mesh), np.asarray(mesh.level))
    cells = np.asarray(cells, bool)
    common = tuple(slice(0, min(a, b)) for a, b in zip(owner.shape, cells.shape, strict=True))
    hit = owner[common][cells[common]]
    return distinct(hit[hit >= 0])


def _balanced(allowed: np.ndarray, solid: np.ndarray, L: int) -> np.ndarray:
    """Leaf levels no coarser than ``allowed``, 2:1 balanced (octree.balanced_levels). A block within
    ``allowed`` lies inside one leaf of the mesh before, so being solid is its uniformity."""
    uniform = [solid]
    for _ in range(1, L + 1):
        uniform.append(block_reduce(uniform[-1], np.logical_and))
    return balanced_levels(allowed.copy(), uniform, solid, L)


def cut_face_cells(mesh: HexMesh, lat: CellLattice | None = None) -> np.ndarray:
    """(F, 2, 3) int64 the cut faces of ``mesh`` as the cells of their two level-0 elements: faces two elements
    share on the lattice but not by their nodes."""
    lat = cell_lattice(mesh) if lat is None else lat
    grid = np.asarray(mesh.node_grid_index, np.int64)
    dims = grid.max(axis=0) + 2
    _, on_lattice = np.unique(lattice_key(grid, dims), return_inverse=True)
    uncut = on_lattice.reshape(-1)[np.asarray(mesh.hexes, np.int64)]
    lattice_faces = cutting.shared_faces(uncut).elements
    kept = cutting.pairs_in(lattice_faces, cutting.shared_faces(mesh.hexes).elements)
    return lat.origin[lattice_faces[~kept]].reshape(-1, 2, 3)


def _cell_owner(lat: CellLattice, level: np.ndarray, pad_to: int = 1) -> np.ndarray:
    """Every cell's element (-1: none), on a grid padded to a multiple of ``pad_to``."""
    span = (lat.origin + lat.size[:, None]).max(axis=0)
    shape = tuple(int(-(-n // pad_to) * pad_to) for n in span)
    owner = np.full(shape, -1, np.int64)
    for lv in distinct(level):
        sel = np.flatnonzero(level == lv)
        s = 1 << int(lv)
        off = np.stack(np.meshgrid(*[np.arange(s)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
        cells = (lat.origin[sel][:, None, :] + off[None]).reshape(-1, 3)
        owner[tuple(cells.T)] = np.repeat(sel, off.shape[0])
    return owner


def coarse_neighbour_pairs(mesh: HexMesh, lattice: CellLattice | None = None) -> np.ndarray:
    """(P, 2) int64 the pairs of face-adjacent elements of which one at least is above level 0: the dual edges
    a cut cannot separate until the coarse one is refined (simulate.cutting.find_cut tests them). ``lattice``:
    the mesh's :func:`cell_lattice`, where the caller keeps it."""
    level = np.asarray(mesh.level)
    if not np.any(level > 0):
        return np.zeros((0, 2), np.int64)
    return _coarse_pairs(_cell_owner(cell_lattice(mesh) if lattice is None else lattice, level), level)


def _coarse_pairs(owner: np.ndarray, level: np.ndarray) -> np.ndarray:
    """:func:`coarse_neighbour_pairs` from the cells' owners (a grid at least as large as the mesh's cells)."""
    coarse = level > 0
    if not coarse.any():
        return np.zeros((0, 2), np.int64)
    keys = []
    n = np.int64(level.size)
    for axis in range(3):
        a = np.moveaxis(owner, axis, 0)
        x, y = a[:-1].reshape(-1), a[1:].reshape(-1)
        pick = (x != y) & (x >= 0) & (y >= 0)
        x, y = x[pick], y[pick]
        pick = coarse[x] | coarse[y]  # before the unique: most cell faces lie between level-0 elements
        x, y = x[pick].astype(np.int64), y[pick].astype(np.int64)
        keys.append(np.minimum(x, y) * n + np.maximum(x, y))
    keys = distinct(np.concatenate(keys))  # sorted pairs, in the lexicographic order of the pairs
    return np.stack([keys // n, keys % n], axis=1)


def _faces_on_lattice(hexes: np.ndarray, lattice: CellLattice, owner: np.ndarray) -> cutting.FacePairs:
    """:func:`cutting.shared_faces` of a conforming mesh on the cell lattice (nodes one per lattice point), found
    from the cells' owners instead of by sorting every element's six quads: two elements share a face where the
    cell beyond one's face is the first cell of an element of its size. In shared_faces' order (by sorted quad;
    the lower element first), entry for entry (tests/test_refinement.py)."""
    hexes = np.asarray(hexes, np.int64)
    origin, size = lattice.origin, lattice.size
    side_face = {}  # (axis, 0 low / 1 high) -> the local face (HEX_FACES row) on that side, by the node order
    for j, quad in enumerate(HEX_FACES):
        offsets = lattice.pattern[quad]
        axis = int(np.flatnonzero(np.all(offsets == offsets[0], axis=0))[0])
        side_face[axis, int(offsets[0, axis])] = j
    ea, eb, fa, fb = [], [], [], []
    for axis in range(3):
        beyond = origin.copy()
        beyond[:, axis] += size
        e = np.flatnonzero(beyond[:, axis] < owner.shape[axis])
        f = owner[tuple(beyond[e].T)]
        e, f = e[f >= 0], f[f >= 0]
        same = (size[f] == size[e]) & np.all(origin[f] == beyond[e], axis=1)
        e, f = e[same], f[same]
        low_first = e < f  # e's high face meets f's low one
        high, low = side_face[axis, 1], side_face[axis, 0]
        ea.append(np.where(low_first, e, f))
        eb.append(np.where(low_first, f, e))
        fa.append(np.where(low_first, high, low))
        fb.append(np.where(low_first, low, high))
    ea, eb, fa, fb = (np.concatenate(a).astype(np.int64) for a in (ea, eb, fa, fb))
    nodes = np.take_along_axis(hexes[ea], HEX_FACES[fa], axis=1)  # (F, 4) in element a's face order
    order = np.lexsort(np.sort(nodes, axis=1).T[::-1])
    ea, eb, fa, fb, nodes = ea[order], eb[order], fa[order], fb[order], nodes[order]
    quads_b = np.take_along_axis(hexes[eb], HEX_FACES[fb], axis=1)
    place = np.argmax(quads_b[:, None, :] == nodes[:, :, None], axis=2)
    corners = np.stack([HEX_FACES[fa], np.take_along_axis(HEX_FACES[fb], place, axis=1)], axis=2).astype(np.int8)
    return cutting.FacePairs(np.stack([ea, eb], axis=1), corners, nodes, np.zeros(0, np.int64))


def refine(model: Model, elements: np.ndarray, cut_pairs: np.ndarray | None = None,
           lattice: CellLattice | None = None) -> Refinement:
    """``model`` with ``elements`` (ids above level 0; others are ignored) split to level 0 and the octree
    balanced again around them; an earlier cut kept (see the module's docstring). ``cut_pairs`` (F, 2): the
    faces cut so far as pairs of level-0 elements (default: those the nodes show separated; a cut face whose
    four nodes are all on its crack's front is cut too, though nothing shows it). ``lattice``: the model's
    :func:`cell_lattice`, where the caller keeps it (the Refinement hands on the refined model's)."""
    mesh = model.mesh
    lat = cell_lattice(mesh) if lattice is None else lattice
    if lat.origin.shape[0] != mesh.n_elements:
        raise ValueError(f"lattice: {lat.origin.shape[0]} elements, for a mesh of {mesh.n_elements}")
    elements = distinct(np.asarray(elements, np.int64))
    elements = elements[mesh.level[elements] > 0]
    E = mesh.n_elements
    L = int(mesh.level.max())
    owner = _cell_owner(lat, np.asarray(mesh.level), 1 << L)
    shape = owner.shape
    solid = owner >= 0
    allowed = np.where(solid, np.asarray(mesh.level, np.int8)[np.maximum(owner, 0)], 0).astype(np.int8)
    allowed[np.isin(owner, elements)] = 0
    levels = _balanced(allowed, solid, L)

    # the new leaves, in the order of the old elements they lie in (an untouched element keeps its rank)
    origins, level = leaves(levels)
    parent = owner[tuple(origins.T)]
    order = np.lexsort((lattice_key(origins, np.array(shape)), parent))
    origins, level, parent = origins[order], level[order], parent[order]
    size = np.left_shift(np.int64(1), level.astype(np.int64))

    # nodes of the refined mesh as if uncut, by lattice point
    corner_cells = origins[:, None, :] + lat.pattern[None] * size[:, None, None]  # (E', 8, 3)
    dims = np.array(shape, np.int64) + 1
    used, inverse = np.unique(lattice_key(corner_cells.reshape(-1, 3), dims), return_inverse=True)
    hexes_uncut = inverse.reshape(-1, 8).astype(np.int64)
    node_cells = np.stack(np.unravel_index(used, tuple(dims)), axis=-1).astype(np.int64)
    constraints = hanging_constraints(hexes_uncut, origins, level, used, dims)
    # its lattice and the cells' owners: its shared faces (as if uncut) and coarse pairs follow from them
    new_lattice = CellLattice(lat.unit, origins, size, lat.pattern)
    new_owner = _cell_owner(new_lattice, level)

    # the cuts so far, separated again in one go
    cut_cells = cut_face_cells(mesh, lat) if cut_pairs is None else \
        lat.origin[np.unique(np.sort(np.asarray(cut_pairs, np.int64).reshape(-1, 2), axis=1), axis=0)]
    faces = _faces_on_lattice(hexes_uncut, new_lattice, new_owner)
    ea, eb = faces.elements[:, 0], faces.elements[:, 1]
    cdims = origins.max(axis=0) + 2
    fine = (level[ea] == 0) & (level[eb] == 0)
    pair = np.stack([lattice_key(origins[ea], cdims), lattice_key(origins[eb], cdims)], axis=1)
    cut_pairs = lattice_key(cut_cells, cdims)
    is_cut = fine & cutting.pairs_in(pair, cut_pairs)
    if int(is_cut.sum()) != cut_pairs.shape[0]:
        raise RefinementError(f"{cut_pairs.shape[0] - int(is_cut.sum())} cut faces of the mesh are not between "
                              "level-0 elements of the refined one")
    uncut_mesh = HexMesh(nodes=np.zeros((used.size, 3)), hexes=hexes_uncut.astype(np.int32),
                         material=mesh.material[parent], label=mesh.label[parent], level=level,
                         node_grid_index=(node_cells * lat.unit).astype(np.int32), reference_hex=mesh.reference_hex,
                         voxel_level=mesh.voxel_level)
    allowed_uncut = cutting.element_groups_per_node(Model(uncut_mesh, model.materials), faces)
    cloning = cutting.clone_nodes(hexes_uncut, used.size, cutting.CutFaces(faces, is_cut, np.zeros(0, np.int64)))
    hexes = cloning.hexes.astype(np.int64)
    n_new = cloning.node_parent.size
    # the refined mesh's faces as a cut's (its clones only re-sorted)
    faces_after = cutting.shared_faces_after_cut(faces, cloning.hexes, cloning.node_parent[used.size:], n_new)
    coarse_pairs = _coarse_pairs(new_owner, level)
    cells_of_node = node_cells[cloning.node_parent]

    # each node's fields: trilinear in the old element one of its incident elements lies in
    # every node's first incident element, one its parent kept whole first: there an old node (an old hanging one
    # too) is a corner of its old element, so it keeps its value by a unit row
    split = size != lat.size[parent]
    corner_of = np.repeat(np.arange(hexes.shape[0]), 8)
    order = np.lexsort((corner_of, split[corner_of], hexes.reshape(-1)))
    first = order[np.unique(hexes.reshape(-1)[order], return_index=True)[1]]
    host = parent[first // 8]
    t = (cells_of_node - lat.origin[host]) / lat.size[host][:, None]  # (N', 3) in [0, 1]
    w = np.prod(np.where(lat.pattern[None, :, :] == 1, t[:, None, :], 1.0 - t[:, None, :]), axis=2)  # (N', 8)
    cols = np.asarray(mesh.hexes, np.int64)[host]
    rows = np.repeat(np.arange(n_new), 8)
    keep = w.reshape(-1) != 0.0
    transfer = sparse.csr_matrix((w.reshape(-1)[keep], (rows[keep], cols.reshape(-1)[keep])),
                                 shape=(n_new, mesh.n_nodes))
    unit_row = w.max(axis=1) == 1.0
    node_source = np.where(unit_row, cols[np.arange(n_new), np.argmax(w, axis=1)], -1)

    new_mesh = dataclasses.replace(
        uncut_mesh, nodes=transfer @ mesh.nodes, hexes=hexes.astype(np.int32),
        node_grid_index=(cells_of_node * lat.unit).astype(np.int32))
    domains = dict(model.domains)
    if "subdomain" in domains:
        domains["subdomain"] = np.asarray(domains["subdomain"])[parent]
    if "boundary_elements" in domains:  # level-0 elements: each is its own, single child
        first_child = np.full(E, -1, np.int64)
        kept, at = np.unique(parent, return_index=True)
        first_child[kept] = at
        domains["boundary_elements"] = first_child[np.asarray(domains["boundary_elements"], np.int64)] \
            .astype(np.asarray(domains["boundary_elements"]).dtype)
    refined = dataclasses.replace(model, mesh=new_mesh, domains=domains,
                                  constraints=cutting.constraints_of_copies(constraints, cloning.node_parent))
    return Refinement(refined, parent, transfer, node_source, elements,
                      cutting.allowed_groups_after(cloning, allowed_uncut),
                      np.sort(faces.elements[is_cut], axis=1).astype(np.int64), faces_after, coarse_pairs, new_lattice)
