"""The scenario loader over random values and shapes: every document loads or is refused by name, never a traceback.

Hypothesis takes a valid scenario document (the paper's, every key explicit, with links and faults
of each family) and puts a random TOML value at one of its keys (or an unknown key, or drops a key,
or a whole table), then at a second one. :func:`fdi.base.loader.from_dict` must then return a
scenario, or raise :class:`~fdi.errors.ScenarioError` (an :class:`~fdi.errors.FdiError`) whose message
names the key at fault; any other exception is a bug.
"""

from __future__ import annotations

import math
import re
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fdi.base.loader import from_dict, load
from fdi.base.scenario import Scenario
from fdi.errors import FdiError, ScenarioError

from .helpers import PAPER

#: TOML's scalars (every float, NaN and the infinities included; dates left out: tomllib parses them,
#: and they are refused like any other wrong type).
SCALARS = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.sampled_from(["m", "s1", "s2", "x", "y", "offset", "isum", "realtime", "", "diagnoser", "-1"]),
)
#: Any TOML value: scalars, arrays and tables of them, nested a little.
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=12,
)


def _document() -> dict[str, Any]:
    """The paper's document with a link impairment and a fault of each family, so every key is reachable."""
    doc = load(PAPER).as_dict()
    doc["links"] = [{"from": "m", "to": "s1", "delay": 0.02, "jitter": 0.0, "loss": 0.0, "start": 0.0}]
    doc["faults"] += [
        {"robot": "s1", "kind": "actuator_bias", "target": "omega", "magnitude": 0.1, "start": 5.0},
        {"kind": "link_down", "from": "s1", "to": "s2", "start": 5.0, "duration": 1.0},
        {"robot": "s2", "kind": "intermittent", "target": "y", "magnitude": 0.2, "start": 4.0, "period": 1.0},
    ]
    return doc


def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every key path of the document (a table's key, an array's index), tables and arrays included."""
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


DOC = _document()
PATHS = _paths(DOC)


def _edit(doc: dict[str, Any], path: tuple[Any, ...], value: Any, drop: bool) -> None:
    node: Any = doc
    for p in path[:-1]:
        node = node[p]
    last = path[-1]
    if drop and isinstance(node, dict):
        del node[last]
    elif isinstance(node, list) and drop:
        node.pop(last)
    else:
        node[last] = value


EDITS = st.tuples(st.sampled_from(PATHS), VALUES, st.booleans())


def _copy(node: Any) -> Any:
    if isinstance(node, dict):
        return {k: _copy(v) for k, v in node.items()}
    if isinstance(node, list):
        return [_copy(v) for v in node]
    return node


#: A refusal that names its file and then its key (dotted, indexed) before what was wrong.
_KEY = r'([A-Za-z0-9_-]+|"([^"\\]|\\.)*")(\[\d+\])*'
KEYED = re.compile(rf"random\.toml: {_KEY}(\.{_KEY})*: ")


def _check(doc: dict[str, Any]) -> Scenario | None:
    """Load ``doc``: a scenario, or None after checking that the refusal names its key, in one line."""
    try:
        return from_dict(doc, "random.toml")
    except ScenarioError as e:
        message = str(e)
        assert KEYED.match(message), message  # the file, then the key: ``random.toml: faults[1].end: expected ...``
        assert "\n" not in message and len(message) < 2000, message
        return None
    except FdiError as e:  # every error a user can act on is a ScenarioError here
        pytest.fail(f"{type(e).__name__} instead of a ScenarioError: {e}")


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(EDITS, min_size=1, max_size=2), st.sampled_from(["", "speed_of_light", "robots", "graph"]))
def test_every_document_loads_or_is_refused_by_name(edits: list[tuple[Any, Any, bool]], extra: str) -> None:
    doc = _copy(DOC)
    for path, value, drop in edits:
        try:
            _edit(doc, path, value, drop)
        except (KeyError, IndexError, TypeError):  # an earlier edit took this path away
            continue
    if extra and extra not in doc:
        doc[extra] = 3
    scenario = _check(doc)
    if scenario is not None:  # what loads is a scenario every later step can use
        assert scenario.ids and len(scenario.inputs) == len(scenario.ids)
        assert math.isfinite(scenario.duration) and scenario.te > 0 and scenario.steps >= 1
        assert all(f.robot in scenario.ids for f in scenario.faults)


@settings(max_examples=200, deadline=None)
@given(VALUES)
def test_any_value_as_the_whole_document_or_a_table_is_refused_by_name(value: Any) -> None:
    for doc in (
        {"robots": value},
        {"robots": [{"id": "m"}], "graph": value},
        {"robots": [{"id": "m"}], "faults": value},
    ):
        try:
            from_dict(doc, "random.toml")
        except ScenarioError as e:
            assert KEYED.match(str(e)), str(e)
