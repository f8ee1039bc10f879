"""Never blame the machine: a starved fleet is an ``overload``, never a robot's fault, a silence or a clock.

In-process: the diagnoser core on synthetic streams (silence in an overload, lateness from step 0, steps
skipped to keep up, a fault found once the overload ends), the clock rule that tells a starved process
from a skewed clock, and the intake that sheds what waited too long. The real fleets overloaded on purpose
are in ``test_overload_fleets.py``.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace

import pytest
import zenoh

from fdi.base.fleets import fleet_toml
from fdi.base.loader import load, loads
from fdi.diagnoser.channels import CHANNELS, ISUM
from fdi.diagnoser.clocks import ClockWatch
from fdi.diagnoser.decision import SHED_HOLD_S, Diagnoser
from fdi.diagnoser.intake import Releases
from fdi.diagnoser.process import DiagnoserShell
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Band, Thresholds
from fdi.protocol.messages import Event, Residual

from .helpers import PAPER, res, unit_thresholds
from .helpers import settings as diag_settings

#: A star of 10: the hub m, and its followers r1 .. r9.
STAR10 = ("m", *(f"r{i}" for i in range(1, 10)))
BEHIND = ("r1", "r2", "r3", "r4")  # 4 of 10 start their steps 1.5 s late: the fleet's overload


def star10(**kw: object) -> Diagnoser:
    base: dict[str, object] = {"silence": 0.3, "lost_after": 1.0, "late_settle": 0.2}
    settings = diag_settings(detector="paper", decision="local", **(base | kw))
    return Diagnoser(SignatureTable.from_inputs(STAR10, [(), *[(0,)] * 9]), unit_thresholds(STAR10), settings)


def kinds(d: Diagnoser) -> list[tuple[str, str | None, str | None]]:
    return [(e.kind, e.robot, e.channel) for e in d.ordered_events() if e.kind != "alarm"]


def overloaded_stream(steps: int, late: range, faulty: dict[str, float] | None = None) -> list[Residual]:
    """Every robot of :data:`STAR10`, :data:`BEHIND` late by 1.5 s over ``late``; ``faulty``: reference offsets
    (sigmas) from step 200 on, an actuator fault's (no innovation)."""
    out = []
    for k in range(steps):
        for r in STAR10:
            m = res(r, k, ref=(faulty or {}).get(r, 0.0) if k >= 200 else 0.0)
            out.append(replace(m, lag_ms=1500.0) if r in BEHIND and k in late else m)
    return out


def test_a_robot_silent_in_an_overload_is_named_for_nothing_and_its_return_neither() -> None:
    d = star10()
    for m in overloaded_stream(600, range(100, 300)):
        if m.robot == "r5" and 150 <= m.k < 250:
            continue  # starved for a second: silent, were the fleet not overloaded
        d.push(m)
    d.finish()
    events = kinds(d)
    assert ("overload", None, "timing") in events and ("resumed", None, "overload") in events
    assert not [e for e in events if e[1] == "r5"], events  # neither silent, nor resumed, nor lost


def test_a_robot_silent_still_when_the_overload_ends_is_named_silent_then() -> None:
    d = star10(lost_after=5.0)
    for m in overloaded_stream(600, range(100, 300)):
        if not (m.robot == "r5" and 150 <= m.k < 450):  # silent from 1.5 s to 4.5 s: past the overload's end
            d.push(m)
    d.finish()
    resumed = next(e for e in d.events if e.kind == "resumed" and e.channel == "overload")
    silent = [e for e in d.events if e.kind == "silent"]
    assert [(e.robot, e.t) for e in silent] == [("r5", resumed.t)]  # named once the fleet keeps time again
    assert ("resumed", "r5", "silence") in kinds(d) and "lost" not in {e.kind for e in d.events}


def test_lateness_counts_from_step_0_so_a_fleet_starved_in_its_warm_up_is_an_overload() -> None:
    d = star10(warmup=5.0)
    for m in overloaded_stream(700, range(50, 150)):
        d.push(m)
    d.finish()
    (overload,) = [e for e in d.events if e.kind == "overload"]
    assert overload.t == pytest.approx(0.5)  # in the warm-up: nothing judged yet, the timing is
    assert {e.kind for e in d.events} <= {"late", "overload", "resumed"}


def test_an_actuator_fault_in_an_overload_is_found_once_it_ends_within_its_settle_and_decision() -> None:
    """r7's reference residual is 6 sigma from step 200 (2 s), in the overload of 1-3 s: masked there, it is
    found after the overload ends, at the latest ``late_settle_max`` later (r7 never settles), then the decision."""
    d = star10(late_settle_max=2.0)
    for m in overloaded_stream(1200, range(100, 300), faulty={"r7": 6.0}):
        d.push(m)
    d.finish()
    overload_end = 3.0  # the late robots keep time again from step 300
    isolated = [e for e in d.events if e.kind == "isolated"]
    assert [e.robot for e in isolated] == ["r7"]
    wait = d.settings.late_settle_max + d.settings.decision_window_max
    assert overload_end < isolated[0].t <= overload_end + wait + 0.01, (overload_end, isolated[0].t)


def test_steps_skipped_to_keep_up_are_counted_in_an_overload_that_ends() -> None:
    d = star10()
    stream = overloaded_stream(800, range(0))
    events: list[Event] = []
    for m in stream:
        if (m.k, m.robot) == (200, "m"):  # the diagnoser fell behind: a second of the fleet, unjudged
            events = d.skip([m for m in stream if 200 <= m.k < 300])
        if not 200 <= m.k < 300:
            d.push(m)
    d.finish()
    assert d.shed() == dict.fromkeys(STAR10, 100)
    assert [e.kind for e in events] == ["overload"] and events[0].t == pytest.approx(2.99)
    resumed = next(e for e in d.events if e.kind == "resumed" and e.channel == "overload")
    assert 2.99 + SHED_HOLD_S <= resumed.t <= 2.99 + SHED_HOLD_S + 0.5
    assert {e.kind for e in d.events} <= {"overload", "resumed"}  # nobody silent for the skipped second


