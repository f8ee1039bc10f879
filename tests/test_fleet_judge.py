"""The fleet path (a quiet step of every robot judged over arrays) gives the scalar path's verdicts, run for run."""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.fleets import fleet_toml
from fdi.base.loader import loads
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.pipeline import diagnoser_feed
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import HostSteps, Residual
from tests.helpers import PAPER

N = 12  # followers of a star: enough robots to spread faults, few enough to calibrate in seconds


@cache
def star() -> tuple[Scenario, Thresholds]:
    sc = replace(loads(fleet_toml(_paper_dict(), "star", N)), duration=20.0, faults=())
    return sc, calibrate_scenario(sc, runs=2, fork=False)


def _paper_dict() -> dict[str, object]:
    import tomllib

    return tomllib.loads(PAPER.read_text())


def _perturbed(residuals: list[Residual]) -> list[Residual]:
    """What a real fleet adds: a late robot, a dropout long enough to alarm, a non-finite residual, a gap,
    a robot silent for a second (it resumes), and one that stops (silent, then lost)."""
    out = []
    for m in residuals:
        if (m.robot == "r10" and 1600 <= m.k < 1700) or (m.robot == "r11" and m.k >= 1750):
            continue
        if m.robot == "r7" and 800 <= m.k < 830:
            m = replace(m, stale=25)  # late: a timing condition opens and ends
        if m.robot == "r3" and 1100 <= m.k < 1115:
            m = replace(m, measured=False, innov=(math.nan, math.nan), nis=math.nan)  # a dropout alarm
        if m.robot == "r5" and m.k == 1300:
            m = replace(m, ref=(math.nan, 0.0, 0.0, 0.0))  # no evidence either way
        if m.robot == "r9" and 1500 <= m.k < 1520:
            continue  # lost on the way: a gap restarts its window sums
        out.append(m)
    return out


def _feed(run: Scenario) -> list[Residual]:
    """The run's residuals as the diagnoser receives them (the robots stepped as one host: fast)."""
    return diagnoser_feed(run, simulate(run, robots_per_host=len(run.ids)).residuals_in_order())


def _judge(sc: Scenario, th: Thresholds, feed: list[Residual], vectorised: bool, chunk: int = 1) -> Diagnoser:
    d = Diagnoser(SignatureTable.from_adjacency(sc.ids, sc.adjacency), th, sc.diagnoser, vectorised=vectorised)
    for i in range(0, len(feed), chunk):
        d.push_many(feed[i : i + chunk])
    d.finish()
    return d


def _assert_same(a: Diagnoser, b: Diagnoser) -> None:
    assert a.events == b.events
    assert a.alarm_onsets == b.alarm_onsets
    assert a.dropped() == b.dropped()
    assert a.judged() == b.judged()


FAULTS = [
    (),
    (Fault("r4", "offset", "x", 0.1, 12.0),),
    (Fault("m", "offset", "y", 0.5, 10.0),),
    (Fault("r2", "actuator_bias", "a", 0.5, 9.0), Fault("r11", "drift", "x", 0.05, 11.0)),
]


SLOW = pytest.mark.slow


@pytest.mark.parametrize(
    "faults",
    [FAULTS[0], *(pytest.param(f, marks=SLOW) for f in FAULTS[1:])],
    ids=["fault-free", "offset-r4", "offset-m", "two-faults"],
)
def test_the_fleet_path_gives_the_scalar_verdicts_run_for_run(faults: tuple[Fault, ...]) -> None:
    sc, th = star()
    run = replace(sc.with_seed(len(faults) + 1), faults=faults)
    feed = _perturbed(_feed(run))
    scalar = _judge(run, th, feed, vectorised=False)
    fleet = _judge(run, th, feed, vectorised=True)
    _assert_same(scalar, fleet)
    assert scalar.fleet_steps == 0
    # Many steps are quiet, and the ones that are not went the scalar way (both paths were taken).
    assert fleet.fleet_steps > 0.25 * run.steps
    assert fleet.scalar_residuals > 0
    kinds = {(e.kind, e.robot) for e in fleet.events}
    assert {("silent", "r10"), ("resumed", "r10"), ("lost", "r11")} <= kinds
    if faults:
        assert {e.robot for e in fleet.events if e.kind == "isolated"} >= {f.robot for f in faults[:1]}
        # Beside the episode, the robots not in alarm were judged over arrays.
        assert fleet.fleet is not None and fleet.fleet.partial_steps > 0


