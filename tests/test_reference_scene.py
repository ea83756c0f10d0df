"""workflows/scenes/reference.yaml shows every scene key set to the default the loader really uses (issue 12).

Two ways:

- **defaults**: for every key reference.yaml sets (leaves of its mappings, lists whole), a minimal scene with
  that one key added at reference.yaml's value loads to the same Scene as the minimal scene without it. So the
  value shown is what the loader uses when the key is left out, whichever place the default lives in (a
  dataclass field or a literal in a parse function): change a default in the code only and this fails. Keys
  without a fixed default are skipped by name with the reason; reference.yaml's comment on them must say so
  (``default: ...`` for a derived one, ``example`` or ``required`` for one that has none).
- **every key documented**: every key set the loader's ``_Section.allow`` accepts (recorded while loading
  reference.yaml and one scene that reaches every preprocessing operation and a refine box; the source's
  ``.allow({...})`` calls are read to be sure none was missed) appears in reference.yaml, as a key of that
  section, or as ``KEY:`` in that section's comments where the key is an alternative to one shown
  (``volume.path``, ``solver.t_end``) or belongs to list entries and operations.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import re
from pathlib import Path

import pytest
import yaml

from pipeline import scene as scene_module
from pipeline.scene import InitialSpec, MeshSpec, OutputSpec, load_scene
from preprocess import label_table
from preprocess import operations as ops
from simulate.settings import SolverSettings

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "workflows" / "scenes" / "reference.yaml"
TEXT = REFERENCE.read_text(encoding="utf-8")
DATA = yaml.safe_load(TEXT)

#: the least a scene must say (reference.yaml's own volume and material, so nothing else differs)
MINIMAL = {
    "volume": {"phantom": "block", "spacing": [0.01, 0.01, 0.01]},
    "materials": {1: {"name": "tissue", "E": 5.0e5, "nu": 0.45, "density": 1050.0}},
}

#: keys whose default is derived from something else: reference.yaml's comment on them says "default:"
DERIVED = {
    "name": "the scene file's name (checked: reference.yaml says reference)",
    "volume.size": "the phantom's own size",
    "volume.origin": "the file's origin, else 0",
    "volume.direction": "the file's axes, else identity",
    "volume.unit": "the unit the file declares, else m",
}
#: keys with no default (required, or absent unless given): their comment says "example" or "required"
EXAMPLES = {
    "volume.phantom": "required: one of phantom or path",
    "volume.spacing": "required for phantoms and .npy/.npz, the file's otherwise",
    "materials": "required",
    "boundary": "none unless given (nothing held)",
    "loads": "none unless given (no load)",
    "blades": "none unless given (no blade)",
}
#: keys reference.yaml shows only in a comment, as the alternative to the key it shows
ALTERNATIVES = {"volume.path": "volume.phantom", "solver.t_end": "solver.steps"}


def _leaves(data: dict, prefix: str = "") -> list[tuple[str, object]]:
    out = []
    for k, v in data.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key not in EXAMPLES:
            out.extend(_leaves(v, f"{key}."))
        else:
            out.append((key, v))
    return out


LEAVES = _leaves(DATA)


def _with(key: str, value) -> dict:
    data = copy.deepcopy(MINIMAL)
    *outer, last = key.split(".")
    d = data
    for k in outer:
        d = d.setdefault(k, {})
    d[last] = copy.deepcopy(value)
    return data


def _load(tmp_path: Path, data: dict, name: str = "scene"):
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_scene(path)


def _meaning(scene) -> dict:
    """The loaded scene less what only records the text (its text, parsed YAML and file path)."""
    return {f.name: getattr(scene, f.name) for f in dataclasses.fields(scene) if f.name not in ("text", "raw", "path")}


def _difference(default, shown):
    """(default, shown), or for dataclasses only the fields that differ."""
    if dataclasses.is_dataclass(default) and type(default) is type(shown):
        return {
            f.name: (getattr(default, f.name), getattr(shown, f.name))
            for f in dataclasses.fields(default)
            if getattr(default, f.name) != getattr(shown, f.name)
        }
    return default, shown


def _param(key, value):
    reason = DERIVED.get(key) or EXAMPLES.get(key)
    if reason is not None:
        return pytest.param(key, value, id=key, marks=pytest.mark.skip(reason=f"{key}: no fixed default ({reason})"))
    return pytest.param(key, value, id=key)


@pytest.mark.parametrize("key, value", [_param(k, v) for k, v in LEAVES])
def test_the_value_reference_yaml_shows_is_the_loaders_default(key, value, tmp_path):
    bare = _meaning(_load(tmp_path, MINIMAL, "bare"))
    given = _meaning(_load(tmp_path, _with(key, value), "bare"))
    differ = {k: _difference(bare[k], given[k]) for k in bare if bare[k] != given[k]}
    assert not differ, f"reference.yaml shows {key}: {value!r}, but the default differs ((default, shown)): {differ}"


def test_the_minimal_scene_takes_the_dataclass_defaults(tmp_path):
    """The parse functions pass their own defaults; they agree with the dataclasses' (one default, not two)."""
    s = _load(tmp_path, MINIMAL)
    assert s.mesh == MeshSpec()
    assert s.output == OutputSpec()
    assert s.initial == InitialSpec()
    assert s.solver == SolverSettings()


