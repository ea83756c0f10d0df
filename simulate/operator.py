"""The step's matrix-free operator, in one precision, on one Warp device.

:class:`ElementData` owns what the product needs per element and per node (node ids, material,
size factor, reference stiffness, rotations, lumped mass, hanging-node rows) in one precision;
:class:`WarpedStiffnessOperator` applies

    out = P (c_mass M + c_stiff K_R) P x + (I - P) x,     P the free mask (ones: the raw operator),

and :meth:`ElementData.jacobi_inverse` gives its diagonal's inverse. With hanging nodes the
stiffness part is C^T K_R C (C the constraint interpolation): the masked x is expanded onto the
hanging nodes, multiplied element by element, and the hanging rows of the product are gathered
back onto their masters (M is the row-sum lumped C^T M C).

Every sum over elements or hanging rows is bit-reproducible (issue 13): the element products write
their corners into the mesh's one corner buffer and each node sums its own in a fixed order
(simulate.kernels.elastic.NodeIncidence; ElementData owns it and shares it with the float32 data of
SinglePrecisionOperator), and hanging-node forces go to their masters one thread per master.
``ElementData(deterministic=False)`` scatters with float atomics instead, to measure what this costs.

The simulation holds one ElementData in float64 (the state's, for residuals) and, for
``precision: float32``, an operator on float32 vectors over it for the float32 iterations of
simulate.kernels.pcg.JacobiPCG.solve_reliable: :class:`SinglePrecisionOperator` (everything in float32,
the cheapest), or :class:`MixedPrecisionOperator` (float32 vectors and rotations, float64 stiffness
table and arithmetic, one rounding per node: CG converges in fewer iterations on ill-conditioned
static problems, at about 1.8x the cost per iteration on an H200).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from simulate.index_ranges import concatenated_ranges
from simulate.kernels.elastic import NodeIncidence, elastic_kernels, mixed_kernels
from simulate.kernels.precision import rotations_to_single, scaled_to_single
from simulate.model import Constraints


def identity_rotations(n: int, mat33, device) -> wp.array:
    """(n,) identity rotations of type ``mat33``, filled on the device: at 1M elements the host array it
    replaces was 72 MB to fill and copy over at every cut's update."""
    return wp.full(n, mat33(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), dtype=mat33, device=device)


@dataclass(frozen=True, eq=False)
class HangingLayout:
    """The hanging-node constraints' index arrays on a device, in no precision: C's rows by hanging node, C^T's by
    master (in hanging-row order) and the terms diag(C^T K C) adds at the masters
    (:func:`constrained_diagonal_terms`); the weights stay float64 on the host for each precision to round. Made once
    per mesh and shared by its ElementData of every precision (at 109k octree elements a layout took 0.3 s of host
    work on an H100 host, and the float32 operators made it again, twice: benchmarks/RESULTS.md)."""

    device: wp.Device
    n_nodes: int
    node: wp.array  #: (H,) int32 the hanging nodes
    row_ptr: wp.array  #: (H + 1,) int32 their rows of C
    master: wp.array  #: (W,) int32 each row entry's master
    masters: wp.array  #: (M,) int32 the masters, ascending
    master_ptr: wp.array  #: (M + 1,) int32 each master's entries of C^T
    master_hanging: wp.array  #: (W,) int32 the hanging node of each, in hanging-row order
    #: (masters, term_ptr, term_element, term_corners) of constrained_diagonal_terms, int32
    diagonal_terms: tuple
    weight: np.ndarray  #: (W,) float64 C's weights, row by row
    master_weight: np.ndarray  #: (W,) float64 the same in C^T's order
    diagonal_weight: np.ndarray  #: (T,) float64 the diagonal terms' weights

    @property
    def n_hanging(self) -> int:
        return int(self.node.shape[0])

    @property
    def n_masters(self) -> int:
        return int(self.masters.shape[0])

    @property
    def n_diagonal_masters(self) -> int:
        return int(self.diagonal_terms[0].shape[0])

    @classmethod
    def of(cls, hexes: np.ndarray, constraints: Constraints, n_nodes: int, device) -> HangingLayout:
        """The layout of ``constraints`` (with hanging nodes) over the mesh ``hexes`` (host), on ``device``."""
        device = wp.get_device(device)

        def ints(a):
            return wp.array(np.ascontiguousarray(a, np.int32), dtype=wp.int32, device=device)

        rows = np.repeat(np.arange(constraints.count), np.diff(constraints.row_ptr))
        order = np.argsort(constraints.master, kind="stable")
        masters, counts = np.unique(constraints.master[order], return_counts=True)
        terms = constrained_diagonal_terms(hexes, constraints, n_nodes)
        weight = np.asarray(constraints.weight, np.float64)
        return cls(device, int(n_nodes), ints(constraints.node), ints(constraints.row_ptr), ints(constraints.master),
                   ints(masters), ints(np.concatenate([[0], np.cumsum(counts)])), ints(constraints.node[rows[order]]),
                   tuple(ints(a) for a in terms[:4]), weight, weight[order], np.asarray(terms[4], np.float64))