@SLOW
def test_batches_of_messages_give_the_events_of_one_at_a_time() -> None:
    """A live diagnoser (which declares silence itself) takes what arrived at once: the verdicts do not move."""
    sc, th = star()
    run = replace(sc.with_seed(3), faults=(Fault("r6", "offset", "x", 0.2, 8.0),))
    feed = _perturbed(_feed(run))
    # Robot-major batches of 10 steps, as robots send them, interleaved as they arrive.
    by_robot = {r: [m for m in feed if m.robot == r] for r in run.ids}
    arrival = [m for i in range(0, run.steps, 10) for r in run.ids for m in by_robot[r] if i <= m.k < i + 10]

    def live(chunk: int, vectorised: bool) -> Diagnoser:
        table = SignatureTable.from_adjacency(run.ids, run.adjacency)
        d = Diagnoser(table, th, run.diagnoser, own_silence=False, vectorised=vectorised)
        for i in range(0, len(arrival), chunk):
            d.push_many(arrival[i : i + chunk])
        d.finish()
        return d

    one = live(1, vectorised=False)
    assert any(e.kind == "isolated" and e.robot == "r6" for e in one.events)
    for chunk, vectorised in ((10, False), (10, True), (130, True), (1000, True)):
        _assert_same(one, live(chunk, vectorised))


@SLOW
def test_a_small_fleet_is_judged_one_residual_at_a_time_unless_asked() -> None:
    """Below FLEET_PATH_MIN robots array operations cost more than they save: the default path is the scalar one."""
    sc = loads(PAPER.read_text())
    th = calibrate_scenario(sc, runs=2, fork=False)
    feed = diagnoser_feed(sc, simulate(sc).residuals_in_order())
    table = SignatureTable.from_adjacency(sc.ids, sc.adjacency)
    default = Diagnoser(table, th, sc.diagnoser)
    default.push_many(feed)
    assert default.fleet_steps == 0
    forced = _judge(sc, th, feed, vectorised=True)
    default.finish()
    _assert_same(default, forced)
    assert forced.fleet_steps > 0


def _host_batches(run: Scenario, feed: list[Residual], hosts: list[tuple[str, ...]]) -> list[HostSteps]:
    """The residuals as robot hosts send them: per host and 10 steps, one batch of rows, step by step."""
    out = []
    for i in range(0, run.steps, 10):
        for robots in hosts:
            local = {r: j for j, r in enumerate(robots)}
            rows = sorted((m.k, local[m.robot], m) for m in feed if m.robot in local and i <= m.k < i + 10)
            if rows:
                out.append(_host_steps(robots, [m for _, _, m in rows]))
    return out


def _host_steps(robots: tuple[str, ...], msgs: list[Residual]) -> HostSteps:
    local = {r: j for j, r in enumerate(robots)}
    ints = np.array([(local[m.robot], m.k, m.age, m.stale, int(m.measured)) for m in msgs], dtype=np.int64)
    zeros = (0.0,) * 12  # x, u_applied, x_hat, u: not the diagnoser's
    floats = np.array([(m.t, *zeros, *m.ref, *m.innov, m.nis, *m.truth_err, m.age_ms, m.lag_ms) for m in msgs])
    return HostSteps("host", robots, ints, floats)


def test_a_hosts_rows_give_the_events_of_its_residuals() -> None:
    """A host's batch judged from its columns (quiet steps) or as residuals (the rest): the same verdicts as the
    residuals it carries pushed one by one, with a robot whose batch comes after it was declared silent."""
    sc, th = star()
    run = replace(sc.with_seed(3), faults=(Fault("r6", "offset", "x", 0.2, 8.0),))
    feed = _perturbed(_feed(run))
    hosts = [tuple(run.ids[:7]), tuple(run.ids[7:])]
    held = [m for m in feed if m.robot == "r8" and 900 <= m.k < 910]  # r8's batch, delayed past its steps' turn
    schedule: list[HostSteps | str] = list(_host_batches(run, [m for m in feed if m not in held], hosts))
    at = next(i for i, b in enumerate(schedule) if isinstance(b, HostSteps) and b.ints[0, 1] >= 1000)
    schedule[at:at] = ["silence r8", _host_steps(hosts[1], held)]
    residuals = {id(b): [m for _, ms in b.residuals() for m in ms] for b in schedule if isinstance(b, HostSteps)}

    def live(rows: bool, vectorised: bool) -> Diagnoser:
        table = SignatureTable.from_adjacency(run.ids, run.adjacency)
        d = Diagnoser(table, th, run.diagnoser, own_silence=False, vectorised=vectorised)
        for b in schedule:
            if isinstance(b, str):
                d.declare_silent("r8")
            elif rows:
                part = d.rows_of(b)
                assert part is not None
                d.push_many([part])
            else:
                d.push_many(residuals[id(b)])
        d.finish()
        return d

    one = live(rows=False, vectorised=False)
    assert any(e.kind == "isolated" and e.robot == "r6" for e in one.events)
    assert ("resumed", "r8") in {(e.kind, e.robot) for e in one.events}  # its next batch, after the declaration
    assert one.dropped()["r8"] == 10  # behind the evaluation when they came
    for vectorised in (False, True):
        _assert_same(one, got := live(rows=True, vectorised=vectorised))
    assert got.fleet_steps > 0.25 * run.steps
    # A batch naming a robot outside the fleet is not taken as rows.
    stranger = _host_steps(("r1", "x9"), [replace(feed[0], robot="x9")])
    assert got.rows_of(stranger) is None
