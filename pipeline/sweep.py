"""Parameter sweeps: one base scene, parameters varied by key path, one scene per combination.

A sweep file (YAML, read by the strict loader of :mod:`pipeline.yaml_input`)::

    name: steak_study                          # the folder: runs/<name>/ unless --out
    base: ../scenes/steak_octree.yaml          # the base scene, relative to the sweep file
    parameters:                                # the full product of these; the first varies slowest
      materials.2.E: [1.0e7, 3.0e7, 1.0e8]     # a key path into the scene and a list of values
      mesh.max_level: [0, 2]
      solver.tolerance: {range: [1e-6, 1e-4], num: 2, scale: log}   # or linear; {start, stop, step | num}
      volume.path: {glob: "data/*.nii.gz"}     # files, relative to the sweep file, sorted
    reference: {materials.2.E: 3.0e7, mesh.max_level: 0, solver.tolerance: 1e-6}   # or a case id
    report: {result: max_displacement_m, against: materials.2.E}                    # the plot

A key path's parts but the last must exist in the base scene (``materials.9.E`` with no material 9 is an
error); the last may be a key the base leaves at its default (``solver.tolerance``), and every expanded scene
must then pass :func:`pipeline.scene.load_scene`, which refuses a misspelt key. Numbers written ``1e4`` are
numbers here (YAML 1.1 reads them as text). Every problem is an :class:`~pipeline.errors.InputError` naming
the sweep file and the key, raised at load time, before anything is written.

``hexcut sweep plan`` writes, under the sweep's folder, ``<case>/scene.yaml`` (the base scene with the case's
values; its relative file paths rewritten relative to the new folder), ``manifest.json`` (case id -> index,
parameters, scene) and ``cases.mk`` (the case list for ``make sweep``), each only when its text changes, so
re-planning an unchanged sweep leaves every mtime alone. A case id is made of the values
(``E3e7-max_level0-tolerance1e-6``): readable, a safe file name, and the same for the same values however the
sweep grows. ``hexcut sweep case`` runs one case (what make and Snakemake call); ``hexcut sweep report``
tabulates them (``report.csv``, ``report.md``, a PNG plot).
"""

from __future__ import annotations

import copy
import csv
import datetime
import glob as globbing
import hashlib
import io
import itertools
import json
import math
import os
import re
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import yaml

from pipeline.artifacts import atomic_file, write_file, write_json
from pipeline.errors import InputError
from pipeline.yaml_input import load_yaml, short_repr, short_text

TOP_KEYS = ("name", "base", "parameters", "reference", "report")
#: scene keys that hold a file path, relative to the file that names them
PATH_KEYS = (("volume", "path"), ("materials",))
#: the most values one parameter, and the most cases one sweep, may have (a typo in a range is not a study)
MAX_VALUES = 1000
MAX_CASES = 10000
#: a case id longer than this is cut and given a digest of its values (file names stop at 255 bytes)
MAX_ID_CHARS = 120
#: what a sweep's name and folder may hold: make takes them as target names (no spaces, ':', '%', '$', '=', '~')
_MAKE_SAFE = re.compile(r"^[A-Za-z0-9._+/@-]+$")
_SAFE_NAME = re.compile(r"^[A-Za-z0-9._+-]+$")
#: a number as YAML 1.2 writes it (1e4, -2.5E-3, 7): YAML 1.1, PyYAML's, reads 1e4 as text
_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")

#: the results a report has per case (besides max_von_mises_pa.<material>), in its table's order
RESULTS = ("elements", "max_displacement_m", "max_von_mises_pa", "final_energy_j", "steps", "steps_per_s",
           "cg_iterations", "error_vs_reference")


@dataclass(frozen=True)
class Parameter:
    key: str  #: key path as the sweep writes it, e.g. "materials.2.E"
    path: tuple  #: the scene keys it walks (a label the YAML wrote as 2 is the int 2; list indices are ints)
    values: tuple  #: in the sweep's order: ranges expanded, globs sorted (paths relative to the sweep file)
    label: str  #: its name in case ids: the shortest tail of the key path no other parameter shares ("E")
    log_scale: bool = False  #: given as a log range: plotted on a log axis


@dataclass(frozen=True)
class Case:
    id: str  #: folder name under the sweep's folder
    index: int  #: position in the sweep's order (which of GPUS it runs on: round-robin)
    values: tuple  #: ((key path, value), ...), one per parameter

    @property
    def parameters(self) -> dict:
        return dict(self.values)


@dataclass(frozen=True)
class PlotSpec:
    result: str  #: a column of the report: RESULTS or max_von_mises_pa.<material>
    against: str  #: a parameter's key path (the x axis); the other parameters make one line per combination


@dataclass(frozen=True)
class Sweep:
    name: str
    path: Path  #: the sweep file
    base: Path  #: the base scene file
    base_raw: dict  #: the base scene as parsed
    parameters: tuple[Parameter, ...]
    cases: tuple[Case, ...]  #: the full product, first parameter slowest
    reference: str | None  #: the case the others are compared to
    plot: PlotSpec

    def scene(self, case: Case, folder: Path | None = None) -> dict:
        """The base scene with the case's values; its file paths relative to ``folder`` (absolute if None)."""
        raw = copy.deepcopy(self.base_raw)
        raw["name"] = f"{self.name}-{case.id}"
        for key_path in PATH_KEYS:
            _rebase_path(raw, key_path, self.base.parent, folder)
        for p in self.parameters:
            holder = _walk(raw, p.path[:-1])
            holder[p.path[-1]] = copy.deepcopy(case.parameters[p.key])
            for key_path in PATH_KEYS:  # a path the sweep gives is relative to the sweep file
                if key_path[:len(p.path)] == p.path:
                    _rebase_path(raw, key_path, self.path.parent, folder)
        return raw


