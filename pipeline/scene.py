"""Scene files: YAML (safe loader) into typed frozen dataclasses, validated at load time.

Every problem raises :class:`pipeline.errors.InputError` naming the scene file and the key path,
e.g. ``steak.yaml: solver.dt: must be > 0, got -0.01``. A complete example with every key is
``workflows/scenes/reference.yaml``.
"""

from __future__ import annotations

import importlib.util

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any


from pipeline.errors import InputError
from pipeline.yaml_input import QUOTE_LIMIT, load_yaml, short_repr, short_text
from simulate.boundary import (
    FACES,
    BoundaryConditions,
    Constraint,
    Gravity,
    LoadCurve,
    PointLoad,
    Selection,
    Traction,
)
from preprocess import operations as ops
from preprocess.volume import Segment, check_regular_file, segments_in
from simulate.model import Material
from simulate.refinement import MAX_BELOW_VOXEL
from simulate.settings import (ANALYSES, COUPLINGS, DEFLATION, DEVICES, FAILURE_POLICIES, MULTIGRID_COARSE,
                               MULTIGRID_SMOOTHING, PRECISIONS, PRECONDITIONERS, SolverSettings)

#: element formulations (simulate.hex8.element_stiffness)
ELEMENTS = ("hex8", "hex8-bbar")

OUTPUT_FIELDS = ("displacement", "velocity", "stress", "von_mises", "material_id")
#: output.format: the mesh series as per-step VTU files and a PVD, or one VTKHDF file (postprocess.vtkhdf)
OUTPUT_FORMATS = ("vtu", "vtkhdf")

#: Default PCG tolerance by precision (relative residual, judged in float64 either way). float32 runs its
#: iterations in float32 inside a float64 defect correction, so its answer is float64's to the tolerance:
#: on the bench_step scene at n = 12, 1e-6 gives 5.2e-8 (float64: 5.8e-8) for 1.2x the iterations of 1e-4
#: (3.2e-5); the landed float32 solver stopped at 1.4e-5 whatever the tolerance (benchmarks/RESULTS.md).
DEFAULT_TOLERANCE = {"float32": 1e-6, "float64": 1e-8}


@dataclass(frozen=True)
class VolumeSpec:
    path: Path | None = None  #: label file (relative paths are relative to the scene file)
    phantom: str | None = None  #: or a built-in phantom name (workflows.phantoms)
    size: tuple[int, int, int] | None = None  #: phantom voxel counts
    spacing: tuple[float, float, float] | None = None
    origin: tuple[float, float, float] | None = None
    direction: tuple[tuple[float, ...], ...] | None = None
    #: length unit of the file (and of spacing/origin here): m, mm or um; default the file's, else m
    unit: str | None = None


@dataclass(frozen=True)
class MeshSpec:
    coarsen: int = 1  #: one hexahedron per coarsen^3 voxels
    max_level: int = 0  #: octree: leaves of up to 2^max_level voxels a side (0: uniform grid)
    min_subdomain_voxels: int = 1  #: smaller connected pieces of one material are merged or dropped
    small_subdomains: str = "merge"  #: "merge" into the neighbour holding most faces, or "drop"
    refine: tuple = ()  #: boxes ((lo, hi), ...) [m] kept at the finest level
    element: str = "hex8"  #: ELEMENTS: "hex8" (full integration) or "hex8-bbar" (locking-free, nu near 0.5)
    #: where an octree is refined for the blades: "ahead" (the mesh stage keeps their scripted paths at level 0)
    #: or "on_contact" (the run refines the coarse elements a sweep crosses, in the body as it is deformed)
    blade_refinement: str = "ahead"


BLADE_REFINEMENTS = ("ahead", "on_contact")


@dataclass(frozen=True)
class CuttingSpec:
    #: cut on a lattice this many levels below the voxel (0: voxel faces; k: faces 2**-k a voxel, made where
    #: the blades pass: their scripted paths by the mesh stage (blade_refinement: ahead), the rest on contact)
    refine_below_voxel: int = 0


@dataclass(frozen=True)
class OutputSpec:
    every: int = 1  #: write fields every N steps (and the last step)
    checkpoint_every: int | None = None  #: also checkpoint every N steps between outputs (None: at outputs)
    fields: tuple[str, ...] = OUTPUT_FIELDS
    png: bool = True
    vtu: bool = True  #: write the mesh series at all (in ``format``)
    format: str = "vtu"  #: OUTPUT_FORMATS: per-step VTU + PVD, or one transient VTKHDF file


@dataclass(frozen=True)
class InitialSpec:
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Scene:
    name: str
    path: Path
    text: str  #: the file's text, stored with results for provenance
    raw: dict  #: parsed YAML (for stage digests)
    volume: VolumeSpec
    materials: tuple[Material, ...]
    void_labels: frozenset[int]
    unknown_labels: str  #: "error": a label with no material stops the run; "void": it becomes void
    preprocess: tuple[ops.Operation, ...]
    segments: tuple[Segment, ...]  #: named segments of the volume file (Slicer .seg.nrrd)
    label_table: Path | None  #: the materials file, when materials come from one
    mesh: MeshSpec
    boundary: BoundaryConditions
    solver: SolverSettings
    output: OutputSpec
    initial: InitialSpec
    notes: tuple[str, ...] = ()  #: what the loader decided for the user (a rounded t_end), printed by the stages
    blades: tuple = ()  #: scripted cutting blades (simulate.blades.Blade), in the scene's order
    cutting: CuttingSpec = CuttingSpec()

    def section_digest(self, *keys: str) -> str:
        """Canonical JSON of the named top-level sections (what a stage depends on)."""
        return json.dumps({k: self.raw.get(k) for k in keys}, sort_keys=True, default=str)


