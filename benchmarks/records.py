"""The benchmarks' shared record file (benchmarks/results.jsonl): one JSON object per line, appended, in one
schema.

Every record has the COMMON keys, in this order, always present (``None`` where a quantity does not apply
to that benchmark or was not measured):

=================  ========================================================================================
name               str: the benchmark (``bench_step``, ``bench_tolerance``, ``hard_cases``, ``side_by_side``...)
device             ``"cpu"`` or ``"cuda"``: the kind of device that ran it
device_name        str: the card (``NVIDIA H200``) or the CPU model (``/proc/cpuinfo``'s model name)
elements           int or None
dofs               int or None: 3 x nodes (or the benchmark's own count, say its docstring)
steps_per_s        float or None: implicit steps (or solves) per second: 1 / the median time of one
iterations         int, float or None: linear-solver iterations per step or solve (median); hard_cases: the
                   run's total over its load steps (its ``steps`` field)
error              float or None: the error measure the benchmark uses, named by ``error_measure``
error_measure      str or None (a str whenever ``error`` is a number): e.g. ``rel_l2_u_vs_float64_ref``
peak_memory_bytes  int or None: peak device memory (CUDA) or peak resident memory of the process (CPU)
date               str: ISO 8601, UTC (old records: the date alone, as they were written)
commit             str or None: ``git rev-parse --short HEAD``, with ``-dirty`` when tracked files differ
                   from it (``$HEXCUT_COMMIT`` where the tree is no git checkout, e.g. the GPU machine)
command            str or None: the command line that produced the record
=================  ========================================================================================

then the benchmark's own fields. Write records with :func:`record` and :func:`append_records` (which
validates); read them with :func:`load_records`. benchmarks/convert_records.py turned the records written
before this schema into it.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results.jsonl"

COMMON = (
    "name",
    "device",
    "device_name",
    "elements",
    "dofs",
    "steps_per_s",
    "iterations",
    "error",
    "error_measure",
    "peak_memory_bytes",
    "date",
    "commit",
    "command",
)
DEVICES = ("cpu", "cuda")

_INT = "int"
_NUMBER = "number"
_STR = "str"
#: key -> (type, may it be None)
_TYPES = {
    "name": (_STR, False),
    "device": (_STR, False),
    "device_name": (_STR, False),
    "elements": (_INT, True),
    "dofs": (_INT, True),
    "steps_per_s": (_NUMBER, True),
    "iterations": (_NUMBER, True),
    "error": (_NUMBER, True),
    "error_measure": (_STR, True),
    "peak_memory_bytes": (_INT, True),
    "date": (_STR, False),
    "commit": (_STR, True),
    "command": (_STR, True),
}


_AUTO = object()  #: record(commit=...) default: ask git


class RecordError(ValueError):
    """A record that does not fit the schema."""


def _type_ok(value, kind: str) -> bool:
    if isinstance(value, bool):
        return False
    if kind == _INT:
        return isinstance(value, int)
    if kind == _NUMBER:
        return isinstance(value, (int, float)) and math.isfinite(value)
    return isinstance(value, str) and value != ""


def problems(rec) -> list[str]:
    """What is wrong with ``rec`` against the schema (empty: nothing)."""
    if not isinstance(rec, dict):
        return [f"a record is a dict, not {type(rec).__name__}"]
    out = []
    for key in COMMON:
        if key not in rec:
            out.append(f"missing key '{key}'")
            continue
        kind, nullable = _TYPES[key]
        value = rec[key]
        if value is None:
            if not nullable:
                out.append(f"'{key}' is None (it always applies)")
        elif not _type_ok(value, kind):
            out.append(
                f"'{key}' = {value!r} is not a{'n' if kind == _INT else ''} {kind}"
                + (" (finite)" if kind == _NUMBER else "")
            )
    if not out:
        if rec["device"] not in DEVICES:
            out.append(f"'device' = {rec['device']!r} is not one of {DEVICES} (the card goes in 'device_name')")
        if rec["error"] is not None and rec["error_measure"] is None:
            out.append("'error' is given but 'error_measure' (what it measures) is None")
        try:
            datetime.datetime.fromisoformat(rec["date"])
        except ValueError:
            out.append(f"'date' = {rec['date']!r} is not ISO 8601")
    if "bench" in rec or "benchmark" in rec:
        out.append("old key 'bench'/'benchmark' (the benchmark goes in 'name')")
    return out


def validate(rec: dict) -> dict:
    """``rec`` if it fits the schema and is JSON, else RecordError naming every problem."""
    bad = problems(rec)
    if not bad:
        try:
            json.dumps(rec, allow_nan=False)
        except (TypeError, ValueError) as exc:
            bad.append(f"not JSON (no NaN or infinity either): {exc}")
    if bad:
        name = rec.get("name", "?") if isinstance(rec, dict) else "?"
        raise RecordError(f"benchmark record '{name}': " + "; ".join(bad))
    return rec


def plain(value):
    """NumPy scalars and arrays, tuples and Paths as plain JSON values; non-finite floats as None (JSON has
    no NaN: a run that diverged says so in its own fields, e.g. ``failure``)."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()  # numpy scalar or array
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def device_kind(device) -> str:
    """'cpu' or 'cuda' from 'cpu', 'cuda', 'cuda:0' or a Warp device."""
    text = str(getattr(device, "alias", device))
    kind = text.split(":", 1)[0]
    if kind not in DEVICES:
        raise RecordError(f"device {text!r} is neither cpu nor cuda")
    return kind


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else what platform says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown CPU"


