"""Boundary conditions and loads: typed descriptions and their resolution onto a mesh (NumPy).

A scene's ``boundary`` and ``loads`` sections load into these frozen dataclasses; :func:`resolve`
turns them into per-node arrays the solver uses:

* a DoF mask (N, 3): 1 where the DoF is free, 0 where it is prescribed;
* target patterns (Q of them) with load curves: prescribed displacement u(t) = sum_q c_q(t) U_q;
* force patterns (P of them) with load curves: external force f(t) = sum_p c_p(t) F_p.

Patterns are :class:`NodalPatterns`, stored on the nodes any of them loads: a face's traction or a held face
touches a few thousand nodes of a million, and a run's patterns are remade at every cut.

A traction loads the body's outer surface (:func:`outer_surface`): the faces a cut opens carry none, so a press
whose selection box reaches into the body does not push on the walls of a cut made there. The surface is kept as
(element, side) pairs, which a cut (the same elements, nodes cloned) leaves as they are: ``resolve(...,
surface=before.surface)`` after a cut sorts no face of the body again.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulate.index_ranges import distinct, unique_rows
from simulate.model import HexMesh

FACES = ("xmin", "xmax", "ymin", "ymax", "zmin", "zmax")

#: The 6 faces of a VTK hexahedron (outward normals for a positively oriented element).
HEX_FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])


class SelectionError(ValueError):
    """A boundary selection matched nothing; ``source`` names the scene key."""

    def __init__(self, source: str, message: str):
        super().__init__(message)
        self.source = source


@dataclass(frozen=True)
class LoadCurve:
    """Piecewise-linear scale factor over time, held constant outside its table."""

    times: tuple[float, ...] = (0.0,)
    scales: tuple[float, ...] = (1.0,)

    def __call__(self, t: float) -> float:
        return float(np.interp(t, self.times, self.scales))

    @staticmethod
    def ramp(duration: float) -> LoadCurve:
        return LoadCurve((0.0, float(duration)), (0.0, 1.0))


def extent(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lowest, highest) coordinate of the points ``x`` (N, 3), column by column (a strided reduction over the
    rows of an (N, 3) array is 8x slower: 40 ms at 1M nodes, and a cut's resolve makes several)."""
    columns = [np.ascontiguousarray(x[:, i]) for i in range(x.shape[1])]
    return np.array([c.min() for c in columns]), np.array([c.max() for c in columns])


@dataclass(frozen=True)
class Selection:
    """Exactly one of: elements of a label, nodes in a world box, nodes on a bounding-box face."""

    label: int | None = None
    box: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    face: str | None = None
    #: face: nodes within this many voxel edges (the smallest) of the extreme plane; None: a quarter of an
    #: element edge, the plane itself. A band (2, 3) gives an organ's curved side a usable patch
    within: float | None = None

    def node_mask(self, mesh: HexMesh) -> np.ndarray:
        """(N,) bool: the nodes this selection picks."""
        x = mesh.nodes
        if self.label is not None:
            mask = np.zeros(mesh.n_nodes, dtype=bool)
            mask[mesh.hexes[mesh.label == self.label].reshape(-1)] = True
            return mask
        lo, hi = extent(x)
        tol = 1e-9 * float(np.max(hi - lo)) + 1e-300
        if self.box is not None:
            b0, b1 = np.asarray(self.box[0]), np.asarray(self.box[1])
            return np.all((x >= b0 - tol) & (x <= b1 + tol), axis=1)
        axis = "xyz".index(self.face[0])
        # within a quarter of the smallest element edge of the extreme plane (only its nodes), or ``within``
        # voxels (the source grid's cell: 2**voxel_level level-0 edges where elements were refined below it)
        edge = float(np.min(np.linalg.norm(mesh.reference_hex[[1, 3, 4]] - mesh.reference_hex[0], axis=1)))
        h = 0.25 * edge if self.within is None else max(self.within * edge * 2.0 ** mesh.voxel_level, 0.25 * edge)
        if self.face.endswith("min"):
            return x[:, axis] <= lo[axis] + h
        return x[:, axis] >= hi[axis] - h

    def describe(self) -> str:
        if self.label is not None:
            return f"label {self.label}"
        if self.box is not None:
            return f"box {list(self.box[0])}..{list(self.box[1])}"
        return f"face {self.face}" + (f" within {self.within:g} voxels" if self.within is not None else "")


@dataclass(frozen=True)
class Constraint:
    """Prescribed displacement value(t) = curve(t) * value on the selected components."""

    selection: Selection
    value: tuple[float, float, float] = (0.0, 0.0, 0.0)
    components: tuple[bool, bool, bool] = (True, True, True)
    curve: LoadCurve = LoadCurve()
    source: str = "boundary"