def _line_of(key: str) -> str:
    """The line of reference.yaml that sets ``key`` (dotted), with the comment lines that continue it."""
    lines = TEXT.splitlines()
    indent, start = -1, 0
    for part in key.split("."):
        pattern = re.compile(rf"^( *){re.escape(part)}:")
        for i in range(start, len(lines)):
            m = pattern.match(lines[i])
            if m and len(m.group(1)) > indent:
                indent, start = len(m.group(1)), i
                break
        else:
            raise AssertionError(f"{key}: not found in reference.yaml")
    block = [lines[start]]
    for line in lines[start + 1 :]:
        if not line.lstrip().startswith("#") or line.startswith("#"):
            break
        block.append(line)
    return "\n".join(block)


def test_reference_yaml_says_which_keys_have_no_fixed_default():
    assert DATA["name"] == REFERENCE.stem  # the derived default, which the name shown equals
    shown = {k for k, _ in LEAVES}
    for key in DERIVED:
        assert key in shown, f"{key}: listed as derived but not in reference.yaml"
        assert "default:" in _line_of(key), f"{key}: its comment must say how the default is derived"
    for key in EXAMPLES:
        assert key in shown, f"{key}: listed as an example but not in reference.yaml"
        line = _line_of(key)
        assert "example" in line or "required" in line, f"{key}: its comment must say it is an example"


# ------------------------------------------------------------------------------------- every key documented

#: one entry per preprocessing operation, so that loading reaches each operation's allow() (a new
#: operation needs an entry here: the test says so)
OPERATIONS = {
    "merge": {"labels": [2], "into": 1},
    "drop": {"labels": [2]},
    "remove_islands": {"min_voxels": 1},
    "fill_holes": {},
    "open": {},
    "close": {},
    "crop": {},
    "resample": {"spacing": 0.02},
    "keep": {"largest": 1},
    "remove_unheld": {},
}


def _coverage_scene() -> dict:
    data = copy.deepcopy(DATA)
    data["mesh"]["refine"] = [{"box": [[0, 0, 0], [0.01, 0.01, 0.01]]}]
    data["preprocess"] = [{name: params} for name, params in OPERATIONS.items()]
    return data


def _recorded_allow_sets(tmp_path, monkeypatch) -> dict[frozenset, set[str]]:
    """{allowed keys: the section paths (indices dropped) that allowed them} while the loader ran."""
    seen: dict[frozenset, set[str]] = {}
    original = scene_module._Section.allow

    def record(self, keys):
        seen.setdefault(frozenset(keys), set()).add(re.sub(r"\[\d+\]", "[]", self.where))
        return original(self, keys)

    monkeypatch.setattr(scene_module._Section, "allow", record)
    load_scene(REFERENCE)
    _load(tmp_path, _coverage_scene(), "coverage")
    return seen


def _allow_sets_in_the_source() -> set[frozenset]:
    tree = ast.parse(Path(scene_module.__file__).read_text(encoding="utf-8"))
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "allow":
            arg = node.args[0]
            if isinstance(arg, ast.Name):
                out.add(frozenset(getattr(scene_module, arg.id)))
            else:
                out.add(frozenset(ast.literal_eval(arg)))
    return out


def _section_text(where: str) -> str:
    """reference.yaml's lines for a section path (``solver``, ``boundary.fixed[]``), comments included."""
    if not where:
        return TEXT
    return _line_block(where.replace("[]", ""))


def _line_block(key: str) -> str:
    lines = TEXT.splitlines()
    head = _line_of(key).splitlines()[0]
    start = lines.index(head)
    indent = len(head) - len(head.lstrip())
    block = [head]
    for line in lines[start + 1 :]:
        stripped = line.lstrip()
        if stripped and not stripped.startswith("#") and len(line) - len(stripped) <= indent:
            break
        block.append(line)
    return "\n".join(block)