TOP_KEYS = {"name", "volume", "materials", "void_labels", "unknown_labels", "preprocess", "mesh", "boundary", "loads",
            "solver", "output", "initial", "blades", "cutting"}
UNKNOWN_LABEL_POLICIES = ("error", "void")


class _Section:
    """Typed access to one mapping of the scene, with the key path kept for messages."""

    def __init__(self, path: Path, data: Any, where: str):
        self.path, self.where = path, where
        if data is None:
            data = {}
        if not isinstance(data, dict):
            self.fail(f"must be a mapping, got {type(data).__name__}")
        self.data = data

    def key(self, k) -> str:
        k = short_text(k)  # a key is user text too
        return f"{self.where}.{k}" if self.where else k

    def fail(self, message: str, key=None):
        raise InputError(self.path, self.key(key) if key is not None else (self.where or "<top>"), message)

    def allow(self, keys) -> None:
        for k in self.data:
            if k not in keys:
                hint = _did_you_mean(k, keys)  # with a close match, the list of every key would only bury it
                known = ("every key: workflows/scenes/reference.yaml" if hint
                         else f"allowed: {', '.join(sorted(map(str, keys)))}")
                self.fail(f"unknown key{hint} ({known})", k)

    def has(self, k) -> bool:
        return k in self.data and self.data[k] is not None

    def sub(self, k) -> _Section:
        return _Section(self.path, self.data.get(k), self.key(k))

    def number(self, k, default=None, *, gt=None, ge=None, lt=None, required=False) -> float:
        if not self.has(k):
            if required or default is None:
                self.fail("missing required number", k)
            return default
        v = _as_number(self.data[k])
        if v is None:
            self.fail(f"must be a number, got {short_repr(self.data[k])}", k)
        if not math.isfinite(v):
            self.fail(f"must be finite, got {v}", k)
        if gt is not None and not v > gt:
            self.fail(f"must be > {gt:g}, got {v:g}", k)
        if ge is not None and not v >= ge:
            self.fail(f"must be >= {ge:g}, got {v:g}", k)
        if lt is not None and not v < lt:
            self.fail(f"must be < {lt:g}, got {v:g}", k)
        return v

    def integer(self, k, default=None, *, ge=None) -> int:
        if not self.has(k):
            if default is None:
                self.fail("missing required integer", k)
            return default
        v = self.data[k]
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(f"must be an integer, got {short_repr(v)}", k)
        if ge is not None and v < ge:
            self.fail(f"must be >= {ge}, got {short_repr(v)}", k)
        return int(v)

    def boolean(self, k, default: bool) -> bool:
        if not self.has(k):
            return default
        v = self.data[k]
        if not isinstance(v, bool):
            self.fail(f"must be true or false, got {short_repr(v)}", k)
        return v

    def choice(self, k, choices, default=None) -> str:
        if not self.has(k):
            if default is None:
                self.fail(f"missing; one of {', '.join(choices)}", k)
            return default
        v = self.data[k]
        if v not in choices:
            self.fail(f"must be one of {', '.join(choices)}, got {short_repr(v)}", k)
        return v

    def string(self, k, default=None) -> str:
        if not self.has(k):
            if default is None:
                self.fail("missing required text", k)
            return default
        v = self.data[k]
        if not isinstance(v, str) or not v.strip():
            self.fail(f"must be non-empty text, got {short_repr(v)}", k)
        return v

    def vec3(self, k, default=None, *, positive=False) -> tuple[float, float, float]:
        if not self.has(k):
            if default is None:
                self.fail("missing; give 3 numbers", k)
            return default
        return _vec3(self, k, self.data[k], positive)


def _did_you_mean(key, keys) -> str:
    """``; did you mean 'materials'?`` for a key close to an allowed one (a typo, or the wrong case), else ''."""
    import difflib

    names = sorted(map(str, keys))
    text = str(key)
    same_case = [n for n in names if n.lower() == text.lower()]
    close = same_case or difflib.get_close_matches(text, names, n=1, cutoff=0.75)
    return f"; did you mean {close[0]!r}?" if close else ""


def _as_number(v) -> float | None:
    """A YAML number; also '1.0e6'-style text, which YAML 1.1 (PyYAML) reads as a string."""
    if isinstance(v, bool):
        return None
    if isinstance(v, float):
        return v
    if isinstance(v, int):
        try:
            return float(v)
        except OverflowError:  # an integer of hundreds of digits
            return math.inf if v > 0 else -math.inf
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return None
    return None


def _vec3(sec: _Section, k, v, positive=False) -> tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        sec.fail(f"must be a list of 3 numbers, got {short_repr(v)}", k)
    out = []
    for x in v:
        x = _as_number(x)
        if x is None or not math.isfinite(x):
            sec.fail(f"must be 3 finite numbers, got {short_repr(v)}", k)
        if positive and not x > 0:
            sec.fail(f"must be 3 positive numbers, got {short_repr(v)}", k)
        out.append(x)
    return tuple(out)


