"""Label tables: which label value is which material, from a CSV or YAML file beside the scene.

CSV (a header row; ``role`` and ``name`` optional; ``label`` a value or a Slicer segment name)::

    label,name,E,nu,density,role
    1,grey matter,1500,0.45,1040,
    2,white matter,2000,0.45,1040,
    3,,,,,void

YAML: the same mapping the scene's inline ``materials:`` takes (``LABEL: {name, E, nu, density}`` or
``LABEL: void``). Rows come back as ``(where, key, fields)`` for the scene loader to validate, with
``where`` naming the row (``row 3``) so errors point into the table file.
"""

from __future__ import annotations

import csv
from pathlib import Path

from pipeline.errors import InputError
from pipeline.yaml_input import short_repr, load_yaml

COLUMNS = ("label", "name", "E", "nu", "density", "role")


def read_label_table(path: Path) -> list[tuple[str, object, object]]:
    from preprocess.volume import check_regular_file

    check_regular_file(path, "materials", "label table file")  # before opening: a FIFO would block for ever
    suffix = path.suffix.lower()
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(path, "<file>", f"label table is not UTF-8 text (byte {exc.start}: "
                         f"{exc.object[exc.start:exc.start + 1]!r}; save it as UTF-8)") from None
    if suffix == ".csv":
        return _csv_rows(path, text)
    if suffix in (".yaml", ".yml"):
        data = load_yaml(path, text)  # duplicate labels, anchors and aliases refused, with line numbers
        if not isinstance(data, dict) or not data:
            raise InputError(path, "<top>", "a YAML label table maps LABEL: {name, E, nu, density} or LABEL: void")
        return [(str(k), k, v) for k, v in data.items()]
    raise InputError(path, "materials", f"label table must be .csv, .yaml or .yml, got {suffix!r}")


def _csv_rows(path: Path, text: str) -> list[tuple[str, object, object]]:

    if not text.strip():
        raise InputError(path, "<file>", f"label table is empty; its first line names the columns: {','.join(COLUMNS)}")
    reader = csv.DictReader(text.splitlines())
    header = [h.strip() for h in (reader.fieldnames or [])]
    if len(header) == 1 and any(sep in header[0] for sep in ";\t|"):
        raise InputError(path, "header", f"one column {short_repr(header[0])}: separate the columns with commas "
                         f"({','.join(COLUMNS)})")
    if "label" not in header:
        raise InputError(path, "header", f"needs a 'label' column; columns are {', '.join(COLUMNS)}")
    unknown = [h for h in header if h not in COLUMNS]
    if unknown:
        raise InputError(path, "header", f"unknown column {short_repr(unknown[0])}; columns are {', '.join(COLUMNS)}")
    try:
        return _rows(path, reader)
    except csv.Error as exc:  # a field beyond csv's size limit, a NUL byte
        raise InputError(path, f"line {reader.line_num}", f"not a valid CSV table: {short_repr(str(exc))}") from None


def _rows(path: Path, reader: csv.DictReader) -> list[tuple[str, object, object]]:

    rows = []
    for n, raw in enumerate(reader, start=2):  # row 1 is the header
        row = {k.strip(): (v or "").strip() for k, v in raw.items() if k is not None}
        if None in raw:
            raise InputError(path, f"row {n}", "more cells than columns")
        if not any(row.values()):
            continue
        key = row.pop("label")
        key = int(key) if key.lstrip("-").isdigit() and len(key) <= 30 else key  # longer: the loader refuses it
        role = row.pop("role", "")
        if role not in ("", "material", "void"):
            raise InputError(path, f"row {n}.role", f"must be material or void, got {short_repr(role)}")
        if role == "void":
            rows.append((f"row {n}", key, "void"))
            continue
        fields = {k: v for k, v in row.items() if v != ""}
        rows.append((f"row {n}", key, fields))
    if not rows:
        raise InputError(path, "<file>", "label table has no rows")
    return rows