def _rebase_path(raw: dict, key_path: tuple, origin: Path, folder: Path | None) -> None:
    """A relative file path under ``key_path`` (relative to ``origin``) made relative to ``folder``."""
    try:
        holder = _walk(raw, key_path[:-1])
    except (KeyError, IndexError, TypeError):
        return
    value = holder.get(key_path[-1]) if isinstance(holder, dict) else None
    if not isinstance(value, str) or not value.strip() or Path(value).is_absolute():
        return
    target = os.path.normpath(os.path.abspath(origin / value))
    holder[key_path[-1]] = target if folder is None else os.path.relpath(target, os.path.abspath(folder))


def _walk(raw, path: tuple):
    for part in path:
        raw = raw[part]
    return raw


# ------------------------------------------------------------------------------------------------ loading
def load_sweep(path: Path | str, validate: bool = True) -> Sweep:
    """Read and check a sweep file; with ``validate``, every expanded scene passes the scene loader too."""
    from preprocess.volume import check_regular_file

    path = Path(path)
    check_regular_file(path, "<file>", "sweep file")
    try:
        text = path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError) as exc:
        raise InputError(path, "<file>", f"sweep file cannot be read as UTF-8 text: {exc}") from None
    data = load_yaml(path, text)
    if not isinstance(data, dict):
        raise InputError(path, "<top>", "a sweep is a mapping with base:, parameters: (and name:, reference:, "
                         f"report:), got {short_repr(data)}")
    for k in data:
        if k not in TOP_KEYS:
            raise InputError(path, short_text(k), f"unknown key (allowed: {', '.join(TOP_KEYS)})")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not _SAFE_NAME.match(name) or name in (".", ".."):
        raise InputError(path, "name", f"must be a plain name of letters, digits and . _ + - (it names a folder "
                         f"and make targets), got {short_repr(name)}")
    base = _base_scene(path, data)
    base_raw = _base_raw(path, base)
    parameters = _parameters(path, data.get("parameters"), base_raw)
    cases = _expand(path, parameters)
    sweep = Sweep(name=name, path=path, base=base, base_raw=base_raw, parameters=parameters, cases=cases,
                  reference=_reference(path, data.get("reference"), parameters, cases),
                  plot=_plot(path, data.get("report"), parameters, base_raw))
    if validate:
        check_scenes(sweep)
    return sweep


def _base_scene(path: Path, data: dict) -> Path:
    from preprocess.volume import check_regular_file

    base = data.get("base")
    if not isinstance(base, str) or not base.strip():
        raise InputError(path, "base", f"must name the base scene file (relative to the sweep file), got "
                         f"{short_repr(base)}")
    base_path = Path(base) if Path(base).is_absolute() else path.parent / base
    try:
        check_regular_file(base_path, "base", "base scene")
    except InputError as exc:  # named in the sweep file, where the mistake is
        raise InputError(path, "base", f"{exc.message}: {short_text(base_path, 160)}") from None
    return base_path


def _base_raw(path: Path, base: Path) -> dict:
    try:
        raw = load_yaml(base, base.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, OSError) as exc:
        raise InputError(base, "<file>", f"base scene cannot be read as UTF-8 text: {exc}") from None
    if not isinstance(raw, dict):
        raise InputError(path, "base", f"{short_text(base)} is not a scene (a mapping of sections)")
    return raw


def _parameters(path: Path, raw, base_raw: dict) -> tuple[Parameter, ...]:
    if not isinstance(raw, dict) or not raw:
        raise InputError(path, "parameters", "give at least one parameter: a key path into the scene and its "
                         f"values, e.g. materials.1.E: [1.0e6, 1.0e7], got {short_repr(raw)}")
    found = []
    for key, spec in raw.items():
        where = f"parameters.{short_text(key)}"
        if not isinstance(key, str) or not key.strip():
            raise InputError(path, where, "a parameter is a key path into the scene, e.g. solver.tolerance")
        scene_path = _scene_path(path, where, key, base_raw)
        found.append((key, scene_path, *_values(path, where, spec)))
    paths = [p for _, p, *_ in found]
    for i, a in enumerate(paths):
        for b in paths[:i]:
            if a[:len(b)] == b or b[:len(a)] == a:
                raise InputError(path, f"parameters.{found[i][0]}", "overlaps parameter "
                                 f"{'.'.join(map(str, b))}: vary a key or what is inside it, not both")
    labels = _labels([p for _, p, *_ in found])
    return tuple(Parameter(key=k, path=p, values=v, label=label, log_scale=log)
                 for (k, p, v, log), label in zip(found, labels, strict=True))


