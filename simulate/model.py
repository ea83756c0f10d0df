"""The simulation model: hexahedral mesh, materials and the reference-element table.

``model.h5`` is the artifact between the ``mesh`` and ``simulate`` stages; this module owns its layout:

    /mesh/nodes            (N, 3) float64   rest positions, world coordinates [m]
    /mesh/hexes            (E, 8) int32     node ids, VTK_HEXAHEDRON order (see simulate.hex8)
    /mesh/material         (E,)   int32     index into /materials
    /mesh/label            (E,)   int32     label value of the voxels the element came from
    /mesh/level            (E,)   int8      size level: edge = 2**level * reference edge
    /mesh/node_grid_index  (N, 3) int32     integer lattice position of each node (finest level units)
    /mesh/reference_hex    (8, 3) float64   node offsets of a level-0 element (its shape, any orientation)
    /mesh attrs voxel_level  int            the level of one cell of the source grid (0 unless elements were
                                            refined below it: cutting.refine_below_voxel; 0 when absent)
    /materials             compound rows (name, label, E, nu, density)
    /constraints/{node, row_ptr, master, weight}   hanging-node rows u[node] = sum w u[master] (CSR)
    /domains/subdomain     (E,)   int32     sub-domain of each element (octree meshes)
    /domains/{material, voxels, adjacency, interface_faces, boundary_elements}   sub-domain table
    attrs: hexcut_version, inputs_digest, voxel_spacing, origin, direction, coarsen, index_to_world,
           element (simulate.hex8.ELEMENTS; "hex8" when absent)

Elements of several sizes share one reference shape, so the per-(material, level) stiffness is
``2**level * K_ref[material]``: the table has one entry per material (paper Section 5.1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from simulate import hex8


@dataclass(frozen=True)
class Material:
    name: str
    label: int  #: label value in the volume
    E: float  #: Young's modulus [Pa]
    nu: float  #: Poisson's ratio
    density: float  #: [kg/m^3]


@dataclass(frozen=True, eq=False)
class HexMesh:
    """A conforming or (later) hierarchical hexahedral mesh. Node order per hex: simulate.hex8."""

    nodes: np.ndarray  #: (N, 3) float64 rest positions [m]
    hexes: np.ndarray  #: (E, 8) int32 node ids
    material: np.ndarray  #: (E,) int32 index into the model's materials
    label: np.ndarray  #: (E,) int32 source label value
    level: np.ndarray  #: (E,) int8 size level, edge = 2**level reference edges
    node_grid_index: np.ndarray  #: (N, 3) int32 lattice coordinates of nodes
    reference_hex: np.ndarray  #: (8, 3) float64 node offsets of one level-0 element
    #: the level of one cell of the source grid (a voxel, or a block of mesh.coarsen^3): 0 unless elements were
    #: refined below it (simulate.refinement.subdivided), so that "voxels" in a scene keep their size
    voxel_level: int = 0

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_elements(self) -> int:
        return int(self.hexes.shape[0])

    @cached_property
    def scale(self) -> np.ndarray:
        """(E,) float64 size factor of each element relative to the reference hex (made once per mesh, read-only:
        a cut's update asked for it three times, 10 ms each at 1M elements)."""
        scale = np.ldexp(1.0, self.level.astype(np.int64))
        scale.setflags(write=False)
        return scale



@dataclass(frozen=True, eq=False)
class Constraints:
    """Hanging-node rows ``u[node[r]] = sum_k weight[k] u[master[k]]`` for k in row_ptr[r]:row_ptr[r+1];
    masters are independent nodes (chains are closed when the rows are built)."""

    node: np.ndarray  #: (H,) int32 constrained (hanging) node ids
    row_ptr: np.ndarray  #: (H + 1,) int32
    master: np.ndarray  #: (nnz,) int32 independent node ids
    weight: np.ndarray  #: (nnz,) float64, each row sums to 1

    @staticmethod
    def empty() -> Constraints:
        return Constraints(np.zeros(0, np.int32), np.zeros(1, np.int32), np.zeros(0, np.int32), np.zeros(0))

    @property
    def count(self) -> int:
        return int(self.node.shape[0])

    def matrix(self, n_nodes: int):
        """(N, N) scipy CSR P with u = P u: identity rows for independent nodes, the rows above for hanging."""
        from scipy import sparse

        is_hanging = np.zeros(n_nodes, bool)
        is_hanging[self.node] = True
        keep = np.flatnonzero(~is_hanging)
        counts = np.diff(self.row_ptr)
        r = np.concatenate([keep, np.repeat(self.node, counts)])
        c = np.concatenate([keep, self.master])
        w = np.concatenate([np.ones(keep.size), self.weight])
        return sparse.csr_matrix((w, (r, c)), shape=(n_nodes, n_nodes))


@dataclass(frozen=True, eq=False)
class Model:
    mesh: HexMesh
    materials: tuple[Material, ...]
    metadata: dict = field(default_factory=dict)
    constraints: Constraints = field(default_factory=Constraints.empty)
    domains: dict = field(default_factory=dict)  #: subdomain (E,), material, voxels, adjacency, ... (octree)
    element: str = "hex8"  #: hex8.ELEMENTS: "hex8" (full integration) or "hex8-bbar" (mean dilatation)

    def reference_stiffness(self) -> np.ndarray:
        """(M, 8, 8, 3, 3) nodal stiffness blocks of the level-0 element for each material."""
        X = self.mesh.reference_hex
        return np.stack(
            [hex8.stiffness_blocks(hex8.element_stiffness(X, m.E, m.nu, self.element)) for m in self.materials]
        )

    def reference_lame_stiffness(self) -> np.ndarray:
        """(2, 8, 8, 3, 3) the level-0 element's stiffness for (lambda, mu) = (1, 0) and (0, 1): it is linear
        in the two (E = 1, nu = 0 is lambda 0, mu 1/2; E = 2.5, nu = 0.25 is lambda = mu = 1)."""
        X = self.mesh.reference_hex
        K_mu = 2.0 * hex8.element_stiffness(X, 1.0, 0.0, self.element)
        K_lam = hex8.element_stiffness(X, 2.5, 0.25, self.element) - K_mu
        return np.stack([hex8.stiffness_blocks(K_lam), hex8.stiffness_blocks(K_mu)])

    def lame(self) -> np.ndarray:
        """(M, 2) each material's (lambda, mu)."""
        return np.array([hex8.lame_parameters(m.E, m.nu) for m in self.materials]).reshape(-1, 2)

    def reference_center_gradients(self) -> np.ndarray:
        """(8, 3) dN/dX at the centre of the level-0 element."""
        return hex8.center_gradients(self.mesh.reference_hex)

    def reference_volume(self) -> float:
        return hex8.element_volume(self.mesh.reference_hex)

    def lumped_mass(self) -> np.ndarray:
        """(N,) lumped (row-sum) nodal masses: each element gives rho * V / 8 to each of its nodes. Made once per
        model (a model does not change) and read-only: a cut's update asks for it twice (its boundary and its
        simulation), 0.06-0.1 s each at 1M elements."""
        cached = self.__dict__.get("_lumped_mass")
        if cached is None:
            cached = np.zeros(self.mesh.n_nodes)
            np.add.at(cached, self.mesh.hexes.reshape(-1), np.repeat(self.corner_masses(), 8))
            self.keep_lumped_mass(cached)
        return cached

    def materials_present(self) -> np.ndarray:
        """The material ids some element has, ascending (np.unique of the elements' ids, counted rather than
        sorted: a pass over 1M elements, not a sort)."""
        return np.flatnonzero(np.bincount(self.mesh.material, minlength=len(self.materials)))

    def corner_masses(self, elements: np.ndarray | None = None) -> np.ndarray:
        """rho * V / 8 of each element (of ``elements`` only, where given): what it gives each of its corners.
        The same arithmetic for a few elements as for all, so a mass summed anew from them is bit for bit the
        whole sum's."""
        material, scale = self.mesh.material, self.mesh.scale
        if elements is not None:
            material, scale = material[elements], scale[elements]
        rho = np.array([m.density for m in self.materials])[material]
        return rho * self.reference_volume() * scale**3 / 8.0

    def keep_lumped_mass(self, mass: np.ndarray) -> None:
        """Take ``mass`` as :meth:`lumped_mass` (one that the caller summed as it sums, e.g. a cut's update
        from the mass before it: simulate.cutting.cut_model)."""
        mass = np.asarray(mass, np.float64)
        if mass.shape != (self.mesh.n_nodes,):
            raise ValueError(f"lumped mass: shape {mass.shape}, not ({self.mesh.n_nodes},)")
        mass.setflags(write=False)
        object.__setattr__(self, "_lumped_mass", mass)  # a cache, not a field: dataclasses.replace drops it


_MATERIAL_DTYPE = np.dtype(
    [("name", h5py.string_dtype()), ("label", "<i4"), ("E", "<f8"), ("nu", "<f8"), ("density", "<f8")]
)


def write_model(path: Path, model: Model) -> None:
    """Write model.h5 (caller handles the temporary name and rename)."""
    m = model.mesh
    with h5py.File(path, "w") as f:
        g = f.create_group("mesh")
        g.create_dataset("nodes", data=m.nodes.astype(np.float64))
        g.create_dataset("hexes", data=m.hexes.astype(np.int32))
        g.create_dataset("material", data=m.material.astype(np.int32))
        g.create_dataset("label", data=m.label.astype(np.int32))
        g.create_dataset("level", data=m.level.astype(np.int8))
        g.create_dataset("node_grid_index", data=m.node_grid_index.astype(np.int32))
        g.create_dataset("reference_hex", data=m.reference_hex.astype(np.float64))
        g.attrs["voxel_level"] = int(m.voxel_level)
        rows = np.array([(x.name, x.label, x.E, x.nu, x.density) for x in model.materials], dtype=_MATERIAL_DTYPE)
        f.create_dataset("materials", data=rows)
        c = f.create_group("constraints")
        for k in ("node", "row_ptr", "master", "weight"):
            c.create_dataset(k, data=getattr(model.constraints, k))
        d = f.create_group("domains")
        for k, v in model.domains.items():
            d.create_dataset(k, data=v)
        for k, v in model.metadata.items():
            f.attrs[k] = v
        f.attrs["element"] = model.element


def read_model(path: Path) -> Model:
    with h5py.File(path, "r") as f:
        g = f["mesh"]
        mesh = HexMesh(
            nodes=g["nodes"][()],
            hexes=g["hexes"][()],
            material=g["material"][()],
            label=g["label"][()],
            level=g["level"][()],
            node_grid_index=g["node_grid_index"][()],
            reference_hex=g["reference_hex"][()],
            voxel_level=int(g.attrs.get("voxel_level", 0)),  # files written before the key: level 0 = voxel
        )
        mats = tuple(
            Material(
                name=r["name"].decode() if isinstance(r["name"], bytes) else str(r["name"]),
                label=int(r["label"]),
                E=float(r["E"]),
                nu=float(r["nu"]),
                density=float(r["density"]),
            )
            for r in f["materials"][()]
        )
        meta = {k: f.attrs[k] for k in f.attrs if k != "element"}
        element = f.attrs.get("element", "hex8")  # files written before the key: full integration
        element = element.decode() if isinstance(element, bytes) else str(element)
        c = f.get("constraints")
        constraints = Constraints(*(c[k][()] for k in ("node", "row_ptr", "master", "weight"))) \
            if c is not None and "node" in c else Constraints.empty()
        domains = {k: v[()] for k, v in f["domains"].items()} if "domains" in f else {}
    return Model(mesh=mesh, materials=mats, metadata=meta, constraints=constraints, domains=domains,
                 element=element)