def device_model(device) -> str:
    """The card's name for a CUDA device (Warp's), the CPU model for the CPU."""
    if device_kind(device) == "cpu":
        return cpu_model()
    import warp as wp

    return str(wp.get_device(str(getattr(device, "alias", device))).name)


def git_commit() -> str | None:
    """Short hash of HEAD, '-dirty' when tracked files differ from it; $HEXCUT_COMMIT first; None: no git."""
    if os.environ.get("HEXCUT_COMMIT"):
        return os.environ["HEXCUT_COMMIT"]
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE, timeout=10
        )
        if head.returncode != 0 or not head.stdout.strip():
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            cwd=HERE,
            timeout=30,
        )
        return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def command_line(module: str, argv=None) -> str:
    """The command that ran ``module`` with ``argv`` (default sys.argv[1:]), as one would type it."""
    args = list(sys.argv[1:] if argv is None else argv)
    return shlex.join([Path(sys.executable).name, "-m", module, *map(str, args)])


def record(
    name: str,
    *,
    device,
    elements,
    dofs,
    steps_per_s,
    iterations,
    error,
    peak_memory_bytes,
    command,
    error_measure: str | None = None,
    device_name: str | None = None,
    date: str | None = None,
    commit=_AUTO,
    **specific,
) -> dict:
    """One record in the schema: the common keys (every one must be passed, None where it does not
    apply), then the benchmark's own fields ``specific``. ``device`` may be 'cpu', 'cuda', 'cuda:N' or a
    Warp device ('cuda:N' also goes into ``device_id``); ``device_name`` defaults to the device's,
    ``date`` to now (UTC), ``commit`` to :func:`git_commit`. Raises RecordError where a value does not fit."""
    rec = {
        "name": name,
        "device": device_kind(device),
        "device_name": device_name if device_name is not None else device_model(device),
        "elements": elements,
        "dofs": dofs,
        "steps_per_s": steps_per_s,
        "iterations": iterations,
        "error": error,
        "error_measure": error_measure,
        "peak_memory_bytes": peak_memory_bytes,
        "date": date if date is not None else utc_now(),
        "commit": git_commit() if commit is _AUTO else commit,
        "command": command,
    }
    text = str(getattr(device, "alias", device))
    if ":" in text and "device_id" not in specific:
        specific = {"device_id": text, **specific}
    rec = plain(rec)
    for key in ("elements", "dofs", "peak_memory_bytes"):  # an integral float (a median count) is an int
        if isinstance(rec[key], float) and rec[key].is_integer():
            rec[key] = int(rec[key])
    rec.update(plain(specific))
    return validate(rec)


def append_records(path: Path, records) -> None:
    """Append records (each validated first: nothing is written when one does not fit)."""
    records = [validate(r) for r in records]
    with open(path, "a") as f:
        for r in records:
            f.write(json.dumps(r, allow_nan=False) + "\n")


def load_records(path: Path = RESULTS) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
