"""Clean-up of label maps: pure functions ``labels -> labels`` (plus crop and resample, which also move
the grid). Connected components are taken over faces (6-connectivity) unless a call says otherwise,
because hexahedra joined only along an edge or at a corner form a hinge, not a solid.

Voxels an operation takes away from a label go to the label that holds most of the faces around them
(their connected piece votes as one), never to an arbitrary default, so a speck of tumour inside liver
becomes liver and a speck floating in air becomes air.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

FACE_OFFSETS = ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))


def structure(connectivity: int) -> np.ndarray:
    """scipy.ndimage structuring element for 6-, 18- or 26-connectivity."""
    rank = {6: 1, 18: 2, 26: 3}[connectivity]
    return ndimage.generate_binary_structure(3, rank)


def ball(radius: int) -> np.ndarray:
    r = int(radius)
    x = np.arange(-r, r + 1)
    return (x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2) <= r * r


def neighbour_majority(labels: np.ndarray, coords: np.ndarray, piece: np.ndarray, n_pieces: int,
                       excluded_labels) -> np.ndarray:
    """For pieces 1..n given as voxels ``coords`` (K, 3) with ids ``piece`` (K,): the label most of
    their outside faces touch, counting only neighbours whose label is not in ``excluded_labels``
    (the pieces' own label, or void). Returns (n + 1,) int64, -1 for a piece touching no voter; ties go
    to the smaller label. Work is O(K): pieces are small against the volume."""
    excluded = np.fromiter(excluded_labels, dtype=np.int64)
    shape = np.array(labels.shape)
    keys_piece, keys_label = [], []
    for off in FACE_OFFSETS:
        nb = coords + np.array(off)
        inside = np.all((nb >= 0) & (nb < shape), axis=1)
        lab = labels[nb[inside, 0], nb[inside, 1], nb[inside, 2]]
        vote = ~np.isin(lab, excluded)
        keys_piece.append(piece[inside][vote])
        keys_label.append(lab[vote])
    winner = np.full(n_pieces + 1, -1, dtype=np.int64)
    piece_ids = np.concatenate(keys_piece).astype(np.int64)
    if piece_ids.size == 0:
        return winner
    label = np.concatenate(keys_label).astype(np.int64)
    pairs, counts = np.unique(np.stack([piece_ids, label]), axis=1, return_counts=True)
    # sort by piece, then count descending, then label ascending; the first row of each piece wins
    order = np.lexsort((pairs[1], -counts, pairs[0]))
    p_sorted = pairs[0][order]
    first = np.ones(p_sorted.size, dtype=bool)
    first[1:] = p_sorted[1:] != p_sorted[:-1]
    winner[p_sorted[first]] = pairs[1][order][first]
    return winner


def _bounding_slices(mask: np.ndarray, pad: int = 0) -> tuple[slice, ...] | None:
    """The smallest box holding every True voxel, grown by ``pad`` (clamped), or None if none is."""
    out = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(np.any(mask, axis=other))
        if hit.size == 0:
            return None
        out.append(slice(max(0, hit[0] - pad), min(mask.shape[axis], hit[-1] + 1 + pad)))
    return tuple(out)


def _reassign(labels: np.ndarray, pieces: np.ndarray, chosen: np.ndarray, offset, excluded_labels) -> np.ndarray:
    """A copy of ``labels`` where each chosen piece (``pieces`` a component map of a box starting at
    ``offset``, ``chosen[id]`` True for the pieces to move) takes its neighbours' majority label."""
    in_piece = chosen[pieces]
    local = np.argwhere(in_piece)
    if local.size == 0:
        return labels
    piece = pieces[in_piece]  # same (C) order as argwhere
    coords = local + np.asarray(offset)
    winner = neighbour_majority(labels, coords, piece, len(chosen) - 1, excluded_labels)
    target = winner[piece]
    move = target >= 0
    out = labels.copy()
    out[coords[move, 0], coords[move, 1], coords[move, 2]] = target[move]
    return out


def _box_offset(box) -> tuple[int, int, int]:
    return tuple(s.start for s in box)


# ------------------------------------------------------------------------------------ operations
def merge_labels(labels: np.ndarray, sources, into: int) -> np.ndarray:
    out = labels.copy()
    out[np.isin(labels, list(sources))] = into
    return out


def drop_labels(labels: np.ndarray, dropped, void: int) -> np.ndarray:
    return merge_labels(labels, dropped, void)


def remove_islands(labels: np.ndarray, min_voxels: dict[int, int], connectivity: int = 6) -> np.ndarray:
    """Every connected piece of label L smaller than ``min_voxels[L]`` voxels joins its neighbours."""
    out = labels
    for label, threshold in sorted(min_voxels.items()):
        mask = out == label
        box = _bounding_slices(mask)
        if box is None or threshold <= 1:
            continue
        pieces, n = ndimage.label(mask[box], structure(connectivity))
        sizes = np.bincount(pieces.ravel(), minlength=n + 1)
        small = sizes < threshold
        small[0] = False
        if small.any():
            out = _reassign(out, pieces, small, _box_offset(box), {label})
    return out


def fill_holes(labels: np.ndarray, void_labels, max_voxels: int | None = None, connectivity: int = 6) -> np.ndarray:
    """Void pieces not reaching the volume's border (of at most ``max_voxels``) take the label around them."""
    void = np.isin(labels, list(void_labels))
    pieces, n = ndimage.label(void, structure(connectivity))
    if n == 0:
        return labels
    border = np.zeros(n + 1, dtype=bool)
    for axis in range(3):
        for end in (0, -1):
            border[np.take(pieces, end, axis=axis).ravel()] = True
    hole = ~border
    hole[0] = False
    if max_voxels is not None:
        hole &= np.bincount(pieces.ravel(), minlength=n + 1) <= max_voxels
    if not hole.any():
        return labels
    return _reassign(labels, pieces, hole, (0, 0, 0), void_labels)


def morphology_bytes(shape, radius: int) -> int:
    """The memory (an upper bound, bytes) that ``radius`` adds to an opening or closing of a mask of ``shape``,
    beyond the one-byte masks of the volume's own size (the voxel limit bounds those), as if the mask's box
    were the whole volume. scipy.ndimage's binary erosion and dilation keep an offset table of 8 bytes x the
    ball's voxels x one entry per border position (min(size, 2r + 1) along each axis): 310 MiB at radius 10,
    3.2 GiB at radius 15 (measured), whatever the volume. Plus the ball and its int64 temporaries, and the
    padding of the box by r on each side, three bool copies of it."""
    r = int(radius)
    w = 2 * r + 1
    ball_voxels = min(w**3, int(4.19 * (r + 0.5) ** 3) + 1)  # lattice points in the ball, from above
    sub = [int(n) + 2 * r for n in shape]
    positions = 1
    for n in sub:
        positions *= min(n, w)
    volume = int(shape[0]) * int(shape[1]) * int(shape[2])
    return 8 * ball_voxels * positions + 9 * w**3 + 3 * (sub[0] * sub[1] * sub[2] - volume)


def _padded_morphology(mask: np.ndarray, op, radius: int) -> np.ndarray:
    # the volume's border is no edge of the object: pad by replication so it neither erodes nor grows
    r = int(radius)
    box = _bounding_slices(mask, pad=2 * r + 1)
    if box is None:
        return mask
    sub = np.pad(mask[box], r, mode="edge")
    res = op(sub, structure=ball(r))[r:-r, r:-r, r:-r]
    out = np.zeros_like(mask)
    out[box] = res
    return out


def open_label(labels: np.ndarray, label: int, radius: int) -> np.ndarray:
    """Morphological opening of one label: spurs and bridges thinner than the ball go to their neighbours."""
    mask = labels == label
    opened = _padded_morphology(mask, ndimage.binary_opening, radius)
    removed = mask & ~opened
    box = _bounding_slices(removed)
    if box is None:
        return labels
    pieces, n = ndimage.label(removed[box], structure(6))
    chosen = np.ones(n + 1, dtype=bool)
    chosen[0] = False
    return _reassign(labels, pieces, chosen, _box_offset(box), {label})


def close_label(labels: np.ndarray, label: int, radius: int, void_labels) -> np.ndarray:
    """Morphological closing of one label; it claims void voxels only, never another tissue."""
    mask = labels == label
    closed = _padded_morphology(mask, ndimage.binary_closing, radius)
    added = closed & ~mask & np.isin(labels, list(void_labels))
    out = labels.copy()
    out[added] = label
    return out


def crop_box(labels: np.ndarray, void_labels, margin: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Index range [lo, hi) of the non-void voxels grown by ``margin`` (clamped to the volume), or None."""
    box = _bounding_slices(~np.isin(labels, list(void_labels)), pad=margin)
    if box is None:
        return None
    return np.array([s.start for s in box]), np.array([s.stop for s in box])


def resample_indices(n: int, spacing: float, new_spacing: float) -> np.ndarray:
    """Nearest-neighbour source index for each new voxel along one axis.

    The new grid covers the same extent [-h/2, (n - 1/2) h] from its first voxel's face; new voxel j's
    centre lies at (j + 1/2) h' from that face, inside old voxel floor((j + 1/2) h' / h).
    """
    count = max(1, int(round(n * spacing / new_spacing)))
    centre = (np.arange(count) + 0.5) * new_spacing
    return np.clip(np.floor(centre / spacing + 1e-9).astype(np.int64), 0, n - 1)


def transitions(before: np.ndarray, after: np.ndarray) -> dict[str, int]:
    """Voxels that changed label, as {"from->to": count} (same shape only)."""
    changed = before != after
    if not changed.any():
        return {}
    pairs, counts = np.unique(np.stack([before[changed], after[changed]]), axis=1, return_counts=True)
    return {f"{a}->{b}": int(c) for a, b, c in zip(pairs[0], pairs[1], counts, strict=True)}


def label_counts(labels: np.ndarray) -> dict[int, int]:
    lo, hi = int(labels.min()), int(labels.max())
    if hi - lo < 1 << 20:  # the usual case: a histogram, not a sort of every voxel
        counts = np.bincount((labels.ravel() - lo).astype(np.intp, copy=False), minlength=hi - lo + 1)
        return {lo + int(v): int(counts[v]) for v in np.flatnonzero(counts)}
    values, counts = np.unique(labels, return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True)}


def solid_pieces(labels: np.ndarray, void_labels, connectivity: int = 26) -> tuple[np.ndarray, np.ndarray]:
    """Connected pieces of the non-void voxels: (component map, 0 for void, 1..n; (n + 1,) voxel counts)."""
    solid = ~np.isin(labels, list(void_labels))
    pieces, n = ndimage.label(solid, structure(connectivity))
    sizes = np.bincount(pieces.ravel(), minlength=n + 1)
    sizes[0] = 0
    return pieces, sizes


def keep_largest(labels: np.ndarray, void_labels, count: int, connectivity: int = 26) -> np.ndarray:
    """Only the ``count`` largest connected pieces of non-void voxels stay; the others become void
    (ties: the piece met first in C order stays). 26-connectivity by default: the mesh's, where
    hexahedra sharing a corner node are one piece."""
    pieces, sizes = solid_pieces(labels, void_labels, connectivity)
    n = sizes.size - 1
    if n <= count:
        return labels
    order = np.lexsort((np.arange(1, n + 1), -sizes[1:])) + 1  # largest first
    keep = np.zeros(n + 1, dtype=bool)
    keep[order[:count]] = True
    void = min(void_labels) if void_labels else 0
    return np.where(keep[pieces] | (pieces == 0), labels, void).astype(labels.dtype)