def load_scene(path: Path | str) -> Scene:
    path = Path(path)
    check_regular_file(path, "<file>", "scene file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, "<file>", f"scene file is not UTF-8 text (byte {exc.start}: "
                         f"{exc.object[exc.start:exc.start + 1]!r}; save it as UTF-8)") from None
    except OSError as exc:  # EACCES, EIO: checked as a regular file, still not readable
        raise InputError(path, "<file>", f"scene file cannot be read: {exc.strerror or exc}") from None
    data = load_yaml(path, text)
    if data is None:  # an empty file, or only comments
        raise InputError(path, "<file>", "the scene file is empty: a scene needs at least volume: and materials: "
                         "(every key: workflows/scenes/reference.yaml)")
    if not isinstance(data, dict):
        raise InputError(path, "<top>", f"a scene is a mapping of sections (volume:, materials:, solver:, ...), "
                         f"got a {type(data).__name__}: {short_repr(data)}")
    top = _Section(path, data, "")
    top.allow(TOP_KEYS)
    name = top.string("name", default=path.stem)
    if any(c in name for c in "/\\") or name in (".", "..") or not name.isprintable():
        top.fail(f"must be a plain name (used as a folder), got {short_repr(name)}", "name")

    volume = _volume(top.sub("volume"), path)
    if volume.path is not None:  # before segments_in opens it: a FIFO hangs the reader, /dev/zero fills memory
        check_regular_file(volume.path, "volume.path")
    segments = segments_in(volume.path) if volume.path is not None else ()
    labels = _LabelNames(segments, volume.path)
    void = top.data.get("void_labels", [0])
    if not isinstance(void, list):
        top.fail(f"must be a list of labels, got {short_repr(void)}", "void_labels")
    void_labels = {labels.value(top, "void_labels", v) for v in void}
    materials, table_void, table = _materials(top, path, labels)
    void_labels = frozenset(void_labels | table_void)
    for m in materials:
        if m.label in void_labels:
            top.fail(f"label {short_repr(m.label)} is both a material and void", "void_labels")
    unknown_labels = top.choice("unknown_labels", UNKNOWN_LABEL_POLICIES, "error")
    boundary = _boundary(top.sub("boundary"), top.sub("loads"), {m.label for m in materials})
    preprocess = _preprocess(top, labels, boundary)  # remove_unheld judges pieces by the boundary

    msec = top.sub("mesh")
    msec.allow({"coarsen", "max_level", "min_subdomain_voxels", "small_subdomains", "refine", "element",
                "blade_refinement"})
    refine = []
    for e in _entries(msec, "refine"):
        e.allow({"box"})
        refine.append(_selection(e, set()).box)
    mesh = MeshSpec(coarsen=msec.integer("coarsen", 1, ge=1), max_level=msec.integer("max_level", 0, ge=0),
                    min_subdomain_voxels=msec.integer("min_subdomain_voxels", 1, ge=1),
                    small_subdomains=msec.choice("small_subdomains", ("merge", "drop"), "merge"),
                    refine=tuple(refine), element=msec.choice("element", ELEMENTS, "hex8"),
                    blade_refinement=msec.choice("blade_refinement", BLADE_REFINEMENTS, "ahead"))

    solver = _solver(top.sub("solver"))
    _check_ranges(top, materials, table, solver.precision)
    if solver.analysis == "static" and not boundary.constraints:
        top.fail("a static analysis needs at least one fixed or prescribed region", "boundary")

    osec = top.sub("output")
    osec.allow({"every", "fields", "png", "vtu", "checkpoint_every", "format"})
    fields = osec.data.get("fields", list(OUTPUT_FIELDS))
    if not isinstance(fields, list) or any(f not in OUTPUT_FIELDS for f in fields):
        osec.fail(f"must be a list drawn from {', '.join(OUTPUT_FIELDS)}, got {short_repr(fields)}", "fields")
    output = OutputSpec(every=osec.integer("every", 1, ge=1), fields=tuple(fields),
                        png=osec.boolean("png", True), vtu=osec.boolean("vtu", True),
                        checkpoint_every=osec.integer("checkpoint_every", ge=1) if osec.has("checkpoint_every")
                        else None, format=osec.choice("format", OUTPUT_FORMATS, "vtu"))
    blades = _blades(top)
    if output.format == "vtkhdf" and blades:
        # one VTKHDF file holds one mesh for the series; a cut changes the mesh between outputs
        osec.fail("vtkhdf holds one topology for the whole series, and this scene's blades change it as "
                  "they cut: use vtu (a PVD follows each topology)", "format")
    csec = top.sub("cutting")
    csec.allow({"refine_below_voxel"})
    cutting = CuttingSpec(refine_below_voxel=csec.integer("refine_below_voxel", 0, ge=0))
    if cutting.refine_below_voxel > MAX_BELOW_VOXEL:
        csec.fail(f"must be <= {MAX_BELOW_VOXEL} (each level is 8x the elements along the cut), got "
                  f"{cutting.refine_below_voxel}", "refine_below_voxel")
    if cutting.refine_below_voxel and not blades:
        csec.fail("refines where blades cut, and this scene has no blades: (remove the key, or add blades:)",
                  "refine_below_voxel")
    isec = top.sub("initial")
    isec.allow({"velocity"})
    initial = InitialSpec(velocity=isec.vec3("velocity", (0.0, 0.0, 0.0)))
    return Scene(name=name, path=path, text=text, raw=data, volume=volume, materials=materials,
                 void_labels=void_labels, unknown_labels=unknown_labels, preprocess=preprocess, segments=segments,
                 label_table=table, mesh=mesh, boundary=boundary, solver=solver, output=output,
                 initial=initial, notes=tuple(_solver_notes(top.sub("solver"), solver)), blades=blades,
                 cutting=cutting)


def _solver_notes(sec: _Section, solver: SolverSettings) -> list[str]:
    notes = []
    if sec.has("t_end"):
        t_end = _as_number(sec.data["t_end"])
        if t_end is not None and abs(solver.steps * solver.dt - t_end) > 1e-9 * t_end:
            notes.append(f"solver.t_end {t_end:g} s is not a multiple of dt {solver.dt:g} s: the run takes "
                         f"{solver.steps} steps, to t = {solver.steps * solver.dt:g} s")
    return notes


def _volume(sec: _Section, scene_path: Path) -> VolumeSpec:
    from workflows.phantoms import PHANTOMS

    sec.allow({"path", "phantom", "size", "spacing", "origin", "direction", "unit"})
    unit = sec.choice("unit", ("m", "mm", "um"), "m") if sec.has("unit") else None
    if sec.has("path") == sec.has("phantom"):
        sec.fail("give exactly one of 'path' (a label file) or 'phantom' (built-in)")
    spacing = sec.vec3("spacing", None, positive=True) if sec.has("spacing") else None
    origin = sec.vec3("origin") if sec.has("origin") else None
    direction = None
    if sec.has("direction"):
        d = sec.data["direction"]
        if not isinstance(d, list) or len(d) != 3:
            sec.fail("must be a 3x3 list (rows)", "direction")
        direction = tuple(_vec3(sec, "direction", row) for row in d)
    if sec.has("phantom"):
        name = sec.choice("phantom", tuple(PHANTOMS))
        if spacing is None:
            sec.fail("a phantom needs volume.spacing (voxel size in metres)", "spacing")
        size = None
        if sec.has("size"):
            s = sec.data["size"]
            whole = isinstance(s, list) and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in s)
            if not whole or len(s) != 3:
                sec.fail(f"must be 3 positive integers, got {short_repr(s)}", "size")
            size = tuple(s)
        _check_phantom_size(sec, name, size)
        return VolumeSpec(phantom=name, size=size, spacing=spacing, origin=origin, direction=direction, unit=unit)
    if sec.has("size"):
        sec.fail("size is for phantoms only", "size")
    p = Path(sec.string("path"))
    if not p.is_absolute():
        p = scene_path.parent / p
    return VolumeSpec(path=p, spacing=spacing, origin=origin, direction=direction, unit=unit)


