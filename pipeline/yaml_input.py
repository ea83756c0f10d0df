"""Reading YAML strictly and quoting user values in one-line messages (scene files, label tables, sweeps).

PyYAML's safe loader would keep the last of two duplicate keys silently and expand alias bombs; the loader
here refuses both, and every problem becomes an InputError that names the file and the key path or line.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from pipeline.errors import InputError


#: error messages quote a user value in at most this many characters
QUOTE_LIMIT = 80
#: YAML nesting deeper than this is refused (a scene nests 4 levels; deeper only exhausts the parser's stack)
MAX_YAML_DEPTH = 64


def short_repr(v, limit: int = QUOTE_LIMIT) -> str:
    """``repr(v)`` cut to ``limit`` characters, for quoting a user value in a one-line message."""
    try:
        r = repr(v)
    except (RecursionError, ValueError):  # ValueError: an int beyond the digit limit of int -> str
        r = f"<{type(v).__name__}>"
    return r if len(r) <= limit else f"{r[:limit - 3]}..."


def short_text(text, limit: int = QUOTE_LIMIT) -> str:
    """Text (a key, a path) cut to ``limit`` characters."""
    text = str(text)
    return text if len(text) <= limit else f"{text[:limit - 3]}..."


class _YamlRefused(yaml.MarkedYAMLError):
    """What the strict loader refuses; ``context`` holds the key path (or None), ``problem`` the message."""


class StrictLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing what has no use in a scene and only hides mistakes or exhausts memory:
    anchors and aliases (a billion-laughs alias bomb), duplicate mapping keys at any level (YAML keeps the
    last one silently), nesting beyond MAX_YAML_DEPTH, and integers beyond Python's int digit limit."""

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0
        self._paths: dict[int, str] = {}  # id(node) -> key path, for messages

    def compose_node(self, parent, index):
        event = self.peek_event()
        anchor = getattr(event, "anchor", None)
        if anchor is not None:
            sign = "*" if isinstance(event, yaml.AliasEvent) else "&"
            raise _YamlRefused(None, None, f"YAML anchors and aliases are not allowed (found {sign}"
                               f"{short_text(anchor, 40)}): write the value out", event.start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise _YamlRefused(None, None, f"nested more than {MAX_YAML_DEPTH} levels deep", event.start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        where = self._paths.get(id(node), "")
        seen = {}
        for key_node, value_node in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.get(key)
            except TypeError:  # an unhashable key: the base class says so
                continue
            path = f"{where}.{short_text(key)}" if where else short_text(key)
            if first is not None:
                second = key_node.start_mark
                at = (f"lines {first.line + 1} and {second.line + 1}" if first.line != second.line else
                      f"line {first.line + 1} (columns {first.column + 1} and {second.column + 1})")
                raise _YamlRefused(path, None, f"duplicate key {short_repr(key)} at {at} (YAML would keep only the "
                                   "last: remove one)", second)
            seen[key] = key_node.start_mark
            self._paths[id(value_node)] = path
        return super().construct_mapping(node, deep)

    def construct_sequence(self, node, deep=False):
        where = self._paths.get(id(node), "")
        for i, item in enumerate(node.value):
            self._paths[id(item)] = f"{where}[{i}]"
        return super().construct_sequence(node, deep)

    def construct_yaml_int(self, node):
        try:
            return super().construct_yaml_int(node)
        except ValueError:
            raise _YamlRefused(self._paths.get(id(node)), None, f"an integer of {len(node.value)} characters is "
                               "too long", node.start_mark) from None


StrictLoader.add_constructor("tag:yaml.org,2002:int", StrictLoader.construct_yaml_int)


def load_yaml(path: Path, text: str):
    """Parse ``text`` (the contents of ``path``) with :class:`StrictLoader`; every problem is an InputError."""
    try:
        loader = StrictLoader(text)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except _YamlRefused as exc:
        where = exc.context or f"line {exc.problem_mark.line + 1}"
        raise InputError(path, where, exc.problem) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "<file>"
        problem = getattr(exc, "problem", None) or exc
        context = getattr(exc, "context", None)  # "expected a single document in the stream", ...
        problem = short_text(f"{context}, {problem}" if context and getattr(exc, "problem", None) else problem, 160)
        raise InputError(path, where, f"not valid YAML: {problem}") from None
    except RecursionError:
        raise InputError(path, "<file>", f"nested more than {MAX_YAML_DEPTH} levels deep") from None
    except (ValueError, OverflowError) as exc:  # a constructor's own check (a date such as 2024-02-30)
        raise InputError(path, "<file>", f"not valid YAML: {short_text(exc, 160)}") from None