@dataclass(frozen=True)
class Traction:
    """Surface traction [Pa] on the boundary faces whose 4 nodes are all selected."""

    selection: Selection
    value: tuple[float, float, float]
    curve: LoadCurve = LoadCurve()
    source: str = "loads.traction"


@dataclass(frozen=True)
class PointLoad:
    """Force [N] on the node nearest to ``point``."""

    point: tuple[float, float, float]
    force: tuple[float, float, float]
    curve: LoadCurve = LoadCurve()
    source: str = "loads.point"


@dataclass(frozen=True)
class Gravity:
    acceleration: tuple[float, float, float]
    curve: LoadCurve = LoadCurve()
    source: str = "loads.gravity"


@dataclass(frozen=True)
class BoundaryConditions:
    constraints: tuple[Constraint, ...] = ()
    tractions: tuple[Traction, ...] = ()
    point_loads: tuple[PointLoad, ...] = ()
    gravity: Gravity | None = None


@dataclass(frozen=True)
class Selected:
    """What one boundary or load entry picked on the mesh (for the log and report.json)."""

    source: str  #: the scene key, e.g. "boundary.fixed[0]"
    what: str  #: its selection, e.g. "face xmin"
    nodes: int
    faces: int = 0  #: boundary faces (tractions)


@dataclass(frozen=True, eq=False)
class SurfaceFaces:
    """Faces of a mesh's surface as (element, side) pairs: the face ``HEX_FACES[side]`` of ``element``."""

    element: np.ndarray  #: (F,) int64
    side: np.ndarray  #: (F,) int64, 0..5

    def nodes(self, hexes: np.ndarray) -> np.ndarray:
        """(F, 4) the faces' node ids in ``hexes`` (outward ordered): after a cut, the clones where it gave them."""
        return np.asarray(hexes, np.int64)[self.element[:, None], HEX_FACES[self.side]]


@dataclass(frozen=True, eq=False)
class NodalPatterns:
    """P vector fields over ``n_nodes`` nodes, kept on the nodes where any of them is nonzero: pattern p is
    ``values[p]`` at ``nodes`` and zero elsewhere."""

    n_nodes: int
    nodes: np.ndarray  #: (K,) int64, sorted, unique
    values: np.ndarray  #: (P, K, 3) float64

    def __post_init__(self):
        nodes = np.asarray(self.nodes, np.int64)
        values = np.asarray(self.values, np.float64)
        if values.ndim != 3 or values.shape[1:] != (nodes.size, 3) or nodes.ndim != 1:
            raise ValueError(f"NodalPatterns: values of shape {values.shape} for {nodes.size} nodes, "
                             "not (P, K, 3)")
        if nodes.size and (nodes[0] < 0 or nodes[-1] >= self.n_nodes or np.any(np.diff(nodes) <= 0)):
            raise ValueError(f"NodalPatterns: nodes must be sorted, unique and below {self.n_nodes}")
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "values", values)

    @classmethod
    def none(cls, n_nodes: int) -> NodalPatterns:
        return cls(n_nodes, np.zeros(0, np.int64), np.zeros((0, 0, 3)))

    @classmethod
    def from_dense(cls, patterns: np.ndarray) -> NodalPatterns:
        """From a (P, N, 3) array: kept on the nodes where any pattern is nonzero."""
        patterns = np.asarray(patterns, np.float64)
        nodes = np.flatnonzero(np.any(patterns != 0.0, axis=(0, 2)))
        return cls(patterns.shape[1], nodes, patterns[:, nodes])

    @classmethod
    def stacked(cls, n_nodes: int, parts: list[tuple[np.ndarray, np.ndarray]]) -> NodalPatterns:
        """One pattern per (nodes (k,), values (k, 3)) of ``parts``; a node listed twice in a part sums."""
        if not parts:
            return cls.none(n_nodes)
        parts = [(np.asarray(i, np.int64), np.asarray(v, np.float64)) for i, v in parts]
        loaded = np.zeros(n_nodes, bool)  # a mask, not a sort: gravity's part is every node
        for i, _ in parts:
            loaded[i] = True
        nodes = np.flatnonzero(loaded)
        place = None  # node -> its row among ``nodes``, where a part needs it
        values = np.zeros((len(parts), nodes.size, 3))
        for p, (i, v) in enumerate(parts):
            once = bool(np.all(i[1:] > i[:-1]))  # each node once, in order (a face's nodes, every node)
            if once and i.size == nodes.size:  # then these are ``nodes`` themselves (gravity: every node)
                values[p] = v
                continue
            if place is None:
                place = np.cumsum(loaded) - 1
            if once:
                values[p, place[i]] = v
            else:
                np.add.at(values[p], place[i], v)
        return cls(n_nodes, nodes, values)

    def __len__(self) -> int:
        return self.values.shape[0]

    def dense(self) -> np.ndarray:
        """(P, N, 3) the patterns on every node."""
        out = np.zeros((len(self), self.n_nodes, 3))
        out[:, self.nodes] = self.values
        return out

    def combined(self, weights) -> np.ndarray:
        """(N, 3) sum_p weights[p] * pattern p."""
        out = np.zeros((self.n_nodes, 3))
        if len(self):
            out[self.nodes] = np.einsum("p,pki->ki", np.asarray(weights, np.float64), self.values)
        return out

    def totals(self) -> np.ndarray:
        """(P, 3) each pattern summed over the nodes (a force pattern's resultant)."""
        return self.values.sum(axis=1)


