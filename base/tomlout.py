"""Writing scenario documents as TOML: the inverse of ``tomllib.loads`` for what a scenario holds.

A document is a mapping of scalars (bool, int, float, string), lists of them (or of
lists: an adjacency matrix, one row per line), tables of those, and arrays of
tables (``[[robots]]``); a table inside one of those is written inline. Floats keep
their ``repr`` (so a written scenario loads back to the same numbers), and infinite
ones are written as TOML's ``inf``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["dumps", "value"]


def value(v: Any) -> str:
    """One TOML value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        if math.isnan(v):
            raise ValueError("TOML has nan, but a scenario never holds one")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, list | tuple):
        if v and all(isinstance(e, list | tuple) for e in v):  # a matrix: one row per line
            return "[\n" + "".join(f"  {value(row)},\n" for row in v) + "]"
        return "[" + ", ".join(value(e) for e in v) + "]"
    if isinstance(v, Mapping):  # a table inside a table (a robot's ros2 topics): inline
        return "{ " + ", ".join(f"{k} = {value(e)}" for k, e in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _is_array_of_tables(v: Any) -> bool:
    return isinstance(v, list | tuple) and bool(v) and all(isinstance(e, Mapping) for e in v)


def dumps(doc: Mapping[str, Any], header: Iterable[str] = ()) -> str:
    """The TOML text of ``doc``, after ``header`` (each line a ``#`` comment)."""
    lines = [f"# {h}" for h in header]
    lines += [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, Mapping) and not _is_array_of_tables(v)]
    for key, table in doc.items():
        if isinstance(table, Mapping):
            lines.append(f"\n[{key}]")
            lines += [f"{k} = {value(v)}" for k, v in table.items()]
    for key, entries in doc.items():
        if _is_array_of_tables(entries):
            for entry in entries:
                lines.append(f"\n[[{key}]]")
                lines += [f"{k} = {value(v)}" for k, v in entry.items()]
    return "\n".join(lines) + "\n"