def _check_phantom_size(sec: _Section, name: str, size) -> None:
    """Refuse a phantom over the memory guard at load time, before any voxel is allocated."""
    from preprocess.volume import format_bytes, max_voxels, memory_limit_bytes
    from workflows.phantoms import default_size, phantom_bytes

    size = size if size is not None else default_size(name)
    voxels, need, limit = size[0] * size[1] * size[2], phantom_bytes(name, size), memory_limit_bytes()
    if need > limit:  # need >= 4 bytes a voxel: also every size over HEXCUT_MAX_VOXELS
        huge = need >= 10**300  # beyond a float: no number to print
        sec.fail(f"a {name} phantom of {short_text('x'.join(map(str, size)))} = "
                 f"{'over 1e+299' if huge else f'{voxels:.4g}'} voxels would need "
                 f"{'over 1e+300 bytes' if huge else format_bytes(need)} to build, over the memory limit of "
                 f"{format_bytes(limit)} (4 bytes x HEXCUT_MAX_VOXELS = {max_voxels()}): use a smaller size or raise "
                 "HEXCUT_MAX_VOXELS", "size")


#: label values as volumes hold them (int32 voxels, preprocess.volume.make_volume)
LABEL_RANGE = (-(2**31), 2**31 - 1)


def _voxel_label(sec: _Section, key, v: int) -> int:
    lo, hi = LABEL_RANGE
    if not lo <= v <= hi:
        sec.fail(f"label {short_repr(v)} is out of range for a voxel value (labels are int32: {lo} to {hi})", key)
    return v


class _LabelNames:
    """Label values as the scene may write them: integers, or the names of a Slicer file's segments."""

    def __init__(self, segments: tuple[Segment, ...], volume_path: Path | None):
        self.by_name = {s.name: s for s in segments}
        self.by_label = {s.label: s for s in segments}
        self.volume_path = volume_path

    def value(self, sec: _Section, key, v) -> int:
        if isinstance(v, bool):
            sec.fail(f"a label is an integer or a segment name, got {short_repr(v)}", key)
        if isinstance(v, int):
            return _voxel_label(sec, key, v)
        if isinstance(v, str) and v.strip().lstrip("-").isdigit():
            if len(v.strip()) > 30:  # int() refuses 4300 digits; a label is a voxel value of at most 64 bits
                sec.fail(f"label {short_repr(v.strip())} is out of range for a voxel value", key)
            return _voxel_label(sec, key, int(v))
        if isinstance(v, str) and v in self.by_name:
            return self.by_name[v].label
        if isinstance(v, str) and _as_number(v) is not None:  # '1.5' from a CSV cell: no segment name
            sec.fail(f"a label is an integer (a voxel value) or a segment name, got {short_repr(v)}", key)
        if isinstance(v, str):
            names = ", ".join(sorted(self.by_name)) or "none: the volume file names no segments"
            sec.fail(f"no segment named {short_repr(v)} (segments: {short_text(names, 2 * QUOTE_LIMIT)})", key)
        sec.fail(f"a label is an integer or a segment name, got {short_repr(v)}", key)

    def default_name(self, label: int) -> str:
        s = self.by_label.get(label)
        return s.name if s is not None else f"label{label}"

    def values(self, sec: _Section, key) -> tuple[int, ...]:
        v = sec.data.get(key)
        if not isinstance(v, list) or not v:
            sec.fail(f"must be a non-empty list of labels, got {short_repr(v)}", key)
        return tuple(self.value(sec, key, x) for x in v)