@dataclass(frozen=True, eq=False)
class ResolvedBoundary:
    free_mask: np.ndarray  #: (N, 3) float64, 1 free / 0 prescribed
    target_patterns: NodalPatterns  #: Q prescribed displacement patterns [m]
    target_curves: tuple[LoadCurve, ...]
    force_patterns: NodalPatterns  #: P force patterns [N]
    force_curves: tuple[LoadCurve, ...]
    selected: tuple[Selected, ...] = ()  #: per entry, what it selected
    #: the outer surface the tractions were resolved on (None: no traction), for the resolve after a cut
    surface: SurfaceFaces | None = None

    def forces_at(self, t: float) -> np.ndarray:
        return self.force_patterns.combined([c(t) for c in self.force_curves])


def prescribed_on_hull(mesh: HexMesh, values: np.ndarray) -> ResolvedBoundary:
    """Every node on the lattice hull held at ``values`` (N, 3), nothing else loaded: the boundary of
    a patch test (the interior must then reproduce a linear ``values`` field exactly)."""
    g = mesh.node_grid_index
    on = np.any((g == g.min(0)) | (g == g.max(0)), axis=1)
    free = np.ones((mesh.n_nodes, 3))
    free[on] = 0.0
    hull = np.flatnonzero(on)
    return ResolvedBoundary(free_mask=free,
                            target_patterns=NodalPatterns.stacked(mesh.n_nodes, [(hull, np.asarray(values)[hull])]),
                            target_curves=(LoadCurve(),), force_patterns=NodalPatterns.none(mesh.n_nodes),
                            force_curves=())


def _boundary_face_index(hexes: np.ndarray) -> np.ndarray:
    """(F,) flat indices 6 * element + side of the faces that belong to exactly one hexahedron."""
    faces = np.asarray(hexes, np.int64)[:, HEX_FACES].reshape(-1, 4)
    first, inverse = unique_rows(np.sort(faces, axis=1))
    return first[np.bincount(inverse) == 1]


def boundary_faces(hexes: np.ndarray) -> np.ndarray:
    """(F, 4) node ids of the faces that belong to exactly one hexahedron, outward ordered."""
    return np.asarray(hexes, np.int64)[:, HEX_FACES].reshape(-1, 4)[_boundary_face_index(hexes)]


def outer_surface(mesh: HexMesh) -> SurfaceFaces:
    """The faces of the body's outer surface: its boundary faces but those with an element on their other side.
    Two kinds of faces belong to one element only and are inside the body all the same: a coarse element's face
    on a finer neighbour's four (an octree's 2:1 interface, whose nodes hang), and the walls of a cut (twins on
    one lattice quad: a clone keeps its parent's lattice point). Each is found by the faces facing it on its
    plane: the same square, its four quarters, or the square twice its size it is a quarter of."""
    return outer_surface_of(mesh.hexes, mesh.node_grid_index)


