"""Loading scenario files: TOML text validated into a frozen :class:`~fdi.base.scenario.Scenario`.

A scenario is a TOML file (see ``docs/scenario.md`` for every key). :func:`load`
parses and validates it; any unknown key or invalid value raises
:class:`~fdi.errors.ScenarioError` naming the file, the key and what was expected.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, cast

from fdi.base.path import Sinusoid
from fdi.base.scenario import (
    ACTUATOR_KINDS,
    ACTUATOR_TARGETS,
    CLOCKS,
    COUPLINGS,
    DECISIONS,
    DETECTORS,
    KINDS,
    NO_MAGNITUDE,
    PAPER_TUNING,
    RESTART_POLICIES,
    SENSOR_KINDS,
    SENSOR_TARGETS,
    DeploySettings,
    DiagnoserSettings,
    EkfTuning,
    Fault,
    Gains,
    Noise,
    RobotSpec,
    Scenario,
)
from fdi.errors import ProtocolError, ScenarioError, shown
from fdi.protocol.keys import check_robot_name
from fdi.protocol.links import DIAGNOSER, LinkSpec
from fdi.protocol.messages import Clock

__all__ = ["from_dict", "load", "loads", "parse_fault"]


# --------------------------------------------------------------------------- parsing


class _Table:
    """A TOML table being read: typed getters, and unknown keys rejected at the end."""

    def __init__(self, data: Any, where: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ScenarioError(f"{source}: {where or 'top level'}: expected a table, got {shown(data)}")
        self.data: dict[str, Any] = data
        self.where = where
        self.source = source
        self.seen: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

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

    def integer(self, name: str, default: int, *, minimum: int = 0) -> int:
        self.seen.add(name)
        v = self.data.get(name, default)
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise self.fail(name, f"an integer >= {minimum}", v)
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
            expected = f"one of {', '.join(repr(c) for c in options)}" if options else "a non-empty string"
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

    def table(self, name: str) -> _Table:
        self.seen.add(name)
        return _Table(self.data.get(name, {}), self.key(name), self.source)

    def tables(self, name: str) -> list[_Table]:
        self.seen.add(name)
        v = self.data.get(name, [])
        if not isinstance(v, list):
            raise self.fail(name, "an array of tables ([[...]])", v)
        return [_Table(e, f"{self.key(name)}[{i}]", self.source) for i, e in enumerate(v)]

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            known = ", ".join(sorted(self.seen))
            raise ScenarioError(f"{self.source}: {self.key(unknown[0])}: unknown key (known keys here: {known})")


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file."""
    p = Path(path)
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
    """Validate an already parsed scenario (the TOML document as a dict)."""
    top = _Table(dict(data), "", source)
    name = top.string("name", Path(source).stem if source.endswith(".toml") else "scenario")
    seed = top.integer("seed", 1)
    duration = top.number("duration", 30.0, strict=True)
    te = top.number("te", 0.01, strict=True)
    if te > duration:
        raise top.fail("te", f"a step no longer than duration ({duration:g} s)", te)
    coupling = top.string("coupling", "sensed", choices=COUPLINGS)

    pt = top.table("path")
    path = Sinusoid(
        speed=pt.number("speed", 1.0, minimum=None),
        amplitude=pt.number("amplitude", 1.0, minimum=None),
        frequency=pt.number("frequency", 1.0, minimum=None),
    )
    pt.finish()

    nt = top.table("noise")
    noise = Noise(
        process=nt.number("process", 1e-3),
        measurement=nt.number("measurement", 0.02),
        relative=nt.number("relative", 0.0),
    )
    nt.finish()

    et = top.table("ekf")
    preset = et.string("preset", "default", choices=("default", "paper"))
    base = PAPER_TUNING if preset == "paper" else EkfTuning(r=max(noise.measurement, 1e-6) ** 2)
    tuning = EkfTuning(
        q=et.number("q", base.q, strict=True),
        r=et.number("r", base.r, strict=True),
        p0=et.number("p0", base.p0, strict=True),
    )
    et.finish()

    ct = top.table("controller")
    gains = Gains(
        kp=ct.number("kp", 1.0, strict=True),
        kd=ct.number("kd", 2.0, strict=True),
        v_min=ct.number("v_min", 0.05, strict=True),
    )
    ct.finish()

    robots = _robots(top)
    ids = tuple(r.id for r in robots)
    gt = top.table("graph")
    adjacency = _adjacency(gt, len(ids), ids)
    gt.finish()

    faults = tuple(parse_fault(ft, ids) for ft in top.tables("faults"))
    links = tuple(_link(lt, ids) for lt in top.tables("links"))

    diagnoser = _diagnoser(top.table("diagnoser"))
    deploy = _deploy(top.table("deploy"))
    top.finish()
    return Scenario(
        name=name,
        robots=robots,
        adjacency=adjacency,
        seed=seed,
        duration=duration,
        te=te,
        coupling=coupling,
        path=path,
        noise=noise,
        tuning=tuning,
        gains=gains,
        faults=faults,
        links=links,
        diagnoser=diagnoser,
        deploy=deploy,
        source=source,
        raw=dict(data),
    )


