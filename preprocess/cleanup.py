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


def _shifted(a: np.ndarray, offset) -> tuple[tuple[slice, ...], tuple[slice, ...]]:
    """Slices (here, there) with a[there] the face neighbour of a[here] at ``offset``."""
    here, there = [], []
    for o in offset:
        here.append(slice(0, -1) if o > 0 else slice(1, None) if o < 0 else slice(None))
        there.append(slice(1, None) if o > 0 else slice(0, -1) if o < 0 else slice(None))
    return tuple(here), tuple(there)


def neighbour_majority(labels: np.ndarray, pieces: np.ndarray, n_pieces: int, excluded: np.ndarray) -> np.ndarray:
    """For pieces 1..n of ``pieces`` (0 = not a piece): the label most of their outside faces touch.

    ``excluded[v]`` marks voxels whose label does not vote (the pieces' own voxels, and whatever the
    caller wants left out). Returns (n + 1,) int64 with -1 for a piece that touches no voter; ties go to
    the smaller label.
    """
    keys_piece, keys_label = [], []
    voter = ~excluded
    for off in FACE_OFFSETS:
        here, there = _shifted(labels, off)
        sel = (pieces[here] > 0) & voter[there]
        keys_piece.append(pieces[here][sel])
        keys_label.append(labels[there][sel])
    winner = np.full(n_pieces + 1, -1, dtype=np.int64)
    if not keys_piece or sum(k.size for k in keys_piece) == 0:
        return winner
    piece = np.concatenate(keys_piece).astype(np.int64)
    label = np.concatenate(keys_label).astype(np.int64)
    pairs, counts = np.unique(np.stack([piece, label]), axis=1, return_counts=True)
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


def _reassign(labels: np.ndarray, piece_mask: np.ndarray, connectivity: int = 6,
              exclude: np.ndarray | None = None) -> np.ndarray:
    """A copy of ``labels`` where each connected piece of ``piece_mask`` takes its neighbours' majority
    label; voxels in ``exclude`` do not vote, and a piece touching no voter keeps its label."""
    box = _bounding_slices(piece_mask, pad=1)
    if box is None:
        return labels
    sub_labels = labels[box]
    sub_mask = piece_mask[box]
    pieces, n = ndimage.label(sub_mask, structure(connectivity))
    excluded = sub_mask.copy() if exclude is None else (sub_mask | exclude[box])
    winner = neighbour_majority(sub_labels, pieces, n, excluded)
    target = winner[pieces]
    change = sub_mask & (target >= 0)
    out = labels.copy()
    out[box][change] = target[change]
    return out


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
        if n == 0:
            continue
        sizes = np.bincount(pieces.ravel(), minlength=n + 1)
        small = sizes < threshold
        small[0] = False
        if not small.any():
            continue
        island = np.zeros_like(mask)
        island[box] = small[pieces]
        out = _reassign(out, island, connectivity)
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
    sizes = np.bincount(pieces.ravel(), minlength=n + 1)
    hole = ~border
    hole[0] = False
    if max_voxels is not None:
        hole &= sizes <= max_voxels
    if not hole.any():
        return labels
    return _reassign(labels, hole[pieces], connectivity, exclude=void)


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
    return _reassign(labels, removed, 6, exclude=mask)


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
    values, counts = np.unique(labels, return_counts=True)
    return {int(v): int(c) for v, c in zip(values, counts, strict=True)}