def _materials(top: _Section, path: Path, labels: _LabelNames):
    """Materials inline (``materials: {LABEL: {...}}``) or from a label table file (``materials: table.csv``)."""
    from preprocess.label_table import read_label_table

    raw = top.data.get("materials")
    table = None
    if isinstance(raw, str) and raw.strip():
        table = Path(raw)
        if not table.is_absolute():
            table = path.parent / table
        check_regular_file(table, "materials", "label table file")
        if table.resolve() == path.resolve():
            top.fail("the label table is this scene file itself: give a .csv or .yaml table of materials",
                     "materials")
        rows = [(_Section(table, None, where), key, fields) for where, key, fields in read_label_table(table)]
    else:
        sec = top.sub("materials")
        if not sec.data:
            sec.fail("give at least one material: materials: {LABEL: {name, E, nu, density}}, or a label table file")
        rows = [(sec, key, fields) for key, fields in sec.data.items()]
    out, void, seen = [], set(), {}
    for owner, key, fields in rows:
        label_key = "label" if table is not None else key
        label = labels.value(owner, label_key, key)
        where = owner.where if table is not None else owner.key(key)
        if label in seen:
            owner.fail(f"label {short_repr(label)} is given twice (also at {seen[label]})", label_key)
        seen[label] = where
        if fields == "void":
            void.add(label)
            continue
        m = _Section(owner.path, fields, where)
        m.allow({"name", "E", "nu", "density"})
        out.append(Material(
            name=m.string("name", default=labels.default_name(label)),
            label=int(label),
            E=m.number("E", gt=0.0, required=True),
            nu=m.number("nu", gt=-1.0, lt=0.5, required=True),
            density=m.number("density", gt=0.0, required=True),
        ))
    if not out:
        if table is not None:
            raise InputError(table, "<file>", "no material: every row is void")
        top.fail("no material: every entry is void", "materials")
    return tuple(sorted(out, key=lambda m: m.label)), void, table


#: Material values the operator of each precision holds with room to spare: float32 stores the element
#: stiffness (E times the element size, times dt^2 in a dynamic step) and its Jacobi inverse in [1.2e-38,
#: 3.4e38]; 1e30 leaves eight decades for sizes, time steps and sums. float64's state goes to 1.8e308.
MATERIAL_LIMITS = {"float32": (1e-30, 1e30), "float64": (1e-200, 1e200)}


def _check_ranges(top: _Section, materials, table: Path | None, precision: str) -> None:
    lo, hi = MATERIAL_LIMITS[precision]
    for m in materials:
        for key in ("E", "density"):
            v = getattr(m, key)
            if lo <= v <= hi:
                continue
            msg = (f"{v:g} is outside what the {precision} operator can hold ({lo:g} to {hi:g}; "
                   f"{'use precision: float64, or ' if precision == 'float32' else ''}check the units: SI, Pa and "
                   "kg/m^3)")
            if table is not None:
                raise InputError(table, f"label {short_repr(m.label)}: {key}", msg)
            top.fail(msg, f"materials.{m.label}.{key}")


def _preprocess(top: _Section, labels: _LabelNames, boundary: BoundaryConditions) -> tuple[ops.Operation, ...]:
    raw = top.data.get("preprocess")
    if isinstance(raw, list):  # `- remove_unheld`: a bare name is that operation with no parameters
        raw = [{item: {}} if isinstance(item, str) and item in ops.BARE_OPERATIONS else item for item in raw]
    entries = _entries(_Section(top.path, {"preprocess": raw}, top.where), "preprocess")
    out = []
    for e in entries:
        if len(e.data) != 1:
            e.fail(f"each entry is one operation ({', '.join(ops.OPERATION_NAMES)}), e.g. '- crop: {{margin: 2}}'")
        name = next(iter(e.data))
        if name not in ops.OPERATION_NAMES:
            e.fail(f"unknown operation (one of {', '.join(ops.OPERATION_NAMES)})", name)
        p = e.sub(name)
        # allow_vanish, for every operation: a label it removes entirely is a note, not an error
        allow_vanish = p.boolean("allow_vanish", False)
        p.data = {k: v for k, v in p.data.items() if k != "allow_vanish"}
        op = _operation(name, p, labels, boundary)
        out.append(dataclasses.replace(op, allow_vanish=True) if allow_vanish else op)
    return tuple(out)


