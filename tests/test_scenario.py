"""Scenario files: the paper scenario loads; every invalid input is named in the error."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from fdi.base.loader import load, loads
from fdi.errors import ScenarioError

from .helpers import PAPER, ROOT

BASE = """
name = "t"
[[robots]]
id = "m"
[[robots]]
id = "s1"
"""


def test_paper_scenario_has_the_designs_defaults() -> None:
    s = load(PAPER)
    assert s.ids == ("m", "s1", "s2")
    assert s.adjacency == ((0, 0, 0), (1, 0, 0), (0, 1, 0))
    assert s.te == 0.01 and s.duration == 30.0 and s.steps == 3000
    assert s.coupling == "sensed"
    assert s.noise.measurement == 0.02 and s.noise.process == 0.001
    assert s.tuning.q == 1e-4 and s.tuning.r == pytest.approx(0.02**2) and s.tuning.p0 == 0.1
    (f,) = s.faults
    assert (f.robot, f.kind, f.target, f.magnitude, f.start, math.isinf(f.end)) == ("m", "offset", "x", 0.5, 15.0, True)
    assert [r.initial for r in s.robots] == [(0, 0, 0, 0.5), (-0.3, 0, 0, 0.5), (-0.6, 0, 0, 0.5)]
    assert s.in_neighbours("s2") == ("s1",) and s.in_neighbours("m") == ()


@pytest.mark.parametrize("path", sorted((ROOT / "scenarios").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_scenario_loads(path: Path) -> None:
    assert load(path).robots


def test_paper_preset_is_unit_covariances() -> None:
    s = loads(BASE + "[ekf]\npreset = 'paper'\n")
    assert (s.tuning.q, s.tuning.r) == (1.0, 1.0)


def test_default_graph_is_a_chain() -> None:
    assert loads(BASE).adjacency == ((0, 0), (1, 0))


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ("speed_of_light = 3\n", r"x\.toml: speed_of_light: unknown key"),
        ("[noise]\nmeasurment = 0.1\n", r"noise\.measurment: unknown key"),
        ("[noise]\nmeasurement = -0.1\n", r"noise\.measurement: expected a number >= 0 and <= 1000, got -0\.1"),
        ("[noise]\nprocess = 'big'\n", r"noise\.process: expected a number >= 0 and <= 1000, got 'big'"),
        ("duration = -5\n", r"duration: expected a number > 0, got -5"),
        ("te = 0\n", r"te: expected a number > 0, got 0"),
        ("coupling = 'telepathy'\n", r"coupling: expected one of 'sensed', 'communicated', got 'telepathy'"),
        ("[graph]\nadjacency = [[0,0],[1,0],[0,1]]\n", r"graph\.adjacency: expected a 2x2 matrix"),
        ("[graph]\nadjacency = [[0,0,0],[1,0,0]]\n", r"graph\.adjacency: expected a 2x2 matrix"),
        ("[graph]\nadjacency = [[0,2],[1,0]]\n", r"graph\.adjacency\[0\]\[1\]: expected 0 or 1, got 2"),
        ("[graph]\nadjacency = [[1,0],[1,0]]\n", r"graph\.adjacency\[0\]\[0\]: expected 0 \(a robot is not its own"),
        (
            "[graph]\nedges = [['m', 's1']]\nadjacency = [[0,0],[1,0]]\n",
            r"graph\.edges: expected either adjacency or edges",
        ),
        (
            "[graph]\nedges = [['m', 's9']]\n",
            r"graph\.edges\[0\]: expected robots of the fleet \(m, s1\); 's9' is not one",
        ),
        ("[graph]\nedges = [['m', 'm']]\n", r"graph\.edges\[0\]: expected two different robots"),
        ("[graph]\nedges = [['m', 's1'], ['m', 's1']]\n", r"graph\.edges\[1\]: expected an edge not listed before"),
        ("[graph]\nedges = [['m']]\n", r"graph\.edges\[0\]: expected a \[source, destination\] pair"),
        ("[graph]\nedges = 'm->s1'\n", r"graph\.edges: expected an array of \[source, destination\]"),
        (
            "[[faults]]\nrobot = 's9'\nkind = 'offset'\nmagnitude = 1\n",
            r"faults\[0\]\.robot: expected one of 'm', 's1', got 's9'",
        ),
        ("[[faults]]\nrobot = 'm'\nkind = 'gremlin'\n", r"faults\[0\]\.kind: expected one of .*got 'gremlin'"),
        ("[[faults]]\nrobot = 'm'\nkind = 'offset'\n", r"faults\[0\]\.magnitude: required key is missing"),
        (
            "[[faults]]\nrobot = 'm'\nkind = 'offset'\nmagnitude = 1\nstart = -1\n",
            r"faults\[0\]\.start: expected a number >= 0, got -1",
        ),
        (
            "[[faults]]\nrobot = 'm'\nkind = 'offset'\nmagnitude = 1\nstart = 5\nend = 2\n",
            r"faults\[0\]\.end: expected a time after start",
        ),
        (
            "[[faults]]\nrobot = 'm'\nkind = 'offset'\ntarget = 'z'\nmagnitude = 1\n",
            r"faults\[0\]\.target: expected one of 'x', 'y'",
        ),
        ("[[faults]]\nrobot = 'm'\nkind = 'noise'\nmagnitude = -1\n", r"faults\[0\]\.magnitude: expected a number > 0"),
        ("[[links]]\nfrom = 'm'\nto = 's1'\ndelay = -0.1\n", r"links\[0\]\.delay: expected a number >= 0, got -0\.1"),
        (
            "[[links]]\nfrom = 'm'\nto = 's1'\nloss = 1.5\n",
            r"links\[0\]\.loss: expected a number >= 0 and <= 1, got 1\.5",
        ),
        ("[[links]]\nfrom = 'm'\nto = 'x'\n", r"links\[0\]\.to: expected one of 'm', 's1', 'diagnoser', got 'x'"),
        ("[diagnoser]\ndetector = 'oracle'\n", r"diagnoser\.detector: expected one of 'paper', 'persistence', 'cusum'"),
        ("[deploy]\nclock = 'sundial'\n", r"deploy\.clock: expected one of 'realtime', 'lockstep'"),
    ],
)
def test_invalid_values_are_named(extra: str, message: str) -> None:
    text = BASE + extra if extra.startswith("[") else extra + BASE  # top-level keys go before tables
    with pytest.raises(ScenarioError, match=message):
        loads(text, source="x.toml")


def test_robot_errors() -> None:
    with pytest.raises(ScenarioError, match=r"robots\[1\]\.id: expected an id not used by another robot, got 'm'"):
        loads("[[robots]]\nid='m'\n[[robots]]\nid='m'\n")
    with pytest.raises(ScenarioError, match=r"robots: expected at least one"):
        loads("name = 'empty'\n")
    with pytest.raises(ScenarioError, match=r"robots\[0\]\.initial: expected a list of 4 finite numbers"):
        loads("[[robots]]\nid='m'\ninitial=[0,0]\n")
    with pytest.raises(ScenarioError, match=r"robots\[0\]\.id: expected a name usable in key expressions"):
        loads("[[robots]]\nid='a/b'\n")
    with pytest.raises(ScenarioError, match=r"robots\[0\]\.id: .*reserved"):
        loads("[[robots]]\nid='cmd'\n")


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"nope\.toml: cannot read scenario file"):
        load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(ScenarioError, match=r"bad\.toml: not valid TOML"):
        load(bad)


def test_fault_on_unknown_robot_is_rejected() -> None:
    with pytest.raises(ScenarioError, match=r"^faults.robot: unknown robot 'zz'; the fleet is m, s1, s2$"):
        load(PAPER).with_faults_on("zz")


def test_variants() -> None:
    s = load(PAPER)
    assert s.without_faults().faults == ()
    assert [f.robot for f in s.with_faults_on("s2").faults] == ["s2"]
    assert s.with_seed(9).seed == 9


def test_every_shipped_scenario_round_trips_through_its_toml() -> None:
    from fdi.base.loader import shipped

    names = shipped()
    assert {"paper", "star", "delayed", "actuator", "communicated"} <= set(names)
    for name, path in names.items():
        s = load(name)
        assert s == load(path) and loads(s.to_toml()) == s, name
        assert s.description, f"{name} has no description (fdi scenarios lists it)"


def test_replace_sets_keys_by_name_and_checks_the_result() -> None:
    paper = load("paper")
    short = paper.replace({"faults[0].start": 6.0, "diagnoser.detector": "cusum"}, duration=9.0)
    assert (short.duration, short.faults[0].start, short.diagnoser.detector) == (9.0, 6.0, "cusum")
    assert paper.duration == 30.0  # frozen: the original is untouched
    assert paper.with_seed(4).replace(duration=9.0).seed == 4  # changes made before are kept
    assert paper.replace(links=[{"from": "m", "to": "s1", "delay": 0.1}]).link("m", "s1").delay == 0.1  # type: ignore[union-attr]
    with pytest.raises(ScenarioError, match=r"diagnoser\.detectr: unknown key \(known keys here: .*detector"):
        paper.replace({"diagnoser.detectr": "cusum"})
    with pytest.raises(ScenarioError, match=r"^faults\[1\]\.start: the scenario has 1 faults"):
        paper.replace({"faults[1].start": 6.0})
    with pytest.raises(ScenarioError, match=r"noise\.measurement: expected a number >= 0 and <= 1000, got -1"):
        paper.replace({"noise.measurement": -1})
    with pytest.raises(ScenarioError, match=r"^faults\.\[0\]: not a scenario key"):
        paper.replace({"faults.[0]": 1})


def test_a_name_that_is_neither_a_file_nor_shipped_lists_the_shipped_ones(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"^papr: no such scenario file, and no shipped scenario .*paper"):
        load("papr")
    # A file of that name, where the command runs, wins over the shipped scenario.
    import os

    (tmp_path / "paper").write_text('name = "mine"\n[[robots]]\nid = "a"\n')
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        assert load("paper").name == "mine"
    finally:
        os.chdir(cwd)


def _documented_defaults() -> dict[str, dict[str, str]]:
    """``docs/scenario.md``'s tables with a default column: section (``""`` at the top) -> key -> default cell."""
    import re

    out: dict[str, dict[str, str]] = {}
    section, column = "", None
    for line in (ROOT / "docs" / "scenario.md").read_text().splitlines():
        if m := re.match(r"## `\[+(\w+)\]+`", line):
            section = m.group(1)
        if not line.startswith("|"):
            column = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == "key":  # a table's header says which column holds the default
            column = cells.index("default") if "default" in cells else None
        elif column is not None and cells[0].startswith("`"):
            names = [n.strip(" `") for n in cells[0].split(",")]
            values = [v.strip() for v in cells[column].split(",")] if len(names) > 1 else [cells[column]]
            for name, value in zip(names, values, strict=False):
                out.setdefault(section, {})[name] = value
    return out