def _scene_path(path: Path, where: str, key: str, base_raw: dict) -> tuple:
    """The scene keys a key path walks; every part but the last must exist in the base scene."""
    parts = key.split(".")
    if any(not part for part in parts):
        raise InputError(path, where, "a key path is keys joined by '.', e.g. materials.1.E")
    if parts[0] == "name":
        raise InputError(path, where, "a case's scene is named after the sweep and the case; vary something else")
    out, node = [], base_raw
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        so_far = ".".join(parts[:i + 1])
        if isinstance(node, dict):
            if part in node:
                k = part
            elif part.lstrip("-").isdigit() and int(part) in node:  # a label: YAML reads `2:` as the int 2
                k = int(part)
            elif last:
                k = int(part) if part.lstrip("-").isdigit() and any(isinstance(x, int) for x in node) else part
            else:
                raise InputError(path, where, f"{so_far} is not in the base scene (it has: "
                                 f"{short_text(', '.join(map(str, node)) or 'nothing', 120)})")
        elif isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise InputError(path, where, f"{'.'.join(parts[:i])} is a list of {len(node)} in the base scene: "
                                 f"{part!r} is not an index of it")
            k = int(part)
        else:
            raise InputError(path, where, f"{'.'.join(parts[:i])} is {short_repr(node)} in the base scene, "
                             "not a section with keys")
        out.append(k)
        node = node[k] if not last and (isinstance(node, list) or k in node) else None
    return tuple(out)


def _values(path: Path, where: str, spec) -> tuple[tuple, bool]:
    """(values, log_scale) of one parameter: a list, a range or a glob."""
    if isinstance(spec, list):
        if not spec:
            raise InputError(path, where, "an empty list: give at least one value")
        values = tuple(_number_or_value(v) for v in spec)
        log = False
    elif isinstance(spec, dict) and "glob" in spec:
        values, log = _glob(path, where, spec), False
    elif isinstance(spec, dict) and ("range" in spec or "start" in spec):
        values, log = _range(path, where, spec)
    else:
        raise InputError(path, where, "must be a list of values, a range ({range: [a, b], num: N, scale: "
                         "linear|log} or {start, stop, step|num}) or {glob: PATTERN}, got " + short_repr(spec))
    if len(values) > MAX_VALUES:
        raise InputError(path, where, f"{len(values)} values, over the {MAX_VALUES} a parameter may have")
    seen = {}
    for i, v in enumerate(values):
        canonical = _canonical(v)
        if canonical in seen:
            raise InputError(path, where, f"value {short_repr(v)} is given twice (values {seen[canonical]} and {i})")
        seen[canonical] = i
    return values, log


def _glob(path: Path, where: str, spec: dict) -> tuple:
    if set(spec) != {"glob"} or not isinstance(spec["glob"], str) or not spec["glob"].strip():
        raise InputError(path, where, f"a glob is {{glob: PATTERN}} (files relative to the sweep file), got "
                         f"{short_repr(spec)}")
    pattern = spec["glob"]
    root = path.parent
    found = sorted(p for p in globbing.glob(pattern, root_dir=root, recursive=True)
                   if (Path(pattern).is_absolute() and Path(p).is_file()) or (root / p).is_file())
    if not found:
        raise InputError(path, where, f"glob {short_repr(pattern)} matches no file (relative to "
                         f"{short_text(root.resolve(), 120)})")
    return tuple(found)


def _range(path: Path, where: str, spec: dict) -> tuple[tuple, bool]:
    def number(k):
        v = _number_or_value(spec.get(k))
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InputError(path, f"{where}.{k}", f"must be a finite number, got {short_repr(spec.get(k))}")
        return v

    def count(k):
        v = spec.get(k)
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_VALUES:
            raise InputError(path, f"{where}.{k}", f"must be a whole number of values, 1 to {MAX_VALUES}, got "
                             f"{short_repr(v)}")
        return v

    if "range" in spec:
        unknown = set(spec) - {"range", "num", "scale"}
        if unknown:
            raise InputError(path, f"{where}.{sorted(map(str, unknown))[0]}", "unknown key of a range (allowed: "
                             "range, num, scale)")
        ends = spec["range"]
        if not isinstance(ends, list) or len(ends) != 2:
            raise InputError(path, f"{where}.range", f"must be [start, stop], got {short_repr(ends)}")
        start, stop = (_number_at(path, f"{where}.range", e) for e in ends)
        if "num" not in spec:
            raise InputError(path, f"{where}.num", "missing: how many values, stop included")
        num = count("num")
        scale = spec.get("scale", "linear")
        if scale not in ("linear", "log"):
            raise InputError(path, f"{where}.scale", f"must be linear or log, got {short_repr(scale)}")
    else:
        unknown = set(spec) - {"start", "stop", "step", "num"}
        if unknown:
            raise InputError(path, f"{where}.{sorted(map(str, unknown))[0]}", "unknown key of a range (allowed: "
                             "start, stop and step or num)")
        if "stop" not in spec:
            raise InputError(path, f"{where}.stop", "missing: where the range ends (included)")
        start, stop, scale = number("start"), number("stop"), "linear"
        if ("step" in spec) == ("num" in spec):
            raise InputError(path, where, "give step or num (how many values, stop included), not both or neither")
        if "step" in spec:
            step = number("step")
            if step == 0 or (stop - start) * step < 0:
                raise InputError(path, f"{where}.step", f"{step:g} never gets from {start:g} to {stop:g}")
            span = (stop - start) / step
            if span + 1 > MAX_VALUES:
                raise InputError(path, f"{where}.step", f"{span + 1:.4g} values, over the {MAX_VALUES} a parameter "
                                 "may have")
            n = int(math.floor(span + 1e-9)) + 1
            whole = all(isinstance(x, int) for x in (start, stop, step))
            return tuple(start + i * step if whole else _round(start + i * step) for i in range(n)), False
        num = count("num")
    if num == 1 and start != stop:
        raise InputError(path, f"{where}.num", f"1 value cannot span {start:g} to {stop:g}: give num >= 2")
    if scale == "log":
        if start <= 0 or stop <= 0:
            raise InputError(path, f"{where}.range", f"a log range needs positive ends, got {start:g}, {stop:g}")
        lo, hi = math.log10(start), math.log10(stop)
        raw = [10 ** (lo + (hi - lo) * i / (num - 1)) if num > 1 else start for i in range(num)]
    else:
        raw = [start + (stop - start) * i / (num - 1) if num > 1 else start for i in range(num)]
    values = [_round(v) for v in raw]
    if isinstance(start, int) and isinstance(stop, int) and all(float(v).is_integer() for v in values):
        values = [int(v) for v in values]  # an integer key (mesh.max_level) takes only integers
    return tuple(values), scale == "log"


