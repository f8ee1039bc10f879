"""Loading scenario files: TOML text validated into a frozen :class:`~fdi.base.scenario.Scenario`.

A scenario is a TOML file (see ``docs/scenario.md`` for every key). :func:`load`
parses and validates it; any unknown key or invalid value raises
:class:`~fdi.errors.ScenarioError` naming the file, the key and what was expected.
"""

from __future__ import annotations

import re
import tomllib
from collections.abc import Collection, Mapping
from dataclasses import fields, replace
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

from fdi.base.fault import (
    ACTUATOR_KINDS,
    ACTUATOR_TARGETS,
    CLOCK_KINDS,
    DEFAULT_TARGETS,
    KINDS,
    LINK_KINDS,
    NO_MAGNITUDE,
    SENSOR_KINDS,
    SENSOR_TARGETS,
    Fault,
)
from fdi.base.graph import CONSENSUS_RULES, Consensus, graph_edges
from fdi.base.path import Sinusoid
from fdi.base.plants import PLANTS, Limits, RosTopics, check_hosted
from fdi.base.scenario import (
    COUPLINGS,
    PAPER_TUNING,
    EkfTuning,
    Gains,
    Noise,
    RobotSpec,
    Scenario,
    check_shards,
)
from fdi.base.settings import deploy_settings, diagnoser_settings
from fdi.base.tables import Table
from fdi.errors import ProtocolError, ScenarioError, listed
from fdi.protocol.keys import check_robot_name
from fdi.protocol.links import DIAGNOSER, LinkSpec
from fdi.protocol.meaning import FRESH_S

__all__ = [
    "edited",
    "from_dict",
    "load",
    "loads",
    "parse_fault",
    "scenario_path",
    "shipped",
    "shipped_table",
]

#: A table of numbers only: ``[path]``, ``[noise]``, ``[ekf]``, ``[controller]``, ``[plant]``.
_Numbers = TypeVar("_Numbers", Sinusoid, Noise, EkfTuning, Gains, Limits)

#: The largest standard deviation ``[noise]`` takes (m): a thousand metres of sensor noise is no robot's.
NOISE_MAX = 1000.0


def shipped() -> dict[str, Path]:
    """The scenarios that ship with the package, by name (``paper``, ``star``, ...), in name order."""
    folder = resources.files("fdi") / "scenarios"
    return {Path(f.name).stem: Path(str(f)) for f in sorted(folder.iterdir(), key=lambda f: f.name)
            if f.name.endswith(".toml")}  # fmt: skip


def shipped_table(paths: bool = False) -> str:
    """The shipped scenarios, one line each: name, robots, what it is for (and where, with ``paths``)."""
    rows = []
    for name, path in shipped().items():
        s = load(path)
        rows.append(f"{name:<14} {len(s.ids):>3} robots  {s.description}" + (f"\n{'':<14} {path}" if paths else ""))
    return "\n".join(rows)


def scenario_path(name_or_path: str | Path) -> Path:
    """The file of a scenario given by path, or by the name of a shipped one (a file of that name wins).

    Raises
    ------
    ScenarioError
        Neither a file nor a shipped scenario's name; the message lists the names.
    """
    p = Path(name_or_path)
    if p.exists() or p.suffix == ".toml" or len(p.parts) > 1:
        return p
    ours = shipped()
    if str(name_or_path) in ours:
        return ours[str(name_or_path)]
    raise ScenarioError(
        f"{name_or_path}: no such scenario file, and no shipped scenario of that name "
        f"(shipped: {', '.join(ours)}; `fdi scenarios` describes them)"
    )