def _documented(where: str, key: str) -> bool:
    path = where.replace("[]", "")
    if where.startswith("preprocess[]."):  # an operation: its comment line, or a note for all of them
        name = where.split(".", 1)[1]
        block = _line_block("preprocess").splitlines()
        own = [ln for ln in block if re.match(rf"#\s+- {re.escape(name)}\b", ln)]
        assert own, f"preprocess operation {name!r} has no '#  - {name}: ...' line in reference.yaml"
        notes = [ln for ln in block if not re.match(r"#\s+- ", ln)]
        return any(f"{key}:" in ln for ln in own + notes)
    if where.startswith("materials."):  # an inline material
        return any(f"{key}" in fields for fields in DATA["materials"].values() if isinstance(fields, dict))
    node = DATA
    for part in path.split(".") if path else []:
        node = node.get(part) if isinstance(node, dict) else None
    if isinstance(node, dict) and key in node:
        return True
    if isinstance(node, list) and any(isinstance(e, dict) and key in e for e in node):
        return True
    dotted = f"{path}.{key}" if path else key
    text = _section_text(where)
    comments = "\n".join(ln.split("#", 1)[1] for ln in text.splitlines() if "#" in ln)
    if "[]" in where or dotted in ALTERNATIVES or path.split(".")[0] in EXAMPLES:  # entries, examples
        return re.search(rf"\b{re.escape(key)}:", comments) is not None
    return False


def test_every_key_the_loader_accepts_is_in_reference_yaml(tmp_path, monkeypatch):
    recorded = _recorded_allow_sets(tmp_path, monkeypatch)
    missed = _allow_sets_in_the_source() - set(recorded)
    assert not missed, (
        f"allow() sets in pipeline/scene.py that no scene here reached: {sorted(map(sorted, missed))}; "
        "extend _coverage_scene (a new operation goes into OPERATIONS)"
    )
    assert set(OPERATIONS) == set(ops.OPERATION_NAMES), "OPERATIONS must hold one entry per preprocessing operation"
    undocumented = []
    for keys, places in recorded.items():
        for where in sorted(places):
            undocumented += [f"{where}.{k}" if where else k for k in sorted(keys) if not _documented(where, k)]
    assert not undocumented, f"keys the loader accepts that reference.yaml does not show: {undocumented}"


def test_the_label_table_columns_are_in_reference_yaml():
    line = _line_block("materials")
    assert f"columns {','.join(label_table.COLUMNS)}" in line, line


def test_alternatives_are_alternatives():
    """What ALTERNATIVES lets stand in a comment is not a key reference.yaml could also show."""
    for alt, shown in ALTERNATIVES.items():
        assert alt.rsplit(".", 1)[1] not in DATA[alt.split(".")[0]], alt
        assert shown.rsplit(".", 1)[1] in DATA[shown.split(".")[0]], shown


@pytest.mark.parametrize("key, value", [("volume.path", "vol.npy"), ("solver.t_end", 0.3)])
def test_an_alternative_and_the_key_it_replaces_cannot_both_be_given(key, value, tmp_path):
    from pipeline.errors import InputError

    shown = ALTERNATIVES[key]
    data = _with(shown, dict(LEAVES)[shown])
    section, name = key.split(".")
    data[section][name] = value
    with pytest.raises(InputError, match=r"exactly one of 'path'|steps or t_end, not both"):
        _load(tmp_path, data)


def test_rediscretised_coarse_operators_refuse_smoothed_prolongations_at_load(tmp_path):
    from pipeline.errors import InputError

    data = _with("solver.multigrid_coarse", "rediscretised")
    assert _load(tmp_path, data).solver.multigrid_coarse == "rediscretised"
    data["solver"]["multigrid_smoothing"] = "on"
    with pytest.raises(InputError, match=r"solver\.multigrid_coarse: smoothed prolongations need Galerkin"):
        _load(tmp_path, data)


@pytest.mark.parametrize("other, value", [("preconditioner", "jacobi"), ("multigrid_coarse", "rediscretised"),
                                          ("multigrid_smoothing", "on")])
def test_crack_smoothing_is_refused_where_there_is_no_crack_transfer_to_smooth(other, value, tmp_path):
    """solver.crack_smoothing smooths the geometric multigrid's fine transfer at a crack: with another
    preconditioner, rediscretised coarse operators, or a transfer smoothed everywhere it would do nothing."""
    from pipeline.errors import InputError

    data = _with("solver.crack_smoothing", 2)
    assert _load(tmp_path, data).solver.crack_smoothing == 2
    data["solver"][other] = value
    with pytest.raises(InputError, match=r"solver\.crack_smoothing: smooths the geometric multigrid"):
        _load(tmp_path, data)