def _operation(name: str, p: _Section, labels: _LabelNames, boundary: BoundaryConditions) -> ops.Operation:
    def radius():
        return p.integer("radius", 1, ge=1)

    def label_list():
        return labels.values(p, "labels") if p.has("labels") else None

    def connectivity(default=6):
        c = p.integer("connectivity", default)
        if c not in (6, 18, 26):
            p.fail(f"must be 6, 18 or 26, got {short_repr(c)}", "connectivity")
        return c

    if name == "merge":
        p.allow({"labels", "into"})
        return ops.Merge(labels=labels.values(p, "labels"), into=labels.value(p, "into", p.data.get("into")))
    if name == "drop":
        p.allow({"labels"})
        return ops.Drop(labels=labels.values(p, "labels"))
    if name == "remove_islands":
        p.allow({"min_voxels", "labels", "connectivity"})
        mv = p.data.get("min_voxels")
        if isinstance(mv, dict):
            if p.has("labels"):
                p.fail("give labels inside min_voxels ({LABEL: N}) or as a list, not both", "labels")
            per = p.sub("min_voxels")
            pairs = tuple(sorted((labels.value(per, k, k), per.integer(k, ge=1)) for k in per.data))
            return ops.RemoveIslands(min_voxels=pairs, connectivity=connectivity())
        return ops.RemoveIslands(min_voxels=p.integer("min_voxels", ge=1), labels=label_list(),
                                 connectivity=connectivity())
    if name == "fill_holes":
        p.allow({"max_voxels", "connectivity"})
        return ops.FillHoles(max_voxels=p.integer("max_voxels", ge=1) if p.has("max_voxels") else None,
                             connectivity=connectivity())
    if name in ("open", "close"):
        p.allow({"radius", "labels"})
        cls = ops.Open if name == "open" else ops.Close
        return cls(radius=radius(), labels=label_list())
    if name == "crop":
        p.allow({"margin"})
        return ops.Crop(margin=p.integer("margin", 0, ge=0))
    if name == "keep":
        p.allow({"largest", "connectivity"})
        if not p.has("largest"):
            p.fail("missing: how many of the largest connected pieces to keep, e.g. {largest: 1}", "largest")
        return ops.Keep(largest=p.integer("largest", ge=1), connectivity=connectivity(26))
    if name == "remove_unheld":
        if p.data:
            p.fail(f"takes no parameters, got {short_repr(sorted(map(str, p.data)))}; write '- remove_unheld'")
        if not boundary.constraints:
            p.fail("needs boundary.fixed or boundary.displacement entries: it drops the pieces none of them "
                   "touches (here: every piece)")
        return ops.RemoveUnheld(boundary=boundary)
    p.allow({"spacing", "unit"})
    if p.data.get("spacing", "isotropic") == "isotropic":
        if p.has("unit"):
            p.fail("a unit goes with a spacing number; isotropic takes the finest axis' spacing", "unit")
        return ops.Resample(spacing=None)
    unit = p.choice("unit", ("m", "mm", "um")) if p.has("unit") else None  # None: the volume's unit
    return ops.Resample(spacing=p.number("spacing", gt=0.0), unit=unit)


def _on_off(sec: _Section, key: str, choices, default: str) -> str:
    """A choice whose values include on and off, which YAML 1.1 reads as booleans when unquoted."""
    value = sec.data.get(key)
    if isinstance(value, bool):
        sec.data[key] = "on" if value else "off"
    return sec.choice(key, choices, default)


def _solver(sec: _Section) -> SolverSettings:
    sec.allow({"analysis", "corotational", "dt", "steps", "t_end", "rayleigh", "tolerance", "max_iterations",
               "nonlinear_iterations", "nonlinear_tolerance", "precision", "device", "coupling", "overlap_layers",
               "coupling_iterations", "coupling_tolerance", "coupling_memory", "coupling_warmup", "on_failure",
               "load_step_halving", "anderson_depth", "preconditioner", "multigrid_smoothing", "multigrid_coarse",
               "crack_smoothing", "deflation", "reproducible"})
    d = SolverSettings()
    dt = sec.number("dt", d.dt, gt=0.0)
    if sec.has("steps") and sec.has("t_end"):
        sec.fail("give steps or t_end, not both", "t_end")
    if sec.has("t_end"):
        t_end = sec.number("t_end", gt=0.0)
        if t_end < dt * (1 - 1e-9):
            sec.fail(f"{t_end:g} s is shorter than one step (dt {dt:g} s): raise t_end or lower dt", "t_end")
        ratio = t_end / dt
        if not math.isfinite(ratio):  # t_end 1e300, dt 1e-300: int(round(inf)) would raise OverflowError
            sec.fail(f"{t_end:g} s over dt {dt:g} s is more steps than a number holds", "t_end")
        steps = _check_steps(sec, "t_end", int(round(ratio)) if ratio < 2**62 else ratio)
    else:
        steps = _check_steps(sec, "steps", sec.integer("steps", d.steps, ge=1))
    ray = sec.sub("rayleigh")
    ray.allow({"alpha", "beta"})
    precision = sec.choice("precision", PRECISIONS, d.precision)
    preconditioner = sec.choice("preconditioner", PRECONDITIONERS, d.preconditioner)
    if preconditioner == "amg" and importlib.util.find_spec("pyamg") is None:
        sec.fail("amg needs pyamg, which is not installed here (it is in requirements.txt); use multigrid",
                 "preconditioner")
    smoothing = _on_off(sec, "multigrid_smoothing", MULTIGRID_SMOOTHING, d.multigrid_smoothing)
    coarse = sec.choice("multigrid_coarse", MULTIGRID_COARSE, d.multigrid_coarse)
    if coarse == "rediscretised" and smoothing == "on":
        sec.fail("smoothed prolongations need Galerkin coarse operators: multigrid_smoothing off or auto, or "
                 "multigrid_coarse galerkin", "multigrid_coarse")
    crack_smoothing = sec.integer("crack_smoothing", d.crack_smoothing, ge=0)
    if crack_smoothing and (preconditioner != "multigrid" or coarse != "galerkin" or smoothing == "on"):
        sec.fail("smooths the geometric multigrid's fine transfer at a crack: it needs preconditioner multigrid, "
                 "multigrid_coarse galerkin and multigrid_smoothing off or auto (on smooths it everywhere)",
                 "crack_smoothing")
    return SolverSettings(
        analysis=sec.choice("analysis", ANALYSES, d.analysis),
        corotational=sec.boolean("corotational", d.corotational),
        dt=dt,
        steps=steps,
        rayleigh_alpha=ray.number("alpha", 0.0, ge=0.0),
        rayleigh_beta=ray.number("beta", 0.0, ge=0.0),
        tolerance=sec.number("tolerance", DEFAULT_TOLERANCE[precision], gt=0.0, lt=1.0),
        max_iterations=sec.integer("max_iterations", d.max_iterations, ge=1),
        nonlinear_iterations=sec.integer("nonlinear_iterations", d.nonlinear_iterations, ge=1),
        nonlinear_tolerance=sec.number("nonlinear_tolerance", d.nonlinear_tolerance, gt=0.0),
        load_step_halving=sec.integer("load_step_halving", d.load_step_halving, ge=0),
        anderson_depth=sec.integer("anderson_depth", d.anderson_depth, ge=0),
        on_failure=sec.choice("on_failure", FAILURE_POLICIES, d.on_failure),
        precision=precision,
        preconditioner=preconditioner,
        multigrid_smoothing=smoothing,
        multigrid_coarse=coarse,
        crack_smoothing=crack_smoothing,
        deflation=_on_off(sec, "deflation", DEFLATION, d.deflation),
        device=sec.choice("device", DEVICES, d.device),
        reproducible=sec.boolean("reproducible", d.reproducible),
        coupling=sec.choice("coupling", COUPLINGS, d.coupling),
        overlap_layers=sec.integer("overlap_layers", d.overlap_layers, ge=1),
        coupling_iterations=sec.integer("coupling_iterations", d.coupling_iterations, ge=0),
        coupling_tolerance=sec.number("coupling_tolerance", d.coupling_tolerance, ge=0.0),
        coupling_memory=sec.integer("coupling_memory", d.coupling_memory, ge=0),
        coupling_warmup=sec.integer("coupling_warmup", d.coupling_warmup, ge=0),
    )


