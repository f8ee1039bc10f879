"""Reading one table of a scenario file: typed getters whose errors name the file, the key and what was expected.

:class:`Table` wraps a parsed TOML table: each getter checks one key (its type, its
range, its choices) and records it as seen; :meth:`Table.finish` then rejects any key
that was not read, by name, listing the keys that are known there.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable
from typing import Any

from fdi.errors import ScenarioError, listed, shown

__all__ = ["Table"]

#: A TOML bare key, maybe indexed (``edges[0]``); any other is shown quoted (``controller."": unknown key``).
_BARE = re.compile(r"[A-Za-z0-9_-]+(\[\d+\])*")


class Table:
    """A TOML table being read: typed getters, and unknown keys rejected at the end."""

    def __init__(self, data: Any, where: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(f"{source}: {where or 'top level'}: expected a table, got {shown(data)}")
        self.data: dict[str, Any] = data
        self.where = where
        self.source = source
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        """The dotted key of ``name`` in this table, quoted as TOML quotes it when it is not a bare key."""
        bare = name if _BARE.fullmatch(name) else json.dumps(name)
        return f"{self.where}.{bare}" if self.where else bare

    def fail(self, name: str, expected: str, value: Any) -> ScenarioError:
        return ScenarioError(f"{self.source}: {self.key(name)}: expected {expected}, got {shown(value)}")

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str) -> Any:
        self.seen.add(name)
        return self.data.get(name)

    def number(
        self,
        name: str,
        default: float | None = None,
        *,
        minimum: float | None = 0.0,
        strict: bool = False,
        maximum: float | None = None,
    ) -> float:
        self.seen.add(name)
        if name not in self.data:
            if default is None:
                raise ScenarioError(f"{self.source}: {self.key(name)}: required key is missing")
            return default
        v = self.data[name]
        bound = ""
        if minimum is not None:
            bound = f" > {minimum:g}" if strict else f" >= {minimum:g}"
        if maximum is not None:
            bound += f" and <= {maximum:g}"
        if isinstance(v, bool) or not isinstance(v, int | float) or math.isnan(v):
            raise self.fail(name, f"a number{bound}", v)
        if minimum is not None and (v < minimum or (strict and v == minimum)):
            raise self.fail(name, f"a number{bound}", v)
        if maximum is not None and v > maximum:
            raise self.fail(name, f"a number{bound}", v)
        return float(v)

    def boolean(self, name: str, default: bool) -> bool:
        self.seen.add(name)
        value = self.data.get(name, default)
        if not isinstance(value, bool):
            raise self.fail(name, "true or false", value)
        return value

    def integer(self, name: str, default: int, *, minimum: int = 0, maximum: int | None = None) -> int:
        self.seen.add(name)
        v = self.data.get(name, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum or (maximum is not None and v > maximum):
            raise self.fail(name, f"an integer >= {minimum}" + (f" and <= {maximum}" if maximum is not None else ""), v)
        return v

    def string(self, name: str, default: str | None = None, *, choices: Iterable[str] | None = None) -> str:
        self.seen.add(name)
        if name not in self.data:
            if default is None:
                raise ScenarioError(f"{self.source}: {self.key(name)}: required key is missing")
            return default
        v = self.data[name]
        options = tuple(choices) if choices is not None else None
        if not isinstance(v, str) or not v or (options is not None and v not in options):
            expected = f"one of {listed([repr(c) for c in options])}" if options else "a non-empty string"
            raise self.fail(name, expected, v)
        return v

    def vector(self, name: str, n: int, default: tuple[float, ...] | None = None) -> tuple[float, ...]:
        self.seen.add(name)
        if name not in self.data:
            if default is None:
                raise ScenarioError(f"{self.source}: {self.key(name)}: required key is missing")
            return default
        v = self.data[name]
        ok = (
            isinstance(v, list)
            and len(v) == n
            and all(isinstance(e, int | float) and not isinstance(e, bool) and math.isfinite(e) for e in v)
        )
        if not ok:
            raise self.fail(name, f"a list of {n} finite numbers", v)
        return tuple(float(e) for e in v)

    def table(self, name: str) -> Table:
        self.seen.add(name)
        return Table(self.data.get(name, {}), self.key(name), self.source)

    def tables(self, name: str) -> list[Table]:
        self.seen.add(name)
        v = self.data.get(name, [])
        if not isinstance(v, list):
            raise self.fail(name, "an array of tables ([[...]])", v)
        return [Table(e, f"{self.key(name)}[{i}]", self.source) for i, e in enumerate(v)]

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            known = ", ".join(sorted(self.seen))
            raise ScenarioError(f"{self.source}: {self.key(unknown[0])}: unknown key (known keys here: {known})")