class ElementData:
    """Per-element and per-node arrays of the warped-stiffness product in one precision.

    ``incidence``: the mesh's node -> (element, corner) CSR and corner buffer, made here when None (data of
    another precision over the same mesh passes its own to share it); ``hanging``: the constraints'
    :class:`HangingLayout`, likewise (made here when None and the mesh has hanging nodes). ``deterministic``
    (default): node sums in a fixed order, bit-reproducible; False: float atomics (their order varies on CUDA)."""

    def __init__(self, scalar, device, hexes: wp.array, material: wp.array, scale: np.ndarray,
                 K_ref: np.ndarray, nodal_mass: np.ndarray, constraints: Constraints, c_mass: float,
                 c_stiff: float, incidence: NodeIncidence | None = None, deterministic: bool = True,
                 hanging: HangingLayout | None = None):
        self.scalar = scalar
        self.np_dtype = np.float32 if scalar == wp.float32 else np.float64
        self.k = k = elastic_kernels(scalar)
        self.device = wp.get_device(device)
        if hexes.device != self.device or material.device != self.device:
            raise ValueError("ElementData: hexes and material must live on the data's device")
        self.n_elements = int(hexes.shape[0])
        self.n_nodes = int(nodal_mass.shape[0])
        if material.shape[0] != self.n_elements or scale.shape[0] != self.n_elements:
            raise ValueError("ElementData: material and scale need one entry per element")
        dev = self.device
        self.hexes, self.material = hexes, material
        self.scale = wp.array(scale.astype(self.np_dtype), dtype=scalar, device=dev)
        self.K_table = wp.array(K_ref.astype(self.np_dtype), dtype=k.mat33, device=dev)
        self.mass = wp.array(nodal_mass.astype(self.np_dtype), dtype=scalar, device=dev)
        self.R = identity_rotations(self.n_elements, k.mat33, dev)
        self.constraints = constraints
        self.n_hanging = constraints.count
        self.n_masters = 0
        #: the constraints' index arrays on the device, shared with the data of another precision over this mesh
        self.hanging = None
        if self.n_hanging:
            if hanging is None:
                hanging = HangingLayout.of(hexes.numpy(), constraints, self.n_nodes, dev)
            elif hanging.device != dev or hanging.n_hanging != self.n_hanging or hanging.n_nodes != self.n_nodes:
                raise ValueError("ElementData: the hanging layout is of other constraints or another device")
            self.hanging = h = hanging
            self.c_node, self.c_row_ptr, self.c_master = h.node, h.row_ptr, h.master
            self.c_weight = wp.array(h.weight.astype(self.np_dtype), dtype=scalar, device=dev)
            self.n_masters = h.n_masters
            self.c_masters, self.c_master_ptr, self.c_master_hanging = h.masters, h.master_ptr, h.master_hanging
            self.c_master_weight = wp.array(h.master_weight.astype(self.np_dtype), dtype=scalar, device=dev)
            self.n_diagonal_masters = h.n_diagonal_masters
            self._diag_terms = [*h.diagonal_terms, wp.array(h.diagonal_weight.astype(self.np_dtype), dtype=scalar,
                                                            device=dev)]
        self.c_mass, self.c_stiff = float(c_mass), float(c_stiff)
        self.deterministic = bool(deterministic)
        if incidence is None:
            incidence = NodeIncidence(hexes.numpy(), self.n_nodes, dev)
        if incidence.device != dev or incidence.n_elements != self.n_elements or incidence.n_nodes != self.n_nodes:
            raise ValueError("ElementData: the incidence is of another mesh or device")
        self.incidence = incidence
        if self.deterministic:
            incidence.parts(scalar)  # the corner buffer now, not first inside a captured CUDA graph
        self.ones = wp.full(self.n_nodes, 1.0, dtype=k.vec3, device=dev)
        self._diag = self.zeros()
        self._block_columns = None  #: block_jacobi_inverse's three column sums, made when first used

    def vec3(self, a: np.ndarray) -> wp.array:
        """A (N, 3) array of this precision on this device."""
        return wp.array(np.ascontiguousarray(a, dtype=self.np_dtype), dtype=self.k.vec3, device=self.device)

    def zeros(self) -> wp.array:
        """A (N,) vec3 array of zeros of this precision, made on the device (no host array of the body's size)."""
        return wp.zeros(self.n_nodes, dtype=self.k.vec3, device=self.device)

    def expand(self, x: wp.array) -> None:
        """x[hanging] <- interpolation of x at their masters (no-op without hanging nodes)."""
        if self.n_hanging:
            wp.launch(self.k.constraint_expand, dim=self.n_hanging, device=self.device,
                      inputs=[x, self.c_node, self.c_row_ptr, self.c_master, self.c_weight])

    def gather(self, f: wp.array) -> None:
        """f <- C^T f: hanging nodes' forces to their masters (no-op without hanging nodes)."""
        if not self.n_hanging:
            return
        if self.deterministic:
            wp.launch(self.k.constraint_gather_masters, dim=self.n_masters, device=self.device,
                      inputs=[f, self.c_masters, self.c_master_ptr, self.c_master_hanging, self.c_master_weight])
            wp.launch(self.k.constraint_clear, dim=self.n_hanging, device=self.device, inputs=[f, self.c_node])
        else:
            wp.launch(self.k.constraint_gather, dim=self.n_hanging, device=self.device,
                      inputs=[f, self.c_node, self.c_row_ptr, self.c_master, self.c_weight])

    def stiffness_product(self, p: wp.array, mask: wp.array, R: wp.array, out: wp.array, mixed: bool = False) -> None:
        """out = sum_e s_e R_e K_e R_e^T (mask * p)_e (out overwritten). ``mixed``: p, mask and R in float32, the
        arithmetic and out in float64 (this data must be float64; simulate.kernels.elastic.mixed_kernels)."""
        k = mixed_kernels() if mixed else self.k
        inputs = [p, mask, self.hexes, self.material, self.scale, self.K_table, R]
        if self.deterministic:
            parts = self.incidence.parts(self.scalar)
            wp.launch(k.stiffness_corners, dim=self.n_elements, device=self.device, inputs=[*inputs, parts])
            self.incidence.gather(parts, out)
        else:
            out.zero_()
            wp.launch(k.stiffness_apply, dim=self.n_elements, device=self.device, inputs=[*inputs, out])

    def stiffness_diagonal(self, out: wp.array) -> None:
        """out = diag(C^T K_R C) on the independent nodes, K_R = sum_e s_e R_e K_e R_e^T (out overwritten; the
        hanging nodes' entries are their own diag(K_R), which no solve uses). Without hanging nodes diag(K_R)."""
        k = self.k
        if self.deterministic:
            parts = self.incidence.parts(self.scalar)
            wp.launch(k.diagonal_corners, dim=self.n_elements, device=self.device,
                      inputs=[self.material, self.scale, self.K_table, self.R, parts])
            self.incidence.gather(parts, out)
        else:
            out.zero_()
            wp.launch(k.stiffness_diagonal, dim=self.n_elements, device=self.device,
                      inputs=[self.hexes, self.material, self.scale, self.K_table, self.R, out])
        if self.n_hanging and self.n_diagonal_masters:
            # a master's diagonal also holds what its hanging nodes see: without it a master whose only stiff
            # neighbour is behind a hanging node had a diagonal up to 556x too small (the MNI152 octree at
            # contrast 1e6), and the Jacobi-scaled spectrum, lambda_max(D^-1 A), read 1283 instead of 14.8
            wp.launch(k.constrained_diagonal_add, dim=self.n_diagonal_masters, device=self.device,
                      inputs=[self.material, self.scale, self.K_table, self.R, *self._diag_terms, out])

    def block_jacobi_inverse(self, mask: wp.array, out: wp.array) -> None:
        """out (N,) mat33 = the inverse of each node's 3x3 block of P (c_mass M + c_stiff C^T K_R C) P + (I - P)
        (rotation invariant, unlike the point diagonal: the block of R K R^T is R times K's block times R^T)."""
        k = self.k
        if out.shape[0] != self.n_nodes or not wp.types.types_equal(out.dtype, k.mat33) or out.device != self.device:
            raise ValueError("block_jacobi_inverse: out must be (N,) mat33 of the data's precision and device")
        if self._block_columns is None:
            self._block_columns = [self.zeros() for _ in range(3)]
        parts = self.incidence.parts(self.scalar)
        for column, col in enumerate(self._block_columns):
            wp.launch(k.block_corners, dim=self.n_elements, device=self.device,
                      inputs=[self.material, self.scale, self.K_table, self.R, column, parts])
            self.incidence.gather(parts, col)
            if self.n_hanging and self.n_diagonal_masters:
                wp.launch(k.constrained_block_add, dim=self.n_diagonal_masters, device=self.device,
                          inputs=[self.material, self.scale, self.K_table, self.R, *self._diag_terms, column, col])
        wp.launch(k.block_jacobi_inverse, dim=self.n_nodes, device=self.device,
                  inputs=[*self._block_columns, self.mass, mask, k.scalar(self.c_mass), k.scalar(self.c_stiff), out])

    def jacobi_inverse(self, mask: wp.array, out: wp.array) -> None:
        """out = 1 / diag(c_mass M + c_stiff K_R) on the DoFs where mask > 0, 1 elsewhere."""
        k = self.k
        self.stiffness_diagonal(self._diag)
        wp.launch(k.jacobi_inverse, dim=self.n_nodes, device=self.device,
                  inputs=[self._diag, self.mass, mask, k.scalar(self.c_mass), k.scalar(self.c_stiff), out])


