"""Uniform voxel hex mesh: one trilinear hexahedron per block of k^3 voxels (NumPy).

World placement follows the image convention of NIfTI/ITK/VTK: ``origin`` is the centre of voxel
(0, 0, 0), so voxel (i, j, k) spans index coordinates [i - 1/2, i + 1/2]; a node at lattice point n
(in voxel units) sits at ``origin + direction @ (spacing * (n - 1/2))``. Results therefore overlay the
source image exactly in ParaView or Slicer.
"""

from __future__ import annotations

import numpy as np

from simulate import hex8
from simulate.model import HexMesh

#: Lattice offsets of the 8 hex corners in VTK order (unit cube).
_CORNER_OFFSETS = ((hex8.HEX_CORNERS + 1.0) / 2.0).astype(np.int64)


def block_majority_labels(labels: np.ndarray, k: int, void_label: int) -> np.ndarray:
    """Most frequent label of each k^3 block (ties: the lower label value). Pads with ``void_label``."""
    if k == 1:
        return labels
    shape = np.array(labels.shape)
    padded_shape = -(-shape // k) * k
    padded = np.full(tuple(padded_shape), void_label, dtype=labels.dtype)
    padded[: shape[0], : shape[1], : shape[2]] = labels
    nb = padded_shape // k
    blocks = padded.reshape(nb[0], k, nb[1], k, nb[2], k).transpose(0, 2, 4, 1, 3, 5).reshape(*nb, k**3)
    values = np.unique(blocks)
    counts = np.stack([(blocks == v).sum(axis=-1) for v in values], axis=-1)
    return values[np.argmax(counts, axis=-1)].astype(labels.dtype)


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