def test_the_documented_defaults_are_the_dataclasses_own() -> None:
    import ast
    from dataclasses import fields

    from fdi.base.path import Sinusoid
    from fdi.base.scenario import DeploySettings, DiagnoserSettings, Gains, Noise, RobotSpec, Scenario

    models = {
        "": Scenario("", (), ()), "path": Sinusoid(), "noise": Noise(), "controller": Gains(),
        "robots": RobotSpec(""), "diagnoser": DiagnoserSettings(), "deploy": DeploySettings(),
    }  # fmt: skip
    documented = _documented_defaults()
    checked = 0
    for section, model in models.items():
        docs = documented[section]
        for name, cell in docs.items():
            if not cell.startswith(("`", "[")) and not cell[:1].isdigit():
                continue  # "file stem", "required", "from the preset": not a literal
            value = ast.literal_eval(cell.strip("`").replace("inf", "1e999"))
            actual = getattr(model, name)
            assert (list(actual) if isinstance(actual, tuple) else actual) == value, f"{section}.{name}: docs {cell}"
            checked += 1
        if section in ("diagnoser", "deploy", "noise", "controller", "path"):  # every field is documented
            missing = {f.name for f in fields(model)} - set(docs)
            assert not missing, f"[{section}] keys not in docs/scenario.md: {sorted(missing)}"
    assert checked > 40


def test_a_big_fleets_graph_is_written_and_read_as_its_edges() -> None:
    """Beyond 20 robots a scenario file lists the graph's edges (N lines, not an N x N matrix): the same scenario."""
    import tomllib

    from fdi.base.fleets import fleet_toml
    from fdi.base.loader import from_dict

    base = tomllib.loads((ROOT / "scenarios" / "paper.toml").read_text())
    for topology in ("star", "chain", "tree", "ring"):
        small, big = loads(fleet_toml(base, topology, 20)), loads(fleet_toml(base, topology, 30))
        assert "adjacency" in small.as_dict()["graph"] and "edges" in big.as_dict()["graph"]
        assert from_dict(big.as_dict()) == big and loads(big.to_toml()) == big
        dense = big.as_dict() | {"graph": {"adjacency": [list(row) for row in big.adjacency]}}
        assert from_dict(dense) == big, topology  # the matrix and the edges: one graph
    star = loads(fleet_toml(base, "star", 30))
    assert star.in_neighbours("r29") == ("m",) and star.in_neighbours("m") == ()
    assert loads(BASE + "[graph]\nedges = [['s1', 'm']]\n").adjacency == ((0, 1), (0, 0))