def _robots(top: _Table) -> tuple[RobotSpec, ...]:
    tables = top.tables("robots")
    if not tables:
        raise ScenarioError(f"{top.source}: robots: expected at least one [[robots]] table, got none")
    out: list[RobotSpec] = []
    for rt in tables:
        rid = rt.string("id")
        try:
            check_robot_name(rid)
        except ProtocolError as e:
            raise rt.fail("id", f"a name usable in key expressions ({e})", rid) from None
        if rid == DIAGNOSER:
            raise rt.fail("id", "a name other than 'diagnoser' (the diagnoser end of links)", rid)
        if any(r.id == rid for r in out):
            raise rt.fail("id", "an id not used by another robot", rid)
        initial = rt.vector("initial", 4, (0.0, 0.0, 0.0, 0.5))
        offset = rt.vector("offset", 2, (0.0, 0.0))
        rt.finish()
        out.append(RobotSpec(rid, (initial[0], initial[1], initial[2], initial[3]), (offset[0], offset[1])))
    return tuple(out)


def _adjacency(gt: _Table, n: int, ids: tuple[str, ...]) -> tuple[tuple[int, ...], ...]:
    if not gt.has("adjacency"):
        # Default: a chain, robot i receives from robot i - 1.
        return tuple(tuple(1 if j == i - 1 else 0 for j in range(n)) for i in range(n))
    a = gt.raw("adjacency")
    expected = f"a {n}x{n} matrix of 0/1 (one row per robot: {', '.join(ids)})"
    if not isinstance(a, list) or len(a) != n or not all(isinstance(row, list) and len(row) == n for row in a):
        raise gt.fail("adjacency", expected, a)
    rows: list[tuple[int, ...]] = []
    for i, row in enumerate(a):
        for j, e in enumerate(row):
            if isinstance(e, bool) or e not in (0, 1):
                raise gt.fail(f"adjacency[{i}][{j}]", "0 or 1", e)
        if row[i]:
            raise gt.fail(f"adjacency[{i}][{i}]", "0 (a robot is not its own neighbour)", row[i])
        rows.append(tuple(int(e) for e in row))
    return tuple(rows)


def parse_fault(ft: _Table | Mapping[str, Any], ids: tuple[str, ...], source: str = "<command>") -> Fault:
    """Validate one fault table (a scenario's ``[[faults]]`` entry or a run-time command)."""
    if not isinstance(ft, _Table):
        ft = _Table(dict(ft), "fault", source)
    robot = ft.string("robot", choices=ids)
    kind = ft.string("kind", choices=KINDS)
    if kind in SENSOR_KINDS:
        target = ft.string("target", "x", choices=tuple(SENSOR_TARGETS))
    elif kind in ACTUATOR_KINDS:
        target = ft.string("target", "a", choices=tuple(ACTUATOR_TARGETS))
    else:
        target = ""
    needs_magnitude = kind not in NO_MAGNITUDE
    if kind == "actuator_loss":
        magnitude = ft.number("magnitude", None, maximum=1.0)
    elif kind == "noise":
        magnitude = ft.number("magnitude", None, strict=True)
    elif needs_magnitude:
        magnitude = ft.number("magnitude", None, minimum=None)
    else:
        magnitude = 0.0
    start = ft.number("start", 0.0)
    end = ft.number("end", math.inf)
    if end <= start:
        raise ft.fail("end", f"a time after start ({start:g} s)", end)
    period, duty = 1.0, 0.5
    if kind == "intermittent":
        period = ft.number("period", 1.0, strict=True)
        duty = ft.number("duty", 0.5, strict=True, maximum=1.0)
    ft.finish()
    return Fault(robot, kind, target, magnitude, start, end, period, duty)