def _number_at(path: Path, where: str, v) -> float:
    v = _number_or_value(v)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise InputError(path, where, f"must be finite numbers, got {short_repr(v)}")
    return v


def _round(v: float) -> float:
    """12 significant digits: 10 ** -5 is 1e-05, not 1.0000000000000001e-05, in ids and scene files alike."""
    return float(f"{v:.12g}")


def _number_or_value(v):
    if isinstance(v, str) and _NUMBER.match(v.strip()):
        text = v.strip()
        return int(text) if re.fullmatch(r"[-+]?\d+", text) else float(text)
    return v


def _canonical(v) -> str:
    return json.dumps(v, sort_keys=True, default=str)


def _labels(paths: list[tuple]) -> list[str]:
    """Per parameter, the shortest tail of its key path that no other parameter's path ends with."""
    out = []
    for p in paths:
        for n in range(1, len(p) + 1):
            tail = p[-n:]
            if all(q[-n:] != tail for q in paths if q is not p) or n == len(p):
                out.append(_safe("_".join(map(str, tail))))
                break
    return out


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]", "_", text)


def _value_label(v) -> str:
    """A value as it appears in a case id: 3e7, 1e-6, 0.5, 2, true, a file's stem, else a digest."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v == 0 or 1e-3 <= abs(v) < 1e4:
            return f"{v:.12g}"
        mantissa, exponent = f"{v:.11e}".split("e")
        return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"
    if isinstance(v, str) and v.strip():
        name = Path(v).name.split(".")[0] or Path(v).name
        return _safe(name)[:40]
    return "v" + hashlib.sha256(_canonical(v).encode()).hexdigest()[:6]


def _expand(path: Path, parameters: tuple[Parameter, ...]) -> tuple[Case, ...]:
    total = math.prod(len(p.values) for p in parameters)
    if total > MAX_CASES:
        raise InputError(path, "parameters", f"{total} cases, over the {MAX_CASES} a sweep may have")
    labels = []
    for p in parameters:
        shown = [_value_label(v) for v in p.values]
        for i, s in enumerate(shown):  # two values one label (a.nii in two folders): both get a digest
            if shown.count(s) > 1:
                shown[i] = f"{s}_{hashlib.sha256(_canonical(p.values[i]).encode()).hexdigest()[:4]}"
        labels.append(shown)
    cases = []
    for index, combo in enumerate(itertools.product(*(range(len(p.values)) for p in parameters))):
        values = tuple((p.key, p.values[i]) for p, i in zip(parameters, combo, strict=True))
        case_id = "-".join(f"{p.label}{labels[j][i]}" for j, (p, i) in enumerate(zip(parameters, combo,
                                                                                      strict=True)))
        if len(case_id) > MAX_ID_CHARS:
            digest = hashlib.sha256(_canonical(values).encode()).hexdigest()[:8]
            case_id = f"{case_id[:MAX_ID_CHARS - 9]}-{digest}"
        if case_id[0] in ".-":
            case_id = f"c{case_id}"
        cases.append(Case(id=case_id, index=index, values=values))
    return tuple(cases)


def _reference(path: Path, raw, parameters: tuple[Parameter, ...], cases: tuple[Case, ...]) -> str | None:
    if raw is None:
        return None
    ids = [c.id for c in cases]
    if isinstance(raw, str):
        if raw not in ids:
            raise InputError(path, "reference", f"no case {short_repr(raw)} (cases: {short_text(', '.join(ids), 160)})")
        return raw
    if not isinstance(raw, dict) or not raw:
        raise InputError(path, "reference", "must be a case id or the parameters of one case ({KEY: VALUE, ...}), "
                         f"got {short_repr(raw)}")
    keys = {p.key for p in parameters}
    for k in raw:
        if k not in keys:
            raise InputError(path, f"reference.{short_text(k)}", f"not a parameter of this sweep (parameters: "
                             f"{', '.join(sorted(keys))})")
    wanted = {k: _number_or_value(v) for k, v in raw.items()}
    matching = [c for c in cases if all(_same(c.parameters[k], v) for k, v in wanted.items())]
    if len(matching) != 1:
        missing = sorted(keys - set(raw))
        raise InputError(path, "reference", f"matches {len(matching)} cases, not one" +
                         (f": also give {', '.join(missing)}" if matching and missing else
                          ": give values the parameters take"))
    return matching[0].id


def _same(a, b) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool) \
            and not isinstance(b, bool):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=0.0) or a == b
    return _canonical(a) == _canonical(b)


def _plot(path: Path, raw, parameters: tuple[Parameter, ...], base_raw: dict) -> PlotSpec:
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise InputError(path, "report", f"must be {{result: ..., against: ...}}, got {short_repr(raw)}")
    for k in raw:
        if k not in ("result", "against"):
            raise InputError(path, f"report.{short_text(k)}", "unknown key (allowed: result, against)")
    result = raw.get("result", "max_displacement_m")
    check_result(path, "report.result", result)
    keys = [p.key for p in parameters]
    numeric = [p.key for p in parameters if all(_is_number(v) for v in p.values)]
    against = raw.get("against", (numeric or keys)[0])
    if against not in keys:
        raise InputError(path, "report.against", f"{short_repr(against)} is not a parameter of this sweep "
                         f"(parameters: {', '.join(keys)})")
    return PlotSpec(result=result, against=against)


def check_result(path, where: str, result) -> None:
    if not isinstance(result, str) or not (result in RESULTS or result.startswith("max_von_mises_pa.")):
        raise InputError(path, where, f"must be one of {', '.join(RESULTS)} or max_von_mises_pa.<material name>, "
                         f"got {short_repr(result)}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_scenes(sweep: Sweep) -> None:
    """Every case's scene through the scene loader (paths made absolute, in a temporary folder), before a file
    is written: a value the scene refuses is an error naming the sweep file, the case and the key."""
    from pipeline.scene import load_scene

    keys = [p.key for p in sweep.parameters]
    with tempfile.TemporaryDirectory(prefix="hexcut-sweep-") as tmp:
        scene_file = Path(tmp) / "scene.yaml"
        for case in sweep.cases:
            scene_file.write_text(scene_text(sweep, case, None), encoding="utf-8")
            try:
                load_scene(scene_file)
            except InputError as exc:
                where = exc.field if exc.path == str(scene_file) else f"{exc.path}: {exc.field}"
                varied = any(exc.field == k or exc.field.startswith(f"{k}.") for k in keys)
                raise InputError(sweep.path, f"case {case.id}: {where}", exc.message +
                                 ("" if varied else f" (in the base scene {sweep.base.name})")) from None


class _NoAliases(yaml.SafeDumper):
    """The strict scene loader refuses anchors and aliases: write every value out."""

    def ignore_aliases(self, data) -> bool:
        return True


def scene_text(sweep: Sweep, case: Case, folder: Path | None) -> str:
    shown = ", ".join(f"{k} = {short_repr(v, 60)}" for k, v in case.values)
    header = (f"# Case {case.id} of sweep {sweep.name}: {shown}.\n"
              f"# Written by `hexcut sweep plan` from {sweep.path.name} (base scene {sweep.base.name}); edit those, "
              "not this file.\n")
    return header + yaml.dump(sweep.scene(case, folder), Dumper=_NoAliases, sort_keys=False,
                              default_flow_style=None, allow_unicode=True, width=120)


# --------------------------------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class Plan:
    folder: Path  #: the sweep's folder
    manifest: Path
    cases_mk: Path
    written: tuple[Path, ...]  #: what this plan changed (nothing: it was up to date)
    left_over: tuple[str, ...]  #: case folders an earlier plan made that this sweep no longer has


def sweep_folder(sweep: Sweep, out: Path | None = None) -> Path:
    return Path(out) if out is not None else Path("runs") / sweep.name


def plan(sweep: Sweep, out: Path | None = None) -> Plan:
    """Write each case's scene.yaml, then manifest.json and cases.mk, each only where its text changed."""
    folder = sweep_folder(sweep, out)
    if not _MAKE_SAFE.match(str(folder)):
        raise InputError(folder, "--out", "make cannot name files in this folder (spaces, ':', '%', '$', '=', '~' "
                         "and the like): give another --out")
    written = []
    for case in sweep.cases:
        target = folder / case.id / "scene.yaml"
        if _write_if_changed(target, scene_text(sweep, case, target.parent)):
            written.append(target)
    manifest = folder / "manifest.json"
    data = {
        "sweep": sweep.name,
        "sweep_file": os.path.relpath(os.path.abspath(sweep.path), os.path.abspath(folder)),
        "base": os.path.relpath(os.path.abspath(sweep.base), os.path.abspath(folder)),
        "parameters": [p.key for p in sweep.parameters],
        "reference": sweep.reference,
        "cases": {c.id: {"index": c.index, "parameters": c.parameters, "scene": f"{c.id}/scene.yaml"}
                  for c in sweep.cases},
    }
    if _write_if_changed(manifest, json.dumps(data, indent=2, default=str) + "\n"):
        written.append(manifest)
    cases_mk = folder / "cases.mk"
    mk = (f"# Written by `hexcut sweep plan {sweep.path.name}`: the cases of sweep {sweep.name}, for `make sweep` "
          "(the Makefile's pattern rule runs each).\n"
          f"SWEEP_DIR := {folder}\n"
          "SWEEP_CASES := \\\n" + " \\\n".join(f"  {c.id}" for c in sweep.cases) + "\n")
    if _write_if_changed(cases_mk, mk):
        written.append(cases_mk)
    ids = {c.id for c in sweep.cases}
    left = tuple(sorted(p.parent.name for p in folder.glob("*/scene.yaml") if p.parent.name not in ids))
    return Plan(folder=folder, manifest=manifest, cases_mk=cases_mk, written=tuple(written), left_over=left)


