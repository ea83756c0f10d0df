"""The overlapping meshless (EFG) domain between material sub-domains (paper Section 3, Figure 3).

Built from the elements within ``layers`` element rings of the sub-domain interfaces (the octree keeps
them at the finest level). Its sampling points are those elements' vertices, its background
integration grid their hexahedra (2x2x2 Gauss points, each with its element's material stiffness).
``Overlap`` holds, over the overlap's local node ids:

    E    (n, n)   sparse   phi_I(x_J): EFG parameters -> field values at the FE nodes (eq. 6's map)
    K    (3n, 3n) sparse   EFG stiffness  sum_q B_q^T C_q B_q w_q
    M    (n,)              row-sum lumped EFG mass  sum_q rho_q phi_I(x_q) w_q

and which nodes are the overlap's boundary (nodes shared with elements outside it), where the EFG
correction must vanish because the FE solution there is the boundary condition.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from simulate import hex8, meshless
from simulate.cutting import shared_faces
from simulate.model import Model

#: Support radius in units of (material distance / local element size): 2.2 gives every point of a
#: regular grid at least 4 non-coplanar supporting points with weights well above round-off.
SUPPORT_FACTOR = 2.2


@dataclass(frozen=True, eq=False)
class Overlap:
    elements: np.ndarray  #: (B,) int32 global element ids of the overlap's hexahedra
    nodes: np.ndarray  #: (n,) int32 global node ids of its sampling points
    boundary: np.ndarray  #: (n,) bool: also a node of an element outside the overlap
    interface: np.ndarray  #: (n,) bool: a node shared by elements of two or more sub-domains
    m: np.ndarray  #: (B,) material parameter of each overlap element
    radius: np.ndarray  #: (n,) support radius (material distance units) of each sampling point
    E: sparse.csr_matrix
    K: sparse.csr_matrix | None
    M: np.ndarray | None
    supports_per_point: float  #: mean number of sampling points supporting a Gauss point
    seconds: dict  #: build times: distances, shape functions, assembly

    @property
    def n(self) -> int:
        return int(self.nodes.shape[0])


def element_subdomains(model: Model) -> np.ndarray:
    """(E,) sub-domain of each element: connected components of same-material elements sharing a face
    (what the octree mesher stores in model.domains; computed here for meshes that lack it)."""
    from scipy.sparse.csgraph import connected_components

    if "subdomain" in model.domains:
        return np.asarray(model.domains["subdomain"])
    hexes = model.mesh.hexes
    a, b = shared_faces(hexes).elements.T
    same = model.mesh.material[a] == model.mesh.material[b]
    g = sparse.csr_matrix((np.ones(int(same.sum())), (a[same], b[same])), shape=(len(hexes), len(hexes)))
    return connected_components(g, directed=False)[1].astype(np.int32)


def interface_nodes(model: Model) -> np.ndarray:
    """(N,) bool: nodes whose elements belong to two or more sub-domains."""
    sub = element_subdomains(model)
    n = model.mesh.n_nodes
    lo = np.full(n, np.iinfo(np.int32).max)
    hi = np.full(n, -1)
    flat = model.mesh.hexes.reshape(-1)
    np.minimum.at(lo, flat, np.repeat(sub, 8))
    np.maximum.at(hi, flat, np.repeat(sub, 8))
    return hi > lo


def overlap_elements(model: Model, layers: int, interface: np.ndarray | None = None) -> np.ndarray:
    """Elements within ``layers`` rings of the interface (ring 1: elements touching an interface node);
    ``interface``: interface_nodes(model), when the caller has it."""
    hexes = model.mesh.hexes
    marked = interface_nodes(model) if interface is None else interface
    chosen = np.zeros(model.mesh.n_elements, bool)
    for _ in range(layers):
        ring = marked[hexes].any(axis=1) & ~chosen
        chosen |= ring
        marked = np.zeros_like(marked)
        marked[hexes[chosen].reshape(-1)] = True
    return np.flatnonzero(chosen).astype(np.int32)


def build_overlap(model: Model, layers: int = 2, assemble: bool = True,
                  interface: np.ndarray | None = None) -> Overlap:
    """The overlap of ``model``'s sub-domain interfaces; ``assemble=False`` skips K and M (timing, large
    overlaps); ``interface``: interface_nodes(model), when the caller has it."""
    mesh = model.mesh
    t0 = time.perf_counter()
    interface_all = interface_nodes(model) if interface is None else interface
    elems = overlap_elements(model, layers, interface_all)
    if elems.size == 0:
        raise ValueError("no interface between sub-domains: a homogeneous scene needs no overlap")
    g_nodes, local = np.unique(mesh.hexes[elems].reshape(-1), return_inverse=True)
    hexes = local.reshape(-1, 8)
    X = mesh.nodes[g_nodes]
    n = len(g_nodes)
    outside = np.ones(mesh.n_elements, bool)
    outside[elems] = False
    in_outside = np.zeros(mesh.n_nodes, bool)
    in_outside[mesh.hexes[outside].reshape(-1)] = True
    boundary = in_outside[g_nodes]
    interface = interface_all[g_nodes]

    E_mod = np.array([mt.E for mt in model.materials])
    m_mat = meshless.material_parameter(E_mod)
    mat = mesh.material[elems]
    m = m_mat[mat]
    h_elem = np.linalg.norm(mesh.reference_hex[6] - mesh.reference_hex[0]) / np.sqrt(3.0) * mesh.scale[elems]
    m_node = np.zeros(n)
    h_node = np.zeros(n)
    np.maximum.at(m_node, hexes.reshape(-1), np.repeat(m, 8))
    np.maximum.at(h_node, hexes.reshape(-1), np.repeat(h_elem, 8))
    radius = SUPPORT_FACTOR * h_node * m_node

    indptr, indices, weights = meshless.element_graph(hexes, X, m)
    src, dst, dist = meshless.node_distances(indptr, indices, weights, radius)
    # D[J, I]: distance from sampling point I to node J (explicit zeros kept by the offset)
    D = sparse.csr_matrix((dist + 1e-300, (dst, src)), shape=(n, n))
    D.sort_indices()
    d_data = D.data - 1e-300
    t1 = time.perf_counter()
    E_vals = meshless.node_shape_functions(D.indptr.astype(np.int64), D.indices.astype(np.int64), d_data, X,
                                           radius, h_node)
    Emat = sparse.csr_matrix((E_vals, D.indices, D.indptr), shape=(n, n))
    pts, wts = hex8.gauss_2x2x2()
    N = hex8.shape_functions(pts)  # (8 q, 8 a)
    gp_ptr, support, phi, dphi, _ = meshless.gauss_shape_functions(
        hexes.astype(np.int64), X, m, radius, h_elem, D.indptr.astype(np.int64), D.indices.astype(np.int64),
        d_data, N)
    t2 = time.perf_counter()
    K, Mv = (_assemble(model, hexes, X, mat, gp_ptr, support, phi, dphi, n) if assemble
             else (None, None))
    t3 = time.perf_counter()
    n_support = int(gp_ptr[-1])
    return Overlap(elements=elems, nodes=g_nodes.astype(np.int32), boundary=boundary, interface=interface, m=m,
                   radius=radius, E=Emat, K=K, M=Mv, supports_per_point=n_support / (8 * len(elems)),
                   seconds={"distances": t1 - t0, "shape_functions": t2 - t1, "assembly": t3 - t2})


def _assemble(model, hexes, X, mat, gp_ptr, support, phi, dphi, n):
    """EFG stiffness sum_q B_q^T C_q B_q w_q (3n, 3n) and row-sum lumped mass (n,) on the background hexes."""
    pts, wts = hex8.gauss_2x2x2()
    dN = hex8.shape_gradients_reference(pts)  # (8 q, 8 a, 3)
    J = np.einsum("eai,qak->eqik", X[hexes], dN)
    wq = (wts[None, :] * np.linalg.det(J)).reshape(-1)  # (8B,) in Gauss point order
    lame = np.array([hex8.lame_parameters(mt.E, mt.nu) for mt in model.materials])
    rho = np.array([mt.density for mt in model.materials])
    per_q = np.repeat(mat, 8)
    indptr, cols, blocks, Mv = meshless.efg_stiffness(gp_ptr, support, phi, dphi, wq, lame[per_q, 0],
                                                      lame[per_q, 1], rho[per_q], n)
    K = sparse.bsr_matrix((blocks, cols, indptr), shape=(3 * n, 3 * n)).tocsr()
    return K, Mv
