"""The one error type for user mistakes: it names the file and the field, and maps to exit code 2."""

from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input: ``str()`` is one line, ``<file>: <field>: <what is wrong>``."""

    def __init__(self, path: Path | str, field: str, message: str):
        message = " ".join(str(message).split())  # library messages (YAML, VTK) can span lines
        super().__init__(f"{path}: {field}: {message}")
        self.path = str(path)
        self.field = field
        self.message = message