#: memory a step's records take at least: its series row in results.h5, read back whole by the post stage, and
#: its entry in report.json (about 550 bytes of JSON and a dict of 15 floats while it is built)
STEP_RECORD_BYTES = 1024


def _check_steps(sec: _Section, key: str, steps) -> int:
    """Refuse a step count whose per-step records would not fit the memory guard (steps: 1e12 would run for
    ever, its series growing until memory or disk runs out). The guard is never below its default: a small
    HEXCUT_MAX_VOXELS, set to keep volumes small, does not shorten runs."""
    from preprocess.volume import DEFAULT_MAX_VOXELS, format_bytes, memory_limit_bytes

    need, limit = steps * STEP_RECORD_BYTES, max(memory_limit_bytes(), 4 * DEFAULT_MAX_VOXELS)
    if need > limit:
        sec.fail(f"{steps:.4g} steps would need about {format_bytes(need)} for their per-step records (results.h5 "
                 f"series, report.json; {STEP_RECORD_BYTES} bytes a step), over the memory limit of "
                 f"{format_bytes(limit)} (4 bytes x HEXCUT_MAX_VOXELS): use fewer steps (a larger dt) or raise "
                 "HEXCUT_MAX_VOXELS", key)
    return int(steps)


def _curve(sec: _Section, k) -> LoadCurve:
    if not sec.has(k):
        return LoadCurve()
    v = sec.data[k]
    if v == "constant":
        return LoadCurve()
    if isinstance(v, dict) and set(v) == {"ramp"}:
        t = _as_number(v["ramp"])
        if t is None or not math.isfinite(t) or not t > 0:
            sec.fail(f"ramp duration must be a positive number, got {short_repr(v['ramp'])}", k)
        return LoadCurve.ramp(t)
    if isinstance(v, list) and v and all(isinstance(p, list) and len(p) == 2 for p in v):
        times = tuple(_as_number(p[0]) for p in v)
        scales = tuple(_as_number(p[1]) for p in v)
        if None in times or None in scales:
            sec.fail(f"table entries must be [time, scale] numbers, got {short_repr(v)}", k)
        if not all(math.isfinite(x) for x in times + scales):
            sec.fail("table entries must be finite", k)
        if any(b <= a for a, b in zip(times, times[1:], strict=False)):
            sec.fail(f"times must increase strictly, got {short_repr(list(times))}", k)
        return LoadCurve(times, scales)
    sec.fail(f"must be 'constant', {{ramp: T}} or a table [[t, scale], ...], got {short_repr(v)}", k)


def _selection(sec: _Section, labels: set[int]) -> Selection:
    given = [k for k in ("label", "box", "face") if sec.has(k)]
    if len(given) != 1:
        sec.fail("give exactly one of label, box or face")
    if given[0] == "label":
        lab = sec.integer("label")
        if lab not in labels:
            sec.fail(f"label {short_repr(lab)} has no material", "label")
        return Selection(label=lab)
    if given[0] == "face":
        within = sec.number("within", 0.25, ge=0.0) if sec.has("within") else None
        return Selection(face=sec.choice("face", FACES), within=within)
    if sec.has("within"):
        sec.fail("within is for face selections", "within")
    b = sec.data["box"]
    if not isinstance(b, list) or len(b) != 2:
        sec.fail("must be [[xmin, ymin, zmin], [xmax, ymax, zmax]]", "box")
    lo, hi = _vec3(sec, "box", b[0]), _vec3(sec, "box", b[1])
    if any(h < l for l, h in zip(lo, hi, strict=False)):
        sec.fail(f"box minimum {list(lo)} exceeds its maximum {list(hi)}", "box")
    return Selection(box=(lo, hi))


def _components(sec: _Section) -> tuple[bool, bool, bool]:
    if not sec.has("components"):
        return (True, True, True)
    c = sec.data["components"]
    if not isinstance(c, list) or not c or any(x not in ("x", "y", "z") for x in c):
        sec.fail(f"must be a list drawn from x, y, z, got {short_repr(c)}", "components")
    return tuple(a in c for a in "xyz")