def test_steps_shed_at_the_end_count_as_done() -> None:
    """A diagnoser that sheds its last steps is done with them: a shard tells the others so and finishes (before,
    ``judged`` stayed at the last step judged, and both shards of a 5,000-star ran 20 s past the end waiting)."""
    d = star10()
    d._own_silence = False  # as a live shell
    stream = overloaded_stream(300, range(0))
    d.push_many([m for m in stream if m.k < 200])
    assert d.judged() == 199
    d.skip([m for m in stream if m.k >= 200])
    assert d.judged() == 299 and sum(d.shed().values()) == 100 * len(STAR10)


def test_finish_without_judging_counts_what_waits() -> None:
    d = star10()
    d._own_silence = False  # as a live diagnoser: r9 is not declared silent here, so the others wait for it
    for m in overloaded_stream(100, range(0)):
        if m.robot != "r9" or m.k < 50:  # r9 stops at step 50: the others' later steps wait for it
            d.push(m)
    d.finish(judge=False)
    shed = d.shed()
    assert shed["r9"] == 0 and shed["m"] == 50 and sum(shed.values()) == 9 * 50


#: The clock tolerance of a fleet at speed 1 (10 steps of 10 ms).
TOL = 0.1


def test_a_lone_robot_whose_batches_point_behind_is_a_clock_behind() -> None:
    w = ClockWatch(STAR10, TOL)
    changes = []
    for i in range(10):
        now = 100.0 + 0.1 * i
        for r in STAR10:
            change = w.observe(r, now - (0.5 if r == "r3" else 0.002), now, lag=0.001)
            if change is not None:
                changes.append(change)
    assert [(c.robot, round(c.offset, 3)) for c in changes] == [("r3", -0.5)]


@pytest.mark.parametrize("why", ["its own lag", "an overload", "a crowd", "the start"])
def test_batches_that_point_behind_for_starvation_name_no_clock(why: str) -> None:
    w = ClockWatch(STAR10, TOL)
    late = {"a crowd": STAR10[:4]}.get(why, ("r3",))  # 4 of 10 at once: a quarter of the fleet, and 3 or more
    for i in range(20):
        now = 100.0 + 0.1 * i
        for r in STAR10:
            behind = r in late
            lag = 0.8 if behind and why == "its own lag" else 0.001  # its steps start late on its own clock
            change = w.observe(r, now - (0.6 if behind else 0.002), now, lag=lag, overloaded=why == "an overload",
                               settling=why == "the start")  # fmt: skip
            assert change is None, (why, change)
    assert set(w.starved) == set(late) and all(n >= 15 for n in w.starved.values())
    if why == "the start":  # a hub's batches that waited in the router as the fleet starts; then a real skew
        changes = [w.observe("r3", 102.0 + 0.1 * i - 0.6, 102.0 + 0.1 * i, lag=0.001) for i in range(10)]
        assert [round(c.offset, 1) for c in changes if c is not None] == [-0.6]


def test_the_intake_hands_on_a_slice_at_a_time_and_sheds_what_waited_too_long() -> None:
    held = Releases()
    for i in range(50):
        held.put(10.0 + 0.1 * i, [res("m", k) for k in range(10 * i, 10 * i + 10)])
    judge, shed = held.take(now=13.0, most=100, shed_after=2.0)
    assert len(shed) == 100 and shed[0].k == 0  # due before t = 11 s: waited here more than 2 s
    assert len(judge) == 100 and judge[0].k == 100  # the first 100 residuals due after that
    judge, shed = held.take(now=13.0, most=100, shed_after=2.0)
    assert (len(judge), len(shed)) == (100, 0) and judge[0].k == 200
    assert held.next_at() == pytest.approx(13.0)
    assert len(held.drain()) == 500 - 300 and not held


def test_a_diagnoser_far_behind_stops_within_two_seconds_and_counts_what_it_did_not_judge() -> None:
    """The diagnoser's loop with 300,000 residuals due at once (a 3,000-robot fleet's second), judged one at a time
    (a timing condition is open): stopped 0.3 s in, it returns its summary within 2 s, the rest counted as shed."""
    fleet = loads(fleet_toml(load(PAPER).as_dict(), "star", 3000)).without_faults()
    bands = {r: {c: Band(0.0, 2.0 if c == "nis" else 1.0) for c in (*CHANNELS, *ISUM)} for r in fleet.ids}
    thresholds = Thresholds("synthetic", fleet.ids, bands, warmup=0.0, runs=1, isum_window=100)
    conf = {"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}  # fmt: skip
    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as session:
        shell = DiagnoserShell(fleet, thresholds, session, "f", "realtime", 1.0)
        now = time.time()
        for k in range(100):  # every robot late: the scalar path, about 20 us a residual
            shell.intake.held.put(now, [replace(res(r, k), lag_ms=1500.0) for r in fleet.ids])
        threading.Timer(0.3, shell.stop.set).start()
        began = time.monotonic()
        summary = shell.run(timeout=60.0)
        took = time.monotonic() - began
        shell.close()
    assert took < 2.0, took
    assert summary["complete"] is False and "stopped at t =" in summary["incomplete_reason"]
    judged = shell.core.received
    shed = sum(summary["shed"].values())
    assert shed > 0 and judged + shed == 300_000, (judged, shed)