def constrained_diagonal_terms(hexes: np.ndarray, constraints: Constraints, n_nodes: int):
    """The terms diag(C^T K C) adds to diag(K) at the masters: for every element with a hanging corner, every
    corner pair (a, b) and every master m of both corners' constraint rows, the weight C_(hex[a], m) C_(hex[b], m)
    (a non-hanging node's row is itself with weight 1; the pairs a = b of a non-hanging corner are diag(K)'s own).

    Returns (masters (J,), term_ptr (J + 1,), term_element (T,), term_corners (T,) = 8 a + b, term_weight (T,)),
    int32 but the weights (float64), grouped by master in a fixed order (element, then corner pair)."""
    hexes = np.asarray(hexes, np.int64)
    C = constraints.matrix(n_nodes)
    hanging = np.zeros(n_nodes, bool)
    hanging[constraints.node] = True
    elements = np.flatnonzero(hanging[hexes].any(axis=1))
    empty = np.zeros(0, np.int32)
    if elements.size == 0:
        return empty, np.zeros(1, np.int32), empty, empty, np.zeros(0)
    nodes = hexes[elements].reshape(-1)  # (E_h * 8,) corner nodes
    counts = np.diff(C.indptr)[nodes]
    starts = C.indptr[nodes]
    entry = np.repeat(np.arange(nodes.size), counts)  # one per (corner, master of its row)
    pos = concatenated_ranges(starts, counts)
    e_of = elements[entry // 8]
    corner = entry % 8
    master = C.indices[pos].astype(np.int64)
    weight = C.data[pos]
    # pair entries of one (element, master): sort by that key, then every entry with every entry of its group
    key = e_of * n_nodes + master
    order = np.argsort(key, kind="stable")
    key, e_of, corner, master, weight = key[order], e_of[order], corner[order], master[order], weight[order]
    first = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    size = np.diff(np.r_[first, key.size])
    group_size = np.repeat(size, size)
    left = np.repeat(np.arange(key.size), group_size)
    group_first = np.repeat(first, size)
    right = np.repeat(group_first, group_size) + (np.arange(left.size) - np.repeat(np.cumsum(group_size) - group_size,
                                                                                     group_size))
    a, b = corner[left], corner[right]
    own = (a == b) & ~hanging[hexes[e_of[left], a]]
    keep = ~own
    left, right = left[keep], right[keep]
    m = master[left]
    by_master = np.argsort(m, kind="stable")
    left, right, m = left[by_master], right[by_master], m[by_master]
    masters, per = np.unique(m, return_counts=True)
    ptr = np.concatenate([[0], np.cumsum(per)])
    return (masters.astype(np.int32), ptr.astype(np.int32), e_of[left].astype(np.int32),
            (8 * corner[left] + corner[right]).astype(np.int32), weight[left] * weight[right])


class WarpedStiffnessOperator:
    """``apply(x, out)``: out = P (c_mass M + c_stiff K_R) P x + (I - P) x, P = diag(mask)."""

    def __init__(self, data: ElementData, mask: wp.array):
        same_type = wp.types.types_equal(mask.dtype, data.k.vec3)
        if mask.shape[0] != data.n_nodes or not same_type or mask.device != data.device:
            raise ValueError("WarpedStiffnessOperator: the mask must be (N,) vec3 of the data's precision and device")
        self.data = data
        self.mask = mask
        self.n = data.n_nodes
        self._scatter = data.zeros()
        self._expanded = data.zeros() if data.n_hanging else None

    def apply(self, x: wp.array, out: wp.array) -> None:
        d, k = self.data, self.data.k
        if d.n_hanging:
            wp.launch(k.masked_copy, dim=d.n_nodes, device=d.device, inputs=[x, self.mask, self._expanded])
            d.expand(self._expanded)
            d.stiffness_product(self._expanded, d.ones, d.R, self._scatter)
            d.gather(self._scatter)
        else:
            d.stiffness_product(x, self.mask, d.R, self._scatter)
        wp.launch(k.operator_finalize, dim=d.n_nodes, device=d.device,
                  inputs=[x, x, self._scatter, d.mass, self.mask, k.scalar(d.c_mass), k.scalar(d.c_stiff),
                          k.scalar(1.0), k.scalar(0.0), out])

    __call__ = apply


class MixedPrecisionOperator:
    """``apply(x, out)`` on float32 vectors: the operator of a float64 :class:`ElementData` with its
    rotations held in float32, the element products and their sums in float64, rounded to float32 once
    (simulate.kernels.elastic.mixed_kernels says why)."""

    def __init__(self, data: ElementData, mask: np.ndarray):
        if data.scalar != wp.float64:
            raise ValueError("MixedPrecisionOperator: the data must be float64")
        self.data = data
        self.n = data.n_nodes
        dev = data.device
        self.k32 = elastic_kernels(wp.float32)
        self.km = mixed_kernels()
        self.mask = wp.array(np.ascontiguousarray(mask, dtype=np.float32), dtype=wp.vec3f, device=dev)
        self.R = identity_rotations(data.n_elements, wp.mat33f, dev)
        self._scatter = data.zeros()  # float64
        self._diag64 = data.zeros()
        self._mask64 = data.vec3(mask)
        self._ones32 = wp.full(data.n_nodes, 1.0, dtype=wp.vec3f, device=dev)
        if data.n_hanging:
            self._expanded = wp.zeros(data.n_nodes, dtype=wp.vec3f, device=dev)
            self._c_weight = wp.array(data.c_weight.numpy().astype(np.float32), dtype=wp.float32, device=dev)

    def copy_rotations(self, R: wp.array) -> None:
        """Take the state's (float64) rotations."""
        rotations_to_single(R, self.R)

    def apply(self, x: wp.array, out: wp.array) -> None:
        d, km, dev = self.data, self.km, self.data.device
        if d.n_hanging:
            # the masked x onto the hanging nodes (weights 1/2, 1/4: exact in float32)
            wp.launch(self.k32.masked_copy, dim=d.n_nodes, device=dev, inputs=[x, self.mask, self._expanded])
            wp.launch(self.k32.constraint_expand, dim=d.n_hanging, device=dev,
                      inputs=[self._expanded, d.c_node, d.c_row_ptr, d.c_master, self._c_weight])
            d.stiffness_product(self._expanded, self._ones32, self.R, self._scatter, mixed=True)
            d.gather(self._scatter)
        else:
            d.stiffness_product(x, self.mask, self.R, self._scatter, mixed=True)
        wp.launch(km.finalize, dim=d.n_nodes, device=dev,
                  inputs=[x, self._scatter, d.mass, self.mask, wp.float64(d.c_mass), wp.float64(d.c_stiff), out])

    __call__ = apply

    def jacobi_inverse(self, out: wp.array) -> None:
        """out (float32) = the float64 operator's Jacobi inverse on this mask."""
        self.data.jacobi_inverse(self._mask64, self._diag64)
        scaled_to_single(self._diag64, 1.0, out)


class SinglePrecisionOperator:
    """``apply(x, out)`` on float32 vectors: the whole product in float32 (the landed kernel), its
    stiffness table rounded to float32; the float64 residual of the reliable updates corrects for both."""

    def __init__(self, data: ElementData, mask: np.ndarray):
        self.data = data
        self.single = ElementData(wp.float32, data.device, data.hexes, data.material, data.scale.numpy(),
                                  data.K_table.numpy(), data.mass.numpy(), data.constraints, data.c_mass,
                                  data.c_stiff, incidence=data.incidence, deterministic=data.deterministic,
                                  hanging=data.hanging)
        self.mask = self.single.vec3(mask)
        self._op = WarpedStiffnessOperator(self.single, self.mask)
        self.n = data.n_nodes

    def copy_rotations(self, R: wp.array) -> None:
        rotations_to_single(R, self.single.R)

    def apply(self, x: wp.array, out: wp.array) -> None:
        self._op.apply(x, out)

    __call__ = apply

    def jacobi_inverse(self, out: wp.array) -> None:
        self.single.jacobi_inverse(self.mask, out)
