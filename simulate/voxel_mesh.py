"""Uniform voxel hex mesh: one trilinear hexahedron per block of k^3 voxels (NumPy).

World placement follows the image convention of NIfTI/ITK/VTK: ``origin`` is the centre of voxel
(0, 0, 0), so voxel (i, j, k) spans index coordinates [i - 1/2, i + 1/2]; a node at lattice point n
(in voxel units) sits at ``origin + direction @ (spacing * (n - 1/2))``. Results therefore overlay the
source image exactly in ParaView or Slicer.
"""

from __future__ import annotations

import numpy as np

from simulate import hex8
from simulate.index_ranges import distinct, union
from simulate.model import HexMesh

#: Lattice offsets of the 8 hex corners in VTK order (unit cube).
_CORNER_OFFSETS = ((hex8.HEX_CORNERS + 1.0) / 2.0).astype(np.int64)


def block_majority_labels(labels: np.ndarray, k: int, void_label: int) -> np.ndarray:
    """Most frequent label of each k^3 block (ties: the lower label value). A block that the volume's end
    cuts short counts its missing voxels as ``void_label``, as if the volume were padded with it; no padded
    copy is made, so memory stays within the volume's size and the blocks' whatever ``k`` is."""
    if k == 1:
        return labels
    shape = labels.shape
    starts = [np.arange(0, n, k) for n in shape]
    if k**3 > 2 * labels.size:  # every block is mostly beyond the volume's end: void (and no int64 overflow)
        return np.full(tuple(len(s) for s in starts), void_label, dtype=labels.dtype)
    sizes = [np.minimum(k, n - s) for n, s in zip(shape, starts, strict=True)]
    missing = k**3 - sizes[0][:, None, None] * sizes[1][None, :, None] * sizes[2][None, None, :]
    values = distinct(labels).astype(np.int64)
    if missing.any():
        values = union(values, [int(void_label)])
    acc = np.int32 if k**3 < 2**31 else np.int64  # a block's voxel count
    best = np.zeros(missing.shape, dtype=np.int64)  # index into values
    best_count = np.full(missing.shape, -1, dtype=np.int64)
    for i, v in enumerate(values):  # ascending: a tie keeps the lower value
        count = labels == v
        for axis in (2, 1, 0):  # the contiguous axis first
            count = np.add.reduceat(count, starts[axis], axis=axis, dtype=acc)
        if v == void_label:
            count = count + missing
        better = count > best_count
        best[better] = i
        best_count[better] = count[better]
    return values[best].astype(labels.dtype)


def voxel_hex_mesh(
    labels: np.ndarray,
    spacing: np.ndarray,
    origin: np.ndarray,
    direction: np.ndarray,
    label_to_material: dict[int, int],
    void_labels: frozenset[int] = frozenset({0}),
    coarsen: int = 1,
) -> HexMesh:
    """Mesh every non-void (block of) voxel(s) as one hexahedron; shared nodes are merged.

    labels: (nx, ny, nz) integer label volume; spacing (3,), origin (3,), direction (3, 3) columns = axes.
    label_to_material: label value -> material index; every non-void label present must be a key.
    """
    spacing = np.asarray(spacing, dtype=np.float64)
    direction = np.asarray(direction, dtype=np.float64)
    origin = np.asarray(origin, dtype=np.float64)
    void_fill = min(void_labels) if void_labels else int(labels.min()) - 1
    block = block_majority_labels(labels, coarsen, void_fill)
    solid = ~np.isin(block, np.fromiter(void_labels, dtype=np.int64, count=len(void_labels)))
    cells = np.argwhere(solid).astype(np.int64)  # (E, 3) block indices, C order
    if cells.shape[0] == 0:
        raise ValueError("no solid voxels: every voxel is void")
    elem_label = block[solid].astype(np.int32)

    corner_lattice = cells[:, None, :] + _CORNER_OFFSETS[None, :, :]  # (E, 8, 3) in block units
    dims = np.array(block.shape, dtype=np.int64) + 1
    flat = (corner_lattice[..., 0] * dims[1] + corner_lattice[..., 1]) * dims[2] + corner_lattice[..., 2]
    used, inverse = np.unique(flat.reshape(-1), return_inverse=True)
    hexes = inverse.reshape(-1, 8).astype(np.int32)
    node_lattice = np.stack(np.unravel_index(used, tuple(dims)), axis=-1).astype(np.int64)

    step = spacing * coarsen
    index_coords = node_lattice * coarsen - 0.5  # voxel-index coordinates of the nodes
    nodes = origin + (index_coords * spacing) @ direction.T
    reference_hex = (_CORNER_OFFSETS * step) @ direction.T
    if np.linalg.det(direction) < 0.0:
        # A left-handed index-to-world map turns the VTK order inside out; mirror it back.
        hexes = hexes[:, hex8.MIRROR_XI]
        reference_hex = reference_hex[hex8.MIRROR_XI]
    reference_hex = reference_hex - reference_hex[0]

    material = _map_labels(elem_label, label_to_material)
    return HexMesh(
        nodes=nodes,
        hexes=hexes,
        material=material,
        label=elem_label,
        level=np.zeros(len(hexes), dtype=np.int8),
        node_grid_index=(node_lattice * coarsen).astype(np.int32),
        reference_hex=reference_hex,
    )


def _map_labels(elem_label: np.ndarray, label_to_material: dict[int, int]) -> np.ndarray:
    keys = np.array(sorted(label_to_material), dtype=np.int64)
    vals = np.array([label_to_material[k] for k in keys], dtype=np.int32)
    pos = np.searchsorted(keys, elem_label)
    pos = np.clip(pos, 0, len(keys) - 1)
    missing = keys[pos] != elem_label
    if np.any(missing):
        raise KeyError(int(elem_label[np.argmax(missing)]))
    return vals[pos]