def load(name_or_path: str | Path) -> Scenario:
    """Read and validate a scenario file, or a shipped scenario by name (:func:`shipped`)."""
    p = scenario_path(name_or_path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ScenarioError(f"{p}: cannot read scenario file: {e.strerror}") from e
    return loads(text, source=str(p))


def loads(text: str, source: str = "<string>") -> Scenario:
    """Parse and validate scenario TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(f"{source}: not valid TOML: {e}") from e
    return from_dict(data, source)


def from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Scenario:
    """Validate an already parsed scenario (the TOML document as a dict).

    Every default is the dataclasses' own (``fdi.base.scenario``): a key left out
    takes the value the model declares for it.
    """
    top = Table(dict(data), "", source)
    name = top.string("name", Path(source).stem if source.endswith(".toml") else "scenario")
    description = top.string("description", _DEFAULT.description)
    seed = top.integer("seed", _DEFAULT.seed)
    duration = top.number("duration", _DEFAULT.duration, strict=True)
    te = top.number("te", _DEFAULT.te, strict=True)
    if te > duration:
        raise top.fail("te", f"a step no longer than duration ({duration:g} s)", te)
    coupling = top.string("coupling", _DEFAULT.coupling, choices=COUPLINGS)

    path = _numbers(top.table("path"), Sinusoid(), minimum=None)
    most = NOISE_MAX  # beyond, squares overflow (R = measurement^2) before anything physical is left
    noise = _numbers(top.table("noise"), Noise(), maximum=most)
    et = top.table("ekf")
    preset = et.string("preset", "default", choices=("default", "paper"))
    base = PAPER_TUNING if preset == "paper" else EkfTuning(r=max(noise.measurement, 1e-6) ** 2)
    tuning = _numbers(et, base, strict=True)
    gains = _numbers(top.table("controller"), Gains(), strict=True)
    limits = _numbers(top.table("plant"), Limits(), strict=True)

    robots = _robots(top)
    ids = tuple(r.id for r in robots)
    gt = top.table("graph")
    inputs = _graph(gt, ids)
    consensus = Consensus(gt.string("consensus", "mean", choices=CONSENSUS_RULES), gt.integer("f", 1, minimum=1))
    gt.finish()
    _check_consensus(gt, consensus, ids, inputs)

    edges = frozenset(graph_edges(ids, inputs))
    faults = tuple(parse_fault(ft, ids, edges=edges) for ft in top.tables("faults"))
    links = tuple(_link(lt, ids) for lt in top.tables("links"))

    diagnoser = diagnoser_settings(top.table("diagnoser"))
    deploy = deploy_settings(top.table("deploy"))
    rt = top.table("recovery")
    recovery = rt.boolean("enabled", _DEFAULT.recovery)
    rt.finish()
    top.finish()
    if deploy.diagnoser_shards > 1 and diagnoser.decision != "local":
        raise ScenarioError(
            f"{source}: deploy.diagnoser_shards = {deploy.diagnoser_shards} needs diagnoser.decision = "
            f'"local" (a shard matches only its own part of the table), got {diagnoser.decision!r}'
        )
    try:
        check_shards(deploy, len(ids))
        k = deploy.robots_per_process
        check_hosted(tuple(r.id for r in robots if r.plant == "ros2"), k if isinstance(k, int) else 1)
    except ScenarioError as e:
        raise ScenarioError(f"{source}: {e}") from None
    return Scenario(
        name=name,
        robots=robots,
        inputs=inputs,
        description=description,
        seed=seed,
        duration=duration,
        te=te,
        coupling=coupling,
        path=path,
        noise=noise,
        tuning=tuning,
        gains=gains,
        limits=limits,
        consensus=consensus,
        faults=faults,
        links=links,
        diagnoser=diagnoser,
        deploy=deploy,
        recovery=recovery,
        source=source,
    )


def _check_consensus(
    gt: Table, consensus: Consensus, ids: tuple[str, ...], inputs: tuple[tuple[int, ...], ...]
) -> None:
    """Under W-MSR every follower receives from 2f + 1 robots at least (a robot without in-neighbours leads)."""
    short = next((i for i, row in enumerate(inputs) if 0 < len(row) < consensus.needs), None)
    if short is not None:
        raise gt.fail("consensus", f"a graph where every follower receives from {consensus.needs} robots at least "
                      f"for wmsr with f = {consensus.f} ({ids[short]} receives from {len(inputs[short])}; "
                      "fdi generate robust N makes one)", consensus.rule)  # fmt: skip


def _numbers(table: Table, defaults: _Numbers, **bounds: Any) -> _Numbers:
    """Every field of the dataclass ``defaults`` read from ``table`` as a number within ``bounds`` (``Table.number``'s),
    its default where the key is left out; any other key in the table is refused."""
    values = {f.name: table.number(f.name, getattr(defaults, f.name), **bounds) for f in fields(defaults)}
    table.finish()
    return replace(defaults, **values)


def edited(scenario: Scenario, changes: Mapping[str, Any]) -> Scenario:
    """``scenario`` with ``changes`` (dotted, indexed scenario keys) set, and checked (:meth:`Scenario.replace`)."""
    doc = scenario.as_dict()
    for key, value in changes.items():
        _set(doc, key, _plain(value))
    return from_dict(doc, scenario.source)


#: One step of a scenario key: a name, maybe indexed into an array of tables (``faults[0]``).
_SEGMENT = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?")


def _set(doc: dict[str, Any], key: str, value: Any) -> None:
    """Set ``key`` (``diagnoser.detector``, ``faults[0].start``) in the document ``doc``."""
    node: Any = doc
    parts = key.split(".")
    for i, part in enumerate(parts):
        m = _SEGMENT.fullmatch(part)
        if m is None or not isinstance(node, dict):
            raise ScenarioError(
                f"{key}: not a scenario key (keys look like duration, diagnoser.detector, faults[0].start)"
            )
        name, index, last = m.group(1), m.group(2), i == len(parts) - 1
        if index is None:
            if last:
                node[name] = value
            else:
                node = node.setdefault(name, {})
            continue
        entries = node.get(name)
        if not isinstance(entries, list) or int(index) >= len(entries):
            have = len(entries) if isinstance(entries, list) else 0
            raise ScenarioError(f"{key}: the scenario has {have} {name} (indices from 0)")
        if last:
            entries[int(index)] = value
        else:
            node = entries[int(index)]


def _plain(value: Any) -> Any:
    """Tuples as the lists TOML parses to (a vector, an adjacency matrix), recursively."""
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    return value


#: A scenario with every default (its robots and graph are the loader's to fill).
_DEFAULT = Scenario(name="", robots=(), inputs=())


#: A robot with every default.
_ROBOT = RobotSpec("")


def _robots(top: Table) -> tuple[RobotSpec, ...]:
    tables = top.tables("robots")
    if not tables:
        raise ScenarioError(f"{top.source}: robots: expected at least one [[robots]] table, got none")
    out: list[RobotSpec] = []
    seen: set[str] = set()
    for rt in tables:
        rid = rt.string("id")
        try:
            check_robot_name(rid)
        except ProtocolError as e:
            raise rt.fail("id", f"a name usable in key expressions ({e})", rid) from None
        if rid == DIAGNOSER:
            raise rt.fail("id", "a name other than 'diagnoser' (the diagnoser end of links)", rid)
        if rid in seen:
            raise rt.fail("id", "an id not used by another robot", rid)
        seen.add(rid)
        initial = rt.vector("initial", 4, _ROBOT.initial)
        offset = rt.vector("offset", 2, _ROBOT.offset)
        plant = rt.string("plant", _ROBOT.plant, choices=PLANTS)
        ros2 = _ros2_topics(rt, rid) if plant == "ros2" else None
        rt.finish()
        pose = (initial[0], initial[1], initial[2], initial[3])
        out.append(RobotSpec(rid, pose, (offset[0], offset[1]), plant, ros2))
    return tuple(out)


#: A ROS 2 topic name: absolute, of letters, digits, '_' and '/' (no '//', no trailing '/').
_ROS_TOPIC = re.compile(r"(/[A-Za-z_][A-Za-z0-9_]*)+")


def _ros2_topics(rt: Table, robot: str) -> RosTopics:
    """A ROS 2 robot's ``ros2 = {measurement, cmd_vel, truth}`` (each optional: :meth:`RosTopics.default`)."""
    default = RosTopics.default(robot)
    tt = rt.table("ros2")
    names = {}
    for name, fallback in (("measurement", default.measurement), ("cmd_vel", default.cmd_vel), ("truth", "")):
        if not tt.has(name) and not fallback:
            tt.raw(name)
            continue
        value = tt.string(name, fallback)
        if not _ROS_TOPIC.fullmatch(value):
            raise tt.fail(name, "an absolute ROS 2 topic name such as '/s1/cmd_vel'", value)
        names[name] = value
    tt.finish()
    return RosTopics(names["measurement"], names["cmd_vel"], names.get("truth", ""))


def _graph(gt: Table, ids: tuple[str, ...]) -> tuple[tuple[int, ...], ...]:
    """The ``[graph]`` table as in-neighbour lists (:attr:`Scenario.inputs`): its ``adjacency`` matrix, its
    ``edges``, or by default a chain (robot ``i`` receives from robot ``i - 1``)."""
    if gt.has("edges"):
        if gt.has("adjacency"):
            raise gt.fail("edges", "either adjacency or edges, not both", gt.raw("edges"))
        return _edges(gt, ids)
    n = len(ids)
    if not gt.has("adjacency"):
        return tuple((i - 1,) if i else () for i in range(n))
    a = gt.raw("adjacency")
    expected = f"a {n}x{n} matrix of 0/1 (one row per robot: {listed(ids)})"
    if not isinstance(a, list) or len(a) != n or not all(isinstance(row, list) and len(row) == n for row in a):
        raise gt.fail("adjacency", expected, a)
    rows: list[tuple[int, ...]] = []
    for i, row in enumerate(a):
        for j, e in enumerate(row):
            if isinstance(e, bool) or e not in (0, 1):
                raise gt.fail(f"adjacency[{i}][{j}]", "0 or 1", e)
        if row[i]:
            raise gt.fail(f"adjacency[{i}][{i}]", "0 (a robot is not its own neighbour)", row[i])
        rows.append(tuple(j for j, e in enumerate(row) if e))
    return tuple(rows)


def _edges(gt: Table, ids: tuple[str, ...]) -> tuple[tuple[int, ...], ...]:
    """``edges = [[src, dst], ...]``: ``dst`` receives from ``src`` (a big fleet's graph, in N + E, not N x N)."""
    index = {r: i for i, r in enumerate(ids)}
    rows: list[set[int]] = [set() for _ in ids]
    edges = gt.raw("edges")
    if not isinstance(edges, list):
        raise gt.fail("edges", "an array of [source, destination] robot ids", edges)
    for e, edge in enumerate(edges):
        if not (isinstance(edge, list) and len(edge) == 2 and all(isinstance(r, str) for r in edge)):
            raise gt.fail(f"edges[{e}]", "a [source, destination] pair of robot ids", edge)
        src, dst = edge
        for r in edge:
            if r not in index:
                raise gt.fail(f"edges[{e}]", f"robots of the fleet ({listed(ids)}); {r!r} is not one", edge)
        if src == dst:
            raise gt.fail(f"edges[{e}]", "two different robots (a robot is not its own neighbour)", edge)
        if index[src] in rows[index[dst]]:
            raise gt.fail(f"edges[{e}]", "an edge not listed before", edge)
        rows[index[dst]].add(index[src])
    return tuple(tuple(sorted(row)) for row in rows)


#: A fault with every default.
_FAULT = Fault("", "")


def parse_fault(
    ft: Table | Mapping[str, Any],
    ids: tuple[str, ...],
    source: str = "<command>",
    edges: Collection[tuple[str, str]] | None = None,
) -> Fault:
    """Validate one fault table (a scenario's ``[[faults]]`` entry or a run-time command).

    A link fault (``link_down``, ``link_delay``) names ``from`` and ``to`` instead of
    ``robot``; with ``edges`` (``(from, to)`` pairs of the graph) it must be one of them.
    Any fault may give ``duration`` instead of ``end``.
    """
    if not isinstance(ft, Table):
        ft = Table(dict(ft), "fault", source)
    kind = ft.string("kind", choices=KINDS)
    src = ""
    if kind in LINK_KINDS:
        src = ft.string("from", choices=ids)
        robot = ft.string("to", choices=ids)
        if edges is not None and (src, robot) not in edges:
            known = listed([f"{a}->{b}" for a, b in sorted(edges)]) or "none"
            raise ft.fail("to", f"an edge of the graph from {src!r} (edges: {known})", robot)
    else:
        robot = ft.string("robot", choices=ids)
    if kind in SENSOR_KINDS:
        target = ft.string("target", DEFAULT_TARGETS["sensor"], choices=tuple(SENSOR_TARGETS))
    elif kind in ACTUATOR_KINDS:
        target = ft.string("target", DEFAULT_TARGETS["actuator"], choices=tuple(ACTUATOR_TARGETS))
    else:
        target = ""
    needs_magnitude = kind not in NO_MAGNITUDE
    if kind == "actuator_loss":
        magnitude = ft.number("magnitude", None, maximum=1.0)
    elif kind in ("noise", "link_delay"):
        magnitude = ft.number("magnitude", None, strict=True)
    elif needs_magnitude:
        magnitude = ft.number("magnitude", None, minimum=None)
    else:
        magnitude = 0.0
    if kind in CLOCK_KINDS and not 0 < abs(magnitude) < FRESH_S:  # beyond it, every message is refused as a replay
        raise ft.fail("magnitude", f"seconds of offset, not 0, within +-{FRESH_S:g} s", magnitude)
    d = _FAULT
    start = ft.number("start", d.start)
    if ft.has("duration") and ft.has("end"):
        raise ft.fail("duration", "either duration or end, not both", ft.raw("duration"))
    end = start + ft.number("duration", strict=True) if ft.has("duration") else ft.number("end", d.end)
    if end <= start:
        raise ft.fail("end", f"a time after start ({start:g} s)", end)
    period, duty = d.period, d.duty
    if kind == "intermittent":
        period = ft.number("period", d.period, strict=True)
        duty = ft.number("duty", d.duty, strict=True, maximum=1.0)
    ft.finish()
    return Fault(robot, kind, target, magnitude, start, end, period, duty, src)


def _link(lt: Table, ids: tuple[str, ...]) -> LinkSpec:
    src = lt.string("from", choices=ids)
    dst = lt.string("to", choices=(*ids, DIAGNOSER))
    if src == dst:
        raise lt.fail("to", "a robot other than 'from'", dst)
    d = LinkSpec(src, dst)
    spec = LinkSpec(
        src=src,
        dst=dst,
        delay=lt.number("delay", d.delay),
        jitter=lt.number("jitter", d.jitter),
        loss=lt.number("loss", d.loss, maximum=1.0),
        start=lt.number("start", d.start),
        end=lt.number("end", d.end),
    )
    lt.finish()
    return spec