def _link(lt: _Table, ids: tuple[str, ...]) -> LinkSpec:
    src = lt.string("from", choices=ids)
    dst = lt.string("to", choices=(*ids, DIAGNOSER))
    if src == dst:
        raise lt.fail("to", "a robot other than 'from'", dst)
    spec = LinkSpec(
        src=src,
        dst=dst,
        delay=lt.number("delay", 0.0),
        jitter=lt.number("jitter", 0.0),
        loss=lt.number("loss", 0.0, maximum=1.0),
        start=lt.number("start", 0.0),
        end=lt.number("end", math.inf),
    )
    lt.finish()
    return spec


def _diagnoser(dt: _Table) -> DiagnoserSettings:
    d = DiagnoserSettings()
    out = DiagnoserSettings(
        detector=dt.string("detector", d.detector, choices=DETECTORS),
        decision=dt.string("decision", d.decision, choices=DECISIONS),
        warmup=dt.number("warmup", d.warmup),
        decision_window=dt.number("decision_window", d.decision_window, strict=True),
        decision_window_max=dt.number("decision_window_max", d.decision_window_max, strict=True),
        clear_after=dt.number("clear_after", d.clear_after, strict=True),
        persistence=dt.integer("persistence", d.persistence, minimum=1),
        cusum_nu=dt.number("cusum_nu", d.cusum_nu, strict=True),
        cusum_h=dt.number("cusum_h", d.cusum_h, strict=True),
        isum_window=dt.integer("isum_window", d.isum_window, minimum=2),
        isum_nu=dt.number("isum_nu", d.isum_nu, strict=True),
        isum_h=dt.number("isum_h", d.isum_h, strict=True),
        dropout=dt.integer("dropout", d.dropout, minimum=1),
        nis_window=dt.integer("nis_window", d.nis_window, minimum=1),
        nis_alpha=dt.number("nis_alpha", d.nis_alpha, strict=True, maximum=0.5),
        calibration_runs=dt.integer("calibration_runs", d.calibration_runs, minimum=1),
        calibration_seed=dt.integer("calibration_seed", d.calibration_seed),
        sigma=dt.number("sigma", d.sigma, strict=True),
        silence=dt.number("silence", d.silence, strict=True),
        lost_after=dt.number("lost_after", d.lost_after, strict=True),
        late_lag=dt.number("late_lag", d.late_lag, strict=True),
        late_stale=dt.integer("late_stale", d.late_stale),
        late_stale_mean=dt.number("late_stale_mean", d.late_stale_mean),
        late_window=dt.number("late_window", d.late_window, strict=True),
        late_settle=dt.number("late_settle", d.late_settle),
        late_settle_max=dt.number("late_settle_max", d.late_settle_max, strict=True),
    )
    if out.lost_after < out.silence:
        raise dt.fail("lost_after", f"a time no shorter than silence ({out.silence:g} s)", out.lost_after)
    if out.decision_window_max < out.decision_window:
        raise dt.fail(
            "decision_window_max",
            f"a time no shorter than decision_window ({out.decision_window:g} s)",
            out.decision_window_max,
        )
    if out.late_settle_max < out.late_settle:
        raise dt.fail(
            "late_settle_max", f"a time no shorter than late_settle ({out.late_settle:g} s)", out.late_settle_max
        )
    dt.finish()
    return out


def _deploy(dt: _Table) -> DeploySettings:
    d = DeploySettings()
    out = DeploySettings(
        clock=cast(Clock, dt.string("clock", d.clock, choices=CLOCKS)),
        speed=dt.number("speed", d.speed, strict=True),
        restart=dt.string("restart", d.restart, choices=RESTART_POLICIES),
        max_restarts=dt.integer("max_restarts", d.max_restarts),
        ready_timeout=dt.number("ready_timeout", d.ready_timeout, strict=True),
        batch=dt.integer("batch", d.batch, minimum=1),
    )
    dt.finish()
    return out
