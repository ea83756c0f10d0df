"""The one error type for user mistakes: it names the file and the field, and maps to exit code 2."""

from __future__ import annotations

from pathlib import Path


def printable(text) -> str:
    """``text`` with control characters written as escapes (``\\n``, ``\\x1b``): a path or key with a newline
    or a terminal escape sequence in it must not break (or colour) the one-line message."""
    text = str(text)
    return text if text.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class InputError(Exception):
    """Bad input: ``str()`` is one line, ``<file>: <field>: <what is wrong>``."""

    def __init__(self, path: Path | str, field: str, message: str):
        message = " ".join(str(message).split())  # library messages (YAML, VTK) can span lines
        super().__init__(f"{printable(path)}: {printable(field)}: {printable(message)}")
        self.path = str(path)
        self.field = field
        self.message = message