def _entries(sec: _Section, k) -> list[_Section]:
    v = sec.data.get(k)
    if v is None:
        return []
    if not isinstance(v, list):
        sec.fail("must be a list of entries", k)
    return [_Section(sec.path, item, f"{sec.key(k)}[{i}]") for i, item in enumerate(v)]


def _boundary(bsec: _Section, lsec: _Section, labels: set[int]) -> BoundaryConditions:
    bsec.allow({"fixed", "displacement"})
    constraints = []
    for e in _entries(bsec, "fixed"):
        e.allow({"label", "box", "face", "within", "components"})
        constraints.append(Constraint(selection=_selection(e, labels), components=_components(e), source=e.where))
    for e in _entries(bsec, "displacement"):
        e.allow({"label", "box", "face", "within", "components", "value", "curve"})
        constraints.append(Constraint(selection=_selection(e, labels), value=e.vec3("value"),
                                      components=_components(e), curve=_curve(e, "curve"), source=e.where))
    lsec.allow({"gravity", "traction", "point"})
    gravity = None
    if lsec.has("gravity"):
        g = lsec.sub("gravity")
        g.allow({"acceleration", "curve"})
        gravity = Gravity(acceleration=g.vec3("acceleration"), curve=_curve(g, "curve"), source=g.where)
    tractions = []
    for e in _entries(lsec, "traction"):
        e.allow({"label", "box", "face", "within", "value", "curve"})
        tractions.append(Traction(selection=_selection(e, labels), value=e.vec3("value"), curve=_curve(e, "curve"),
                                  source=e.where))
    points = []
    for e in _entries(lsec, "point"):
        e.allow({"at", "force", "curve"})
        points.append(PointLoad(point=e.vec3("at"), force=e.vec3("force"), curve=_curve(e, "curve"), source=e.where))
    return BoundaryConditions(constraints=tuple(constraints), tractions=tuple(tractions), point_loads=tuple(points),
                              gravity=gravity)


def _blades(top: _Section) -> tuple:
    """``blades:``, a list of scripted blades (simulate.blades): an edge (``edge`` points, or ``length`` up the
    blade frame's +z from the tip at its origin: the tip lowest, as a scalpel held upright) [m], keyframed poses
    (``time`` [s], ``position`` [m], ``rotation`` [rad] or ``rotation_deg``), ``interpolation``, ``depth`` [m],
    ``start``/``end`` [s]. Lengths are world metres, as boundary boxes are. Shapes and numbers are checked here;
    what a blade as a whole must be (points not repeated, times increasing, start before end) is checked by Blade
    itself and reported under the key it names."""
    if not top.has("blades"):
        return ()
    from simulate.blades import INTERPOLATIONS, Blade, BladeError, Keyframe

    out, seen = [], {}
    for i, e in enumerate(_entries(top, "blades")):
        e.allow({"name", "edge", "length", "keyframes", "interpolation", "depth", "start", "end"})
        if not e.has("name"):
            e.fail("missing: every blade needs a name (unique among blades)", "name")
        name = e.string("name")
        if not name.isprintable():
            e.fail(f"must be printable text, got {short_repr(name)}", "name")
        if name in seen:
            e.fail(f"blade {short_repr(name)} is given twice (also blades[{seen[name]}])", "name")
        seen[name] = i
        if e.has("edge") == e.has("length"):
            e.fail("give exactly one of edge (a list of [x, y, z] points in the blade frame, the tip first) or "
                   "length (a straight edge from the tip at the origin up the blade's +z)",
                   "length" if e.has("length") else "edge")
        if e.has("length"):
            edge = ((0.0, 0.0, 0.0), (0.0, 0.0, e.number("length", gt=0.0)))
        else:
            points = e.data["edge"]
            if not isinstance(points, list) or len(points) < 2:
                e.fail(f"must be a list of at least 2 [x, y, z] points (the tip first), got {short_repr(points)}",
                       "edge")
            edge = tuple(_vec3(e, f"edge[{j}]", p) for j, p in enumerate(points))
        if not e.has("keyframes"):
            e.fail("missing: a list of keyframes, each {time, position, rotation}", "keyframes")
        frames = _entries(e, "keyframes")
        if not frames:
            e.fail("needs at least one keyframe {time, position, rotation}", "keyframes")
        keyframes, given_deg = [], []
        for k in frames:
            k.allow({"time", "position", "rotation", "rotation_deg"})
            if k.has("rotation") and k.has("rotation_deg"):
                k.fail("give rotation (radians) or rotation_deg (degrees), not both", "rotation_deg")
            given_deg.append(k.has("rotation_deg"))
            rotation = (tuple(math.radians(x) for x in k.vec3("rotation_deg")) if k.has("rotation_deg")
                        else k.vec3("rotation", (0.0, 0.0, 0.0)))
            keyframes.append(Keyframe(time=k.number("time", required=True), position=k.vec3("position"),
                                      rotation=rotation))
        try:
            blade = Blade(name=name, edge=edge, keyframes=tuple(keyframes),
                          interpolation=e.choice("interpolation", INTERPOLATIONS, "linear"),
                          depth=e.number("depth", gt=0.0) if e.has("depth") else None,
                          start=e.number("start") if e.has("start") else None,
                          end=e.number("end") if e.has("end") else None)
        except BladeError as exc:
            key = exc.key
            if e.has("length") and key.startswith("edge"):
                key = "length"
            j = key.split("]", 1)[0][len("keyframes["):] if key.startswith("keyframes[") else ""
            if key.endswith(".rotation") and j.isdigit() and given_deg[int(j)]:
                key += "_deg"
            e.fail(exc.message, key)
        out.append(blade)
    return tuple(out)
