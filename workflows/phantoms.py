"""Synthetic labelled phantoms from the paper's experiments, as code.

Each returns an (nx, ny, nz) int32 label array; 0 is void. The scene gives spacing and materials.

* ``bar``: the heterogeneous bar of Figure 4, labels 1, 2, 3 along x in the ratio 6:1:3.
* ``beams``: two coupled beams of Figure 10, label 1 for the first half along x, label 2 for the rest.
* ``steak``: Figure 11's steak: an elliptic slab of muscle (2) with a fat rim (3) and a T-shaped bone (1).
* ``block``: one material everywhere (cantilevers, patch tests).
"""

from __future__ import annotations

import numpy as np

BAR_RATIO = (6, 1, 3)


def bar(size=(40, 4, 4)) -> np.ndarray:
    nx, ny, nz = size
    cuts = np.cumsum(BAR_RATIO) / sum(BAR_RATIO) * nx
    x = np.arange(nx) + 0.5
    along = np.where(x < cuts[0], 1, np.where(x < cuts[1], 2, 3)).astype(np.int32)
    return np.broadcast_to(along[:, None, None], (nx, ny, nz)).copy()


def beams(size=(32, 4, 4)) -> np.ndarray:
    nx, ny, nz = size
    labels = np.ones((nx, ny, nz), dtype=np.int32)
    labels[nx // 2 :] = 2
    return labels


def block(size=(10, 2, 2)) -> np.ndarray:
    return np.ones(tuple(size), dtype=np.int32)


def steak(size=(40, 28, 8)) -> np.ndarray:
    nx, ny, nz = size
    x = (np.arange(nx) + 0.5) / nx * 2.0 - 1.0
    y = (np.arange(ny) + 0.5) / ny * 2.0 - 1.0
    X, Y = np.meshgrid(x, y, indexing="ij")
    r = np.sqrt(X**2 + Y**2)
    outline = r <= 1.0
    fat = outline & (r > 0.8)
    # T-bone: a stem along y and a bar along x near the top
    bone = ((np.abs(X + 0.15) < 0.08) & (Y > -0.6) & (Y < 0.45)) | ((np.abs(Y - 0.45) < 0.08) & (np.abs(X) < 0.6))
    bone &= r <= 0.8
    slab = np.zeros((nx, ny), dtype=np.int32)
    slab[outline] = 2
    slab[fat] = 3
    slab[bone] = 1
    return np.broadcast_to(slab[:, :, None], (nx, ny, nz)).copy()


PHANTOMS = {"bar": bar, "beams": beams, "block": block, "steak": steak}


def default_size(name: str) -> tuple[int, int, int]:
    return tuple(PHANTOMS[name].__defaults__[0])


def phantom_bytes(name: str, size) -> int:
    """Peak bytes building phantom ``name`` of ``size`` voxels takes (Python ints: no overflow), so a scene's
    ``size`` is checked against the memory limit before anything is allocated: the int32 labels, and for the
    steak its (nx, ny) float64 outline grids (x, y, radius and their masks: about 40 bytes a column)."""
    nx, ny, nz = (int(n) for n in size)
    need = 4 * nx * ny * nz
    if name == "steak":
        need += 40 * nx * ny
    return need
