"""The benchmarks' shared record file: one JSON object per line, appended (benchmarks/results.jsonl)."""

from __future__ import annotations

import json
from pathlib import Path


def append_records(path: Path, records) -> None:
    with open(path, "a") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