def _write_if_changed(target: Path, text: str) -> bool:
    """Write ``text`` to ``target`` atomically unless it already holds it (its mtime then stays)."""
    try:
        if target.read_text(encoding="utf-8") == text:
            return False
    except (OSError, UnicodeDecodeError):
        pass
    write_file(target, text.encode("utf-8"))
    return True


def read_manifest(folder: Path) -> dict:
    path = Path(folder) / "manifest.json"
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(path, "<file>", "no manifest: plan the sweep first (hexcut sweep plan SWEEP.yaml)") from None
    except (OSError, ValueError) as exc:
        raise InputError(path, "<file>", f"cannot be read: {exc}") from None


# ------------------------------------------------------------------------------------------------ one case
def run_case(case_dir: Path, gpus: tuple[str, ...] = (), log=print) -> int:
    """``hexcut run <case>/scene.yaml --out <case> --no-progress`` in a child process (with ``--resume`` where a
    stopped run left its partial), on ``gpus[index % len(gpus)]`` if GPUs are given. Returns its exit code;
    a failure leaves ``failed.json`` (exit code, the one-line error), written atomically, and no report.json."""
    case_dir = Path(case_dir)
    manifest = read_manifest(case_dir.parent)
    entry = manifest.get("cases", {}).get(case_dir.name)
    if entry is None:
        raise InputError(case_dir.parent / "manifest.json", "cases", f"no case {short_repr(case_dir.name)}")
    failed, report = case_dir / "failed.json", case_dir / "report.json"
    failed.unlink(missing_ok=True)  # this attempt's outcome replaces the last one's
    report.unlink(missing_ok=True)  # only a run that finishes now may leave one: nothing looks finished that is not
    command = [sys.executable, "-m", "pipeline", "run", str(case_dir / "scene.yaml"), "--out", str(case_dir),
               "--no-progress"]
    if (case_dir / "results.h5.partial").is_file():
        command.append("--resume")  # a run killed mid-way continues from its checkpoint
    env = dict(os.environ)
    repo = str(Path(__file__).resolve().parents[1])  # the child imports this hexcut, wherever it runs
    env["PYTHONPATH"] = os.pathsep.join([repo, *filter(None, [env.get("PYTHONPATH")])])
    where = ""
    if gpus:
        env["CUDA_VISIBLE_DEVICES"] = gpus[int(entry["index"]) % len(gpus)]
        where = f" on GPU {env['CUDA_VISIBLE_DEVICES']}"
    shown = " ".join(["hexcut", *command[3:]])
    log(f"sweep: case {case_dir.name}{where}: {shown}", flush=True)
    error = ""
    proc = subprocess.Popen(command, env=env, stderr=subprocess.PIPE, text=True, errors="replace")
    try:
        for line in proc.stderr:
            sys.stderr.write(line)
            if line.startswith("hexcut:"):
                error = line.strip()
        code = proc.wait()
    except BaseException:  # this wrapper stopped (SIGTERM, Ctrl-C): so does its run, which keeps its checkpoint
        proc.terminate()
        proc.wait()
        raise
    if code != 0 or not report.is_file():
        if code < 0:
            import signal

            error = error or f"killed by {signal.Signals(-code).name}"
        write_json(failed, {"case": case_dir.name, "exit_code": code if code else 1,
                            "error": error or "no report.json was written", "command": shown,
                            "finished": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")})
    return code if code else (0 if report.is_file() else 1)


def parse_gpus(text: str | None) -> tuple[str, ...]:
    return tuple(g for g in re.split(r"[\s,]+", text or "") if g)


def run_with_make(sweep_file: Path, out: Path | None, jobs: int | None, keep_going: bool, gpus: str | None) -> int:
    """``make sweep`` in the checkout this hexcut runs from (make's own parallelism and keep-going)."""
    root = Path(__file__).resolve().parents[1]
    if not (root / "Makefile").is_file():
        raise InputError(root / "Makefile", "<file>", "hexcut sweep run needs the source checkout's Makefile; "
                         "run the cases with Snakemake (workflows/Snakefile) instead")
    command = ["make", "-C", str(root), "--no-print-directory", "sweep", f"SWEEP={Path(sweep_file).resolve()}",
               f"PY={sys.executable}", "-o", ".venv/.installed"]  # this interpreter, not make's venv
    if out is not None:
        command.append(f"SWEEP_OUT={Path(out).resolve()}")
    if gpus:
        command.append(f"GPUS={' '.join(parse_gpus(gpus))}")
    if jobs:
        command.append(f"-j{jobs}")
    if keep_going:
        command.append("-k")
    return subprocess.call(command)


# ------------------------------------------------------------------------------------------------- report
@dataclass(frozen=True)
class Report:
    csv: Path
    markdown: Path
    plot: Path | None  #: None where no case has finished
    rows: tuple[dict, ...]  #: one per case: parameters, results, status


def write_report(sweep: Sweep, out: Path | None = None, result: str | None = None,
                 against: str | None = None) -> Report:
    """The table of every case (``report.csv``, ``report.md``) and a plot of ``result`` against a parameter."""
    folder = sweep_folder(sweep, out)
    spec = PlotSpec(result=result or sweep.plot.result, against=against or sweep.plot.against)
    check_result("hexcut sweep report", "--result", spec.result)
    if spec.against not in [p.key for p in sweep.parameters]:
        raise InputError("hexcut sweep report", "--against", f"{short_repr(spec.against)} is not a parameter of "
                         f"this sweep (parameters: {', '.join(p.key for p in sweep.parameters)})")
    finals = {c.id: _case_result(folder / c.id) for c in sweep.cases}
    reference = finals.get(sweep.reference) if sweep.reference else None
    materials = []
    for r in finals.values():
        materials += [m for m in r.get("von_mises_by_material", {}) if m not in materials]
    rows = []
    for case in sweep.cases:
        r = finals[case.id]
        row = {"case": case.id, "status": r["status"], **case.parameters}
        for k in RESULTS:
            row[k] = r.get(k)
            if k == "max_von_mises_pa":  # then per material
                for m in materials:
                    row[f"max_von_mises_pa.{m}"] = r.get("von_mises_by_material", {}).get(m)
        row["error_vs_reference"] = _error(r, reference, sweep.reference is not None)
        row["exit_code"], row["message"] = r.get("exit_code"), r.get("message", "")
        rows.append(row)
    columns = list(rows[0])
    csv_path, md_path = folder / "report.csv", folder / "report.md"
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _csv_cell(v) for k, v in row.items()})
    write_file(csv_path, buf.getvalue().encode("utf-8"))
    plot_path = folder / f"report_{_safe(spec.result)}_vs_{_safe(sweep_param(sweep, spec.against).label)}.png"
    plotted = _plot_png(plot_path, sweep, rows, spec)
    write_file(md_path, _markdown(sweep, rows, columns, plot_path if plotted else None, spec).encode("utf-8"))
    return Report(csv=csv_path, markdown=md_path, plot=plot_path if plotted else None, rows=tuple(rows))


