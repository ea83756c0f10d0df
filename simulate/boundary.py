"""Boundary conditions and loads: typed descriptions and their resolution onto a mesh (NumPy).

A scene's ``boundary`` and ``loads`` sections load into these frozen dataclasses; :func:`resolve`
turns them into per-node arrays the solver uses:

* a DoF mask (N, 3): 1 where the DoF is free, 0 where it is prescribed;
* target patterns (Q, N, 3) with load curves: prescribed displacement u(t) = sum_q c_q(t) U_q;
* force patterns (P, N, 3) with load curves: external force f(t) = sum_p c_p(t) F_p.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from simulate.index_ranges import unique_rows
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
        lo, hi = x.min(axis=0), x.max(axis=0)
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
class ResolvedBoundary:
    free_mask: np.ndarray  #: (N, 3) float64, 1 free / 0 prescribed
    target_patterns: np.ndarray  #: (Q, N, 3) float64 prescribed displacement patterns [m]
    target_curves: tuple[LoadCurve, ...]
    force_patterns: np.ndarray  #: (P, N, 3) float64 force patterns [N]
    force_curves: tuple[LoadCurve, ...]
    selected: tuple[Selected, ...] = ()  #: per entry, what it selected

    def forces_at(self, t: float) -> np.ndarray:
        w = np.array([c(t) for c in self.force_curves])
        return np.einsum("p,pni->ni", w, self.force_patterns) if len(w) else np.zeros(self.free_mask.shape)


def prescribed_on_hull(mesh: HexMesh, values: np.ndarray) -> ResolvedBoundary:
    """Every node on the lattice hull held at ``values`` (N, 3), nothing else loaded: the boundary of
    a patch test (the interior must then reproduce a linear ``values`` field exactly)."""
    g = mesh.node_grid_index
    on = np.any((g == g.min(0)) | (g == g.max(0)), axis=1)
    free = np.ones((mesh.n_nodes, 3))
    free[on] = 0.0
    return ResolvedBoundary(free_mask=free, target_patterns=np.where(on[:, None], values, 0.0)[None],
                            target_curves=(LoadCurve(),), force_patterns=np.zeros((0, mesh.n_nodes, 3)),
                            force_curves=())


def boundary_faces(hexes: np.ndarray) -> np.ndarray:
    """(F, 4) node ids of the faces that belong to exactly one hexahedron, outward ordered."""
    faces = np.asarray(hexes, np.int64)[:, HEX_FACES].reshape(-1, 4)
    first, inverse = unique_rows(np.sort(faces, axis=1))
    return faces[first[np.bincount(inverse) == 1]]


def resolve(mesh: HexMesh, bc: BoundaryConditions, nodal_mass: np.ndarray) -> ResolvedBoundary:
    n = mesh.n_nodes
    free = np.ones((n, 3))
    targets, target_curves = [], []
    selected = []
    lo, hi = mesh.nodes.min(axis=0), mesh.nodes.max(axis=0)
    bounds = f"the mesh spans {np.round(lo, 6).tolist()}..{np.round(hi, 6).tolist()} m"
    for c in bc.constraints:
        sel = c.selection.node_mask(mesh)
        if not sel.any():
            raise SelectionError(c.source, f"{c.selection.describe()} selects no node of the mesh ({bounds})")
        selected.append(Selected(c.source, c.selection.describe(), int(sel.sum())))
        comp = np.array(c.components, dtype=bool)
        free[np.ix_(sel, comp)] = 0.0
        if any(c.value):
            pattern = np.zeros((n, 3))
            pattern[np.ix_(sel, comp)] = np.asarray(c.value)[comp]
            targets.append(pattern)
            target_curves.append(c.curve)

    forces, force_curves = [], []
    if bc.gravity is not None:
        forces.append(nodal_mass[:, None] * np.asarray(bc.gravity.acceleration)[None, :])
        force_curves.append(bc.gravity.curve)
        selected.append(Selected(bc.gravity.source, "every node", n))
    if bc.tractions:
        faces = boundary_faces(mesh.hexes)
        for tr in bc.tractions:
            sel = tr.selection.node_mask(mesh)
            on = faces[np.all(sel[faces], axis=1)]
            if len(on) == 0:
                raise SelectionError(tr.source, f"{tr.selection.describe()} covers no boundary face of the mesh "
                                     f"({bounds})")
            selected.append(Selected(tr.source, tr.selection.describe(), int(np.unique(on).size), int(len(on))))
            p = mesh.nodes[on]
            area = 0.5 * np.linalg.norm(np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 1]), axis=1)
            pattern = np.zeros((n, 3))
            np.add.at(pattern, on.reshape(-1), np.repeat(area / 4.0, 4)[:, None] * np.asarray(tr.value)[None, :])
            forces.append(pattern)
            force_curves.append(tr.curve)
    for pl in bc.point_loads:
        node = int(np.argmin(np.linalg.norm(mesh.nodes - np.asarray(pl.point), axis=1)))
        selected.append(Selected(pl.source, f"the node nearest {list(pl.point)}", 1))
        pattern = np.zeros((n, 3))
        pattern[node] = pl.force
        forces.append(pattern)
        force_curves.append(pl.curve)

    return ResolvedBoundary(
        free_mask=free,
        target_patterns=np.array(targets).reshape(len(targets), n, 3),
        target_curves=tuple(target_curves),
        force_patterns=np.array(forces).reshape(len(forces), n, 3),
        force_curves=tuple(force_curves),
        selected=tuple(selected),
    )
