"""The scene's ``preprocess:`` list: typed operations applied to a Volume in the order given, each
leaving a provenance record (what it was asked, what it changed, how long it took).

    preprocess:
      - merge: {labels: [3, 4], into: 2}
      - drop: {labels: [7]}                      # to void
      - remove_islands: {min_voxels: 50}         # or {1: 50, 2: 200}; labels: [...]; connectivity: 6|18|26
      - fill_holes: {max_voxels: 1000}           # enclosed void; max_voxels optional
      - open: {radius: 1, labels: [1]}
      - close: {radius: 1}
      - crop: {margin: 2}
      - resample: {spacing: 2}                   # in the volume's unit (volume.unit, else the file's, else m);
                                                 # {spacing: 0.002, unit: m}; {spacing: isotropic}: the finest axis
      - keep: {largest: 1}                       # the N largest connected pieces; connectivity: 6|18|26
      - remove_unheld                            # or remove_unheld: {}

``keep`` keeps the ``largest`` N connected pieces of non-void voxels (the rest become void); its
connectivity defaults to 26, the mesh's: voxels sharing only a corner share a node, one piece.
``remove_unheld`` drops every connected piece (26-connectivity) that no ``boundary`` entry (fixed or
displacement) touches, judged on the voxel corner nodes in world coordinates exactly as the simulate
stage selects nodes (simulate.boundary.Selection: label, box, face within a quarter voxel of the solid's
extreme plane); the scene loader hands it the scene's boundary. With ``mesh.coarsen`` > 1 the mesh's
nodes differ from the voxel corners, so a selection at the edge of a piece may judge differently.
Neither makes a piece *fully* held: the simulate stage still refuses a static run with a piece that is
only partly held (pipeline.pieces).

A label that an operation removes entirely is named in a note; where the scene gives that label a material it
is an error naming ``preprocess[i]`` and the label (one check in :func:`apply_operations`, label sets before
and after, for every operation), unless the operation says ``allow_vanish: true`` or names the label itself
(merge's ``labels``, drop's).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from pipeline.errors import InputError
from preprocess import cleanup
from preprocess.volume import UNITS, Volume, format_bytes, max_voxels, memory_limit_bytes


@dataclass(frozen=True)
class Merge:
    labels: tuple[int, ...]
    into: int
    allow_vanish: bool = False  #: a label this removes entirely is noted, not an error


@dataclass(frozen=True)
class Drop:
    labels: tuple[int, ...]
    allow_vanish: bool = False


@dataclass(frozen=True)
class RemoveIslands:
    min_voxels: int | tuple[tuple[int, int], ...]  #: one threshold for every label, or (label, threshold) pairs
    labels: tuple[int, ...] | None = None  #: None: every non-void label
    connectivity: int = 6
    allow_vanish: bool = False


@dataclass(frozen=True)
class FillHoles:
    max_voxels: int | None = None
    connectivity: int = 6
    allow_vanish: bool = False


@dataclass(frozen=True)
class Open:
    radius: int
    labels: tuple[int, ...] | None = None
    allow_vanish: bool = False


@dataclass(frozen=True)
class Close:
    radius: int
    labels: tuple[int, ...] | None = None
    allow_vanish: bool = False


@dataclass(frozen=True)
class Crop:
    margin: int = 0
    allow_vanish: bool = False


@dataclass(frozen=True)
class Resample:
    spacing: float | None = None  #: None: isotropic at the finest input spacing
    #: the spacing's length unit (m, mm, um); None: the volume's own (volume.unit, else the file's, else m)
    unit: str | None = None
    allow_vanish: bool = False


@dataclass(frozen=True)
class Keep:
    largest: int  #: how many connected pieces of non-void voxels stay, the largest first
    connectivity: int = 26
    allow_vanish: bool = False


@dataclass(frozen=True)
class RemoveUnheld:
    #: the scene's boundary conditions (simulate.boundary.BoundaryConditions), set by the scene loader
    boundary: object = None
    allow_vanish: bool = False


Operation = Merge | Drop | RemoveIslands | FillHoles | Open | Close | Crop | Resample | Keep | RemoveUnheld
OPERATION_NAMES = {"merge": Merge, "drop": Drop, "remove_islands": RemoveIslands, "fill_holes": FillHoles,
                   "open": Open, "close": Close, "crop": Crop, "resample": Resample, "keep": Keep,
                   "remove_unheld": RemoveUnheld}
#: operations that take no parameters and may be written as a bare name (``- remove_unheld``)
BARE_OPERATIONS = ("remove_unheld",)
NAME_OF = {cls: name for name, cls in OPERATION_NAMES.items()}


def _material_labels(labels: np.ndarray, void_labels) -> list[int]:
    return [int(v) for v in np.unique(labels) if int(v) not in void_labels]


def apply_operation(volume: Volume, op: Operation, void_labels: frozenset[int], where: str, scene_path) -> Volume:
    """One operation. ``where`` (e.g. ``preprocess[2]``) names it in errors."""
    labels = volume.labels
    void = min(void_labels) if void_labels else 0
    if isinstance(op, Merge):
        return replace(volume, labels=cleanup.merge_labels(labels, op.labels, op.into))
    if isinstance(op, Drop):
        return replace(volume, labels=cleanup.drop_labels(labels, op.labels, void))
    if isinstance(op, RemoveIslands):
        chosen = op.labels if op.labels is not None else _material_labels(labels, void_labels)
        if isinstance(op.min_voxels, int):
            thresholds = {lab: op.min_voxels for lab in chosen}
        else:
            thresholds = dict(op.min_voxels)
        return replace(volume, labels=cleanup.remove_islands(labels, thresholds, op.connectivity))
    if isinstance(op, FillHoles):
        return replace(volume, labels=cleanup.fill_holes(labels, void_labels or {0}, op.max_voxels, op.connectivity))
    if isinstance(op, Open | Close):
        need, limit = cleanup.morphology_bytes(labels.shape, op.radius), memory_limit_bytes()
        if need > limit:  # before the ball is built: radius 300 once ended in a MemoryError
            raise InputError(scene_path, f"{where}.radius", f"radius {op.radius} (a ball of {2 * op.radius + 1}^3 "
                             f"voxels) on {'x'.join(map(str, labels.shape))} voxels would need about "
                             f"{format_bytes(need)}, over the memory limit of {format_bytes(limit)} (4 bytes x "
                             "HEXCUT_MAX_VOXELS); use a smaller radius, resample first or raise HEXCUT_MAX_VOXELS")
        out = labels
        for lab in op.labels if op.labels is not None else _material_labels(labels, void_labels):
            if isinstance(op, Open):
                out = cleanup.open_label(out, lab, op.radius)
            else:
                out = cleanup.close_label(out, lab, op.radius, void_labels or {0})
        return replace(volume, labels=out)
    if isinstance(op, Crop):
        box = cleanup.crop_box(labels, void_labels, op.margin)
        if box is None:
            raise InputError(scene_path, where, "every voxel is void: nothing to crop to")
        lo, hi = box
        return replace(volume, labels=np.ascontiguousarray(labels[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]),
                       origin=volume.index_to_world(lo))
    if isinstance(op, Resample):
        target, unit, _ = resample_spacing(volume, op)
        asked = f"{op.spacing:g} {unit} = {target:g} m" if unit not in (None, "m") else f"{target:g} m"
        # the new shape first, in Python numbers: a tiny spacing must not allocate its index arrays
        counts = [n * h / target for n, h in zip(labels.shape, volume.spacing, strict=True)]
        shape = tuple(max(1, int(round(c))) if math.isfinite(c) and c < 1e30 else 10**30 for c in counts)
        voxels = shape[0] * shape[1] * shape[2]
        if voxels > max_voxels():
            shown = "x".join(f"{n:.4g}" if n >= 10**12 else str(n) for n in shape)
            raise InputError(scene_path, where, f"resampling to {asked} gives {shown} = {voxels:.4g} voxels, "
                             f"over the limit of {max_voxels()} (HEXCUT_MAX_VOXELS): it would need "
                             f"{format_bytes(4 * voxels)} as int32 labels")
        idx = [cleanup.resample_indices(n, h, target) for n, h in zip(labels.shape, volume.spacing, strict=True)]
        new_spacing = np.full(3, target)
        # the first new voxel's centre, measured from the old first voxel's centre along each axis
        first = -0.5 * volume.spacing + 0.5 * new_spacing
        origin = volume.origin + volume.direction @ first
        return replace(volume, labels=np.ascontiguousarray(labels[np.ix_(*idx)]), spacing=new_spacing, origin=origin)
    if isinstance(op, Keep):
        return replace(volume, labels=cleanup.keep_largest(labels, void_labels or {0}, op.largest, op.connectivity))
    if isinstance(op, RemoveUnheld):
        return replace(volume, labels=_remove_unheld(volume, op, void_labels or frozenset({0}), where, scene_path))
    raise TypeError(f"unknown operation {op!r}")


def volume_unit(volume: Volume) -> tuple[str, str]:
    """The length unit the volume was given in (volume.unit, else the file's, else m) and where it came from,
    as its provenance says (preprocess.volume.read_volume, pipeline.api.load_volume)."""
    return volume.provenance.get("unit") or "m", volume.provenance.get("unit_source") or "none: metres"


def resample_spacing(volume: Volume, op: Resample) -> tuple[float, str | None, str]:
    """(target spacing [m], the unit its number is in, where that unit came from) for a resample:
    ``spacing`` is in ``op.unit`` when given, else in the volume's unit; isotropic takes the finest axis."""
    if op.spacing is None:
        return float(volume.spacing.min()), None, "isotropic: the finest axis"
    if op.unit is not None:
        return float(op.spacing) * UNITS[op.unit], op.unit, "the operation's unit"
    unit, source = volume_unit(volume)
    said = "metres: the volume declares no unit" if source == "none: metres" else f"the volume's unit ({source})"
    return float(op.spacing) * UNITS[unit], unit, said


def _remove_unheld(volume: Volume, op: RemoveUnheld, void_labels, where: str, scene_path) -> np.ndarray:
    """The labels without the 26-connected pieces that no fixed/displacement selection touches."""
    from simulate.pieces import find_pieces
    from simulate.voxel_mesh import voxel_hex_mesh

    constraints = op.boundary.constraints if op.boundary is not None else ()
    if not constraints:
        raise InputError(scene_path, where, "no boundary.fixed or boundary.displacement entry: every piece would "
                         "be removed")
    labels = volume.labels
    present = _material_labels(labels, void_labels)
    if not present:
        return labels
    # the mesh of the voxels as they are: its nodes are the voxel corners in world coordinates
    mesh = voxel_hex_mesh(labels, volume.spacing, volume.origin, volume.direction, dict.fromkeys(present, 0),
                          frozenset(void_labels))
    pieces = find_pieces(mesh)
    touched = np.zeros(pieces.count, dtype=bool)
    for c in constraints:
        nodes = np.flatnonzero(c.selection.node_mask(mesh))
        touched[pieces.node_piece[nodes][pieces.node_piece[nodes] >= 0]] = True
    if not touched.any():
        raise InputError(scene_path, where, "no boundary entry touches any voxel: every piece would be removed "
                         "(check the selections' boxes and faces against the volume)")
    drop = ~touched[pieces.element_piece]
    if not drop.any():
        return labels
    solid = ~np.isin(labels, list(void_labels))
    cells = np.argwhere(solid)[drop]  # voxel_hex_mesh numbers its elements in this (C) order
    out = labels.copy()
    out[cells[:, 0], cells[:, 1], cells[:, 2]] = min(void_labels)
    return out


#: what to change so an operation keeps a label, for the error when it removes one that has a material
_VANISH_HINTS = {Resample: "use a finer spacing", Open: "use a smaller radius", Close: "use a smaller radius",
                 RemoveIslands: "lower min_voxels for it", Keep: "keep more pieces",
                 RemoveUnheld: "hold its piece with a boundary entry"}


def _asked_to_remove(op) -> set[int]:
    """Labels an operation removes by name (merge's sources, drop's labels): their vanishing is what was asked."""
    if isinstance(op, Merge):
        return set(op.labels) - {op.into}
    if isinstance(op, Drop):
        return set(op.labels)
    return set()


def apply_operations(volume: Volume, ops, void_labels: frozenset[int], scene_path, log=print, materials=None,
                     where: str | None = None):
    """Apply ``ops`` in order; returns the new Volume and one provenance record per operation.

    A non-void label that an operation removes entirely is named in a note; where ``materials`` (label ->
    material name) maps it, it is an InputError naming ``preprocess[i]`` and the label, unless the operation
    says ``allow_vanish`` or removes that label by name (merge, drop). ``where`` names operations that are not
    the scene's ``preprocess`` list in messages (``unknown_labels: void``)."""
    names = where
    records = []
    materials = dict(materials or {})
    for i, op in enumerate(ops):
        name = NAME_OF[type(op)]
        where = names or f"preprocess[{i}].{name}"
        before = volume
        t0 = time.perf_counter()
        volume = apply_operation(volume, op, void_labels, where, scene_path)
        seconds = time.perf_counter() - t0
        counts_before, counts_after = cleanup.label_counts(before.labels), cleanup.label_counts(volume.labels)
        record = {"operation": name, "parameters": _parameters(op), "seconds": round(seconds, 4),
                  "shape_before": list(before.labels.shape), "shape_after": list(volume.labels.shape),
                  "label_counts_before": counts_before, "label_counts_after": counts_after}
        if before.labels.shape == volume.labels.shape and np.array_equal(before.origin, volume.origin):
            moves = cleanup.transitions(before.labels, volume.labels)
            record["voxels_changed"] = int(sum(moves.values()))
            record["changes"] = moves
            changed = sum(moves.values())
        else:
            record["spacing_after"] = volume.spacing.tolist()
            record["origin_after"] = volume.origin.tolist()
            changed = None
        record["per_label"] = {str(k): counts_after.get(k, 0) - counts_before.get(k, 0)
                               for k in sorted(set(counts_before) | set(counts_after))
                               if counts_after.get(k, 0) != counts_before.get(k, 0)}
        what = f"{changed} voxels changed" if changed is not None else \
            f"{tuple(before.labels.shape)} -> {tuple(volume.labels.shape)}"
        if isinstance(op, Resample):
            target, unit, source = resample_spacing(before, op)
            record.update(unit=unit, unit_from=source, spacing_m=target)
            what += f", spacing {op.spacing:g} {unit} = {target:g} m ({source})" if unit is not None else \
                f", spacing {target:g} m ({source})"
        vanished = sorted(k for k, n in counts_before.items() if n > 0 and k not in void_labels
                          and counts_after.get(k, 0) == 0)
        record["labels_vanished"] = vanished
        records.append(record)
        log(f"preprocess: {name}: {what} ({seconds:.2f} s)")
        asked = _asked_to_remove(op)
        for k in vanished:
            n = f"{counts_before[k]} voxel{'s' if counts_before[k] != 1 else ''}"
            if k in materials and k not in asked and not op.allow_vanish:
                hint = _VANISH_HINTS.get(type(op), "change the operation")
                raise InputError(scene_path, where, f"removes label {k} ({materials[k]}) entirely ({n} "
                                 f"before it), but the scene gives it a material: {hint}, or set allow_vanish: true "
                                 "on this operation to accept that")
            why = "as asked" if k in asked else "allow_vanish: true" if k in materials else "it has no material"
            log(f"preprocess: note: {where} removed label {k} entirely ({n} before it; {why})")
    return volume, records


def _parameters(op) -> dict:
    from dataclasses import asdict

    if isinstance(op, RemoveUnheld):  # the boundary it was judged against, as the scene names it
        held = op.boundary.constraints if op.boundary is not None else ()
        out = {"held_by": [f"{c.source}: {c.selection.describe()}" for c in held]}
    else:
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(op).items()}
    out.pop("allow_vanish", None)
    if op.allow_vanish:
        out["allow_vanish"] = True
    return out