def outer_surface_of(hexes: np.ndarray, node_grid_index: np.ndarray) -> SurfaceFaces:
    """:func:`outer_surface` of the elements ``hexes`` over nodes at the lattice points ``node_grid_index``
    (e.g. a topology of a cutting run's results)."""
    index = _boundary_face_index(hexes)
    element, side = index // 6, index % 6
    if index.size == 0:
        return SurfaceFaces(element, side)
    hexes = np.asarray(hexes, np.int64)
    grid = np.asarray(node_grid_index, np.int64)
    corners = grid[hexes[element[:, None], HEX_FACES[side]]]  # (F, 4, 3) lattice points
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    axis = np.argmin(hi - lo, axis=1)  # the face's normal axis: its corners share that coordinate
    f = np.arange(index.size)
    plane = lo[f, axis]
    inside = grid[hexes[element]].sum(axis=1)[f, axis] > 8 * plane  # the element lies on the plane's + side
    u, v = (axis + 1) % 3, (axis + 2) % 3
    size = hi[f, u] - lo[f, u]
    cu, cv = lo[f, u] + hi[f, u], lo[f, v] + hi[f, v]  # doubled centre: integer for any lattice square
    span = 4 * (int(grid.max()) + int(size.max()) + 1)
    dims = (3, 2, span, span, span, span)

    def key(sign, s, a, b):
        shifted = (axis, sign.astype(np.int64), plane + span // 4, s, a + span // 4, b + span // 4)
        return np.ravel_multi_index(shifted, dims)

    faces = np.sort(key(inside, size, cu, cv))
    facing = (~inside).astype(np.int64)
    covered = np.isin(key(facing, size, cu, cv), faces)  # a cut's wall
    half = size // 2
    for du in (-1, 1):
        for dv in (-1, 1):
            big = key(facing, 2 * size, cu + du * size, cv + dv * size)  # a quarter of a coarse face
            covered |= np.isin(big, faces)
            small = key(facing, half, cu + du * half, cv + dv * half)  # a coarse face on fine ones
            covered |= (half > 0) & (size % 2 == 0) & np.isin(small, faces)
    return SurfaceFaces(element[~covered], side[~covered])


def resolve(mesh: HexMesh, bc: BoundaryConditions, nodal_mass: np.ndarray,
            surface: SurfaceFaces | None = None) -> ResolvedBoundary:
    """The per-node arrays of ``bc`` on ``mesh``. ``surface``: the outer surface the tractions act on, where the
    caller has it (a cut keeps the elements and so the resolve before it's ``surface``); else found from the mesh."""
    n = mesh.n_nodes
    free = np.ones((n, 3))
    targets, target_curves = [], []
    selected = []
    lo, hi = extent(mesh.nodes)
    bounds = f"the mesh spans {np.round(lo, 6).tolist()}..{np.round(hi, 6).tolist()} m"
    for c in bc.constraints:
        sel = c.selection.node_mask(mesh)
        if not sel.any():
            raise SelectionError(c.source, f"{c.selection.describe()} selects no node of the mesh ({bounds})")
        selected.append(Selected(c.source, c.selection.describe(), int(sel.sum())))
        comp = np.array(c.components, dtype=bool)
        free[np.ix_(sel, comp)] = 0.0
        if any(c.value):
            held = np.flatnonzero(sel)
            targets.append((held, np.broadcast_to(np.where(comp, np.asarray(c.value, np.float64), 0.0),
                                                  (held.size, 3))))
            target_curves.append(c.curve)

    forces, force_curves = [], []
    if bc.gravity is not None:
        forces.append((np.arange(n), nodal_mass[:, None] * np.asarray(bc.gravity.acceleration)[None, :]))
        force_curves.append(bc.gravity.curve)
        selected.append(Selected(bc.gravity.source, "every node", n))
    if bc.tractions:
        surface = outer_surface(mesh) if surface is None else surface
        faces = surface.nodes(mesh.hexes)
        for tr in bc.tractions:
            sel = tr.selection.node_mask(mesh)
            on = faces[np.all(sel[faces], axis=1)]
            if len(on) == 0:
                raise SelectionError(tr.source, f"{tr.selection.describe()} covers no face of the outer surface "
                                     f"({bounds})")
            selected.append(Selected(tr.source, tr.selection.describe(), int(distinct(on).size), int(len(on))))
            p = mesh.nodes[on]
            area = 0.5 * np.linalg.norm(np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1]), axis=1)
            forces.append((on.reshape(-1), np.repeat(area / 4.0, 4)[:, None] * np.asarray(tr.value)[None, :]))
            force_curves.append(tr.curve)
    for pl in bc.point_loads:
        node = int(np.argmin(np.linalg.norm(mesh.nodes - np.asarray(pl.point), axis=1)))
        selected.append(Selected(pl.source, f"the node nearest {list(pl.point)}", 1))
        forces.append((np.array([node]), np.asarray(pl.force, np.float64)[None, :]))
        force_curves.append(pl.curve)

    return ResolvedBoundary(
        free_mask=free,
        target_patterns=NodalPatterns.stacked(n, targets),
        target_curves=tuple(target_curves),
        force_patterns=NodalPatterns.stacked(n, forces),
        force_curves=tuple(force_curves),
        selected=tuple(selected),
        surface=surface if bc.tractions else None,
    )