def sweep_param(sweep: Sweep, key: str) -> Parameter:
    return next(p for p in sweep.parameters if p.key == key)


def _case_result(case_dir: Path) -> dict:
    """A case's status and results: from report.json's summary and results.h5's final output."""
    report, failed, scene = case_dir / "report.json", case_dir / "failed.json", case_dir / "scene.yaml"
    if report.is_file():
        try:
            data = json.loads(report.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            return {"status": "unreadable", "message": f"report.json: {exc}"}
        if scene.is_file() and report.stat().st_mtime < scene.stat().st_mtime:
            return {"status": "out of date", "message": "scene.yaml changed since this run: make sweep runs it again"}
        s = data.get("summary", {})
        out = {"status": "ok", "elements": data.get("problem", {}).get("elements"),
               "max_displacement_m": s.get("max_displacement_m"), "max_von_mises_pa": s.get("max_von_mises_pa"),
               "final_energy_j": (s.get("final_kinetic_energy_j", 0.0) + s.get("final_elastic_energy_j", 0.0)),
               "steps": s.get("steps"), "cg_iterations": s.get("total_cg_iterations"),
               "steps_per_s": s["steps"] / s["total_wall_s"] if s.get("total_wall_s") else None}
        if s.get("failed_steps"):
            first = (s.get("failures") or [{}])[0]
            out["status"] = "steps failed"
            out["message"] = (f"{s['failed_steps']} steps did not converge (first: step {first.get('step')}, "
                              f"{first.get('reason')})")
        elif s.get("coupling_short_steps"):  # converged, to the coupling's approximation in those steps
            out["message"] = (f"{s['coupling_short_steps']} of {s.get('steps')} steps: the hybrid coupling stopped at "
                              "solver.coupling_iterations above solver.coupling_tolerance")
        try:
            out.update(_final_fields(case_dir / "results.h5", data.get("problem", {}).get("materials", [])))
        except (OSError, KeyError) as exc:
            out["message"] = (out.get("message", "") + f" results.h5: {exc}").strip()
        return out
    if failed.is_file():
        try:
            data = json.loads(failed.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            return {"status": "failed", "message": f"failed.json: {exc}"}
        error = re.sub(r"^hexcut: (error: )?", "", str(data.get("error", "")))  # the table says who
        return {"status": "failed", "exit_code": data.get("exit_code"), "message": error}
    partial = (case_dir / "results.h5.partial").is_file()
    return {"status": "stopped" if partial else "not run",
            "message": "stopped mid-run: make sweep continues it from its checkpoint" if partial else ""}


def _final_fields(results: Path, material_names: list) -> dict:
    """The last output of the last topology (a cut run's fields live on its latest copy of the mesh):
    per-material max von Mises, and the displacement and mesh the reference comparison needs."""
    import h5py
    import numpy as np

    from simulate.results import topology_nodes

    with h5py.File(results, "r") as f:
        mesh_nodes = f["mesh/nodes"][()]
        groups = [(mesh_nodes, f["mesh/hexes"][()], f["mesh/material_id"][()], f["fields"])]
        for name in sorted(f["topologies"], key=int) if "topologies" in f else ():
            g = f["topologies"][name]
            groups.append((topology_nodes(g, mesh_nodes), g["hexes"][()], g["material_id"][()], g["fields"]))
        nodes, hexes, material, fields = next(g for g in reversed(groups) if g[3]["step"].shape[0])
        u = fields["displacement"][-1].astype(np.float64)
        vm = fields["von_mises"][-1].astype(np.float64)
    by_material = {}
    for m in np.unique(material):
        name = material_names[m] if 0 <= m < len(material_names) else f"material{m}"
        by_material[str(name)] = float(vm[material == m].max())
    return {"von_mises_by_material": by_material, "_nodes": nodes, "_hexes": hexes, "_u": u}


def _error(case: dict, reference: dict | None, named: bool):
    """Relative L2 of the final displacement against the reference case's (the same mesh only), else 'n/a'."""
    import numpy as np

    if not named or reference is None or "_u" not in case or "_u" not in reference:
        return "n/a"
    same = (case["_nodes"].shape == reference["_nodes"].shape and case["_hexes"].shape == reference["_hexes"].shape
            and np.array_equal(case["_nodes"], reference["_nodes"]) and np.array_equal(case["_hexes"],
                                                                                       reference["_hexes"]))
    norm = float(np.linalg.norm(reference["_u"]))
    if not same or norm == 0.0:
        return "n/a"
    return float(np.linalg.norm(case["_u"] - reference["_u"]) / norm)


def _csv_cell(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (dict, list)):
        return _canonical(v)
    return v


def _md_cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (dict, list)):
        return short_text(_canonical(v), 40)
    return str(v).replace("|", "\\|")


def _markdown(sweep: Sweep, rows: list[dict], columns: list[str], plot: Path | None, spec: PlotSpec) -> str:
    counts = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    lines = [f"# Sweep {sweep.name}", "",
             f"{len(rows)} cases of {sweep.base.name} ({', '.join(f'{n} {s}' for s, n in counts.items())}), "
             f"from {sweep.path.name}.", ""]
    if sweep.reference:
        lines += [f"error_vs_reference: relative L2 norm of the final displacement against case {sweep.reference} "
                  "(n/a: another mesh, or no result), from the fields as results.h5 stores them (float32 under "
                  "precision: float32).", ""]
    lines += ["max_von_mises_pa, max_displacement_m: at the last output; final_energy_j: kinetic + elastic at the "
              "last step; cg_iterations: the run's total.", ""]
    if plot is not None:
        lines += [f"![{spec.result} against {spec.against}]({plot.name})", ""]
    lines += ["| " + " | ".join(columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(_md_cell(r[c]) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _plot_png(target: Path, sweep: Sweep, rows: list[dict], spec: PlotSpec) -> bool:
    """``spec.result`` against ``spec.against``, one line per combination of the other parameters."""
    points = [r for r in rows if r["status"] in ("ok", "steps failed") and _is_number(r.get(spec.result))]
    if not points:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    param = sweep_param(sweep, spec.against)
    others = [p for p in sweep.parameters if p.key != spec.against]
    numeric = all(_is_number(v) for v in param.values)
    position = {_canonical(v): i for i, v in enumerate(param.values)}
    lines: dict[tuple, list] = {}
    for r in points:
        group = tuple((p.label, _value_label(r[p.key])) for p in others)
        x = r[spec.against] if numeric else position[_canonical(r[spec.against])]
        lines.setdefault(group, []).append((x, r[spec.result]))
    fig, ax = plt.subplots(figsize=(7, 4.5), dpi=120)
    for group, xy in lines.items():
        xy.sort()
        ax.plot([p[0] for p in xy], [p[1] for p in xy], marker="o",
                label=", ".join(f"{k} {v}" for k, v in group) or None)
    if numeric:
        positive = [v for v in param.values if v > 0]
        if param.log_scale or (len(positive) == len(param.values) and max(positive) >= 10 * min(positive)):
            ax.set_xscale("log")
    else:
        ax.set_xticks(range(len(param.values)), [_value_label(v) for v in param.values], rotation=30)
    ys = [p[1] for xy in lines.values() for p in xy]
    if all(y > 0 for y in ys) and max(ys) >= 1e3 * min(ys):
        ax.set_yscale("log")
    ax.set_xlabel(spec.against)
    ax.set_ylabel(spec.result)
    ax.set_title(f"sweep {sweep.name}: {spec.result} against {spec.against}")
    ax.grid(True, alpha=0.3)
    if any(group for group in lines):
        ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_file(target) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return True


# ------------------------------------------------------------------------------------------------ the CLI
def plan_command(sweep_file: Path, out: Path | None, print_cases_mk: bool = False) -> Plan:
    sweep = load_sweep(sweep_file)
    result = plan(sweep, out)
    what = (f"{len(result.written)} file(s) written" if result.written else "up to date: nothing written")
    message = f"sweep {sweep.name}: {len(sweep.cases)} cases, {what} -> {result.manifest}"
    if result.left_over:
        message += (f"; {len(result.left_over)} case folder(s) of an earlier plan are not in this sweep (left as "
                    f"they are: {', '.join(result.left_over[:3])}{' ...' if len(result.left_over) > 3 else ''})")
    # make reads the path of cases.mk from stdout: the summary goes to stderr then
    print(message, file=sys.stderr if print_cases_mk else sys.stdout)
    if print_cases_mk:
        print(result.cases_mk)
    return result


def report_command(sweep_file: Path, out: Path | None, result: str | None, against: str | None) -> Report:
    sweep = load_sweep(sweep_file, validate=False)  # the report reads results; the scenes were checked at plan
    report = write_report(sweep, out, result, against)
    counts = {}
    for r in report.rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    print(f"sweep {sweep.name}: {', '.join(f'{n} {s}' for s, n in counts.items())} -> {report.csv}, "
          f"{report.markdown}" + (f", {report.plot}" if report.plot else " (no finished case to plot)"))
    return report


