"""Checks by meaning: messages the codec accepts but no run could have sent are named and refused."""

from __future__ import annotations

import math
import re
import time
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.meaning import RunBounds, problem, stale_send
from fdi.protocol.messages import Pose, Progress, Report, Start, Step, Steps, Summary
from fdi.protocol.receive import receive

B = RunBounds(te=0.01, steps=3000)
X = (0.1, 0.2, 0.3, 0.5)


def step(k: int = 5, **kw: object) -> Step:
    s = Step("m", k, k * 0.01, X, (0.0, 0.1), X, (0.0, 0.1), X, (0.01, -0.02), 1.5, True, X, 1, 0, 10.0, 0.5)
    return replace(s, **kw)  # type: ignore[arg-type]


def pose(k: int = 5, **kw: object) -> Pose:
    return replace(step(k).pose(), **kw)  # type: ignore[arg-type]


def report(**data: object) -> Report:
    base: dict[str, object] = {"sent": {"pose": 1}, "residuals": 3, "edges": {}, "timing": {}, "rejected": {}}
    return Report("s1", {**base, **data})


def test_plausible_messages_pass() -> None:
    now = time.time()
    assert problem(pose(), B, now) is None
    assert problem(Steps("m", (step(5), step(6), step(7))), B, now) is None
    # Not measured: NaN innovation and NIS are how that is said.
    assert problem(Steps("m", (step(8, innov=(math.nan, math.nan), nis=math.nan, measured=False),)), B, now) is None
    assert problem(Start(now + 2.0, "realtime"), B, now) is None
    assert problem(report(), B, now, ("m", "s1")) is None
    assert problem(Report("recorder", {"anything": 1}), B, now, ("m", "s1")) is None
    assert problem(Progress("s1", 0.12, 12, 0, 3), B, now) is None


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (pose(x=(math.nan, 0.0, 0.0, 0.5)), "not finite"),
        (pose(u=(math.inf, 0.0)), "not finite"),
        (pose(x_hat=(1e308 * 10, 0.0, 0.0, 0.5)), "not finite"),
        (pose(k=10**9, t=10**7), "step 1000000000 outside the run's 0..2999"),
        (pose(k=-1, t=-0.01), "step -1 outside"),
        (pose(k=5, t=math.nan), "not k \\* te"),
        (pose(k=5, t=0.5), "step 5 at t = 0.5, not k \\* te = 0.05"),
        (Steps("m", ()), "an empty batch"),
        (Steps("m", (step(5), step(7))), "step 1 is 7, not 6"),
        (Steps("m", (step(5), step(5))), "must be consecutive"),
        (Steps("m", (step(5, ref=(math.nan, 0, 0, 0)),)), "reference residual that is not finite"),
        (Steps("m", (step(5, nis=-1.0),)), "measured, but"),
        (Steps("m", (step(5, innov=(math.nan, 0.0)),)), "measured, but"),
        (Steps("m", (step(5, age=-3),)), "negative or non-finite timing"),
        (Steps("m", (step(5, lag_ms=math.inf),)), "negative or non-finite timing"),
        (Start(time.time() + 3600, "realtime"), "not within 60 s of now"),
        (Start(math.nan, "realtime"), "start time nan"),
        (Progress("s1", 1e9, 12, 0, 0), "step 12 at t = 1000000000.0, not k \\* te"),  # would fire a chaos plan early
        (Progress("s1", 0.12, 12, 0, -1), "-1 late ticks"),
    ],
)
def test_impossible_messages_are_named(msg: object, reason: str) -> None:
    why = problem(msg, B, time.time())  # type: ignore[arg-type]
    assert why is not None and re.search(reason, why), why


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        ({"residuals": None}, "residuals: expected int, got NoneType"),
        ({"residuals": True}, "residuals: expected int, got bool"),
        ({"residuals": -4}, "expected a count >= 0"),
        ({"sent": [1, 2]}, "sent: expected dict, got list"),
        ({"crashed": "yes"}, "crashed: expected a bool"),
    ],
)
def test_a_robots_report_must_carry_its_counts(data: dict[str, object], reason: str) -> None:
    why = problem(report(**data), B, time.time(), ("m", "s1"))
    assert why is not None and reason in why, why


def test_a_report_missing_a_field_is_named() -> None:
    r = report()
    del r.data["residuals"]
    why = problem(r, B, time.time(), ("m", "s1"))
    assert why == "report of 's1': residuals: expected int, got NoneType"


finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e6, max_value=1e6)
bad = st.sampled_from([math.nan, math.inf, -math.inf])


@given(st.lists(finite, min_size=12, max_size=12), st.integers(0, 11), bad, st.integers(0, 2999))
@settings(max_examples=200, deadline=None, derandomize=True)
def test_one_non_finite_value_anywhere_in_a_pose_is_refused(vals: list[float], where: int, v: float, k: int) -> None:
    p = Pose("m", k, k * 0.01, tuple(vals[:4]), tuple(vals[4:6]), tuple(vals[6:10]), tuple(vals[10:]))  # type: ignore[arg-type]
    assert problem(p, B, 0.0) is None
    vals[where] = v
    p = Pose("m", k, k * 0.01, tuple(vals[:4]), tuple(vals[4:6]), tuple(vals[6:10]), tuple(vals[10:]))  # type: ignore[arg-type]
    assert problem(p, B, 0.0) is not None


def test_old_messages_are_refused_as_replays() -> None:
    fresh = RunBounds(0.01, 3000, fresh_s=5.0)
    rejects = RejectCounter()
    key = keys.pose("f", "m")
    now = time.time()
    assert receive(key, encode(pose(), 1, now - 1.0), rejects, fresh) is not None
    assert receive(key, encode(pose(), 1, now - 60.0), rejects, fresh) is None  # recorded a minute ago
    assert receive(key, encode(pose(), 1, now + 60.0), rejects, fresh) is None  # stamped in the future
    assert receive(key, encode(pose(), 1, now - 60.0), rejects, B) is not None  # no freshness asked for
    assert rejects.counts() == {key: 2}


def test_a_receiver_s_own_backlog_is_not_refused_as_replays() -> None:
    """A receiver 8 s behind takes what was sent during its run (stamped 8 s ago); a message stamped before
    the run's start is another run's."""
    fresh = RunBounds(0.01, 3000, fresh_s=5.0)
    rejects = RejectCounter()
    key = keys.pose("f", "m")
    t0 = time.time() - 30.0
    assert (
        receive(keys.start("f"), encode(Start(t0, "realtime"), 0, t0 - 1.0), rejects, fresh) is None
    )  # the start, 31 s late
    late = RunBounds(0.01, 3000, fresh_s=5.0)
    assert (
        receive(keys.start("f"), encode(Start(t0 + 25.0, "realtime"), 0, time.time() - 4.0), rejects, late) is not None
    )
    fresh.start.saw(t0)  # as a receiver that heard its start in time
    for i in range(20):  # the backlog: each arrives 8 s after it was sent
        assert receive(key, encode(pose(), 1, time.time() - 8.0 + 0.1 * i), rejects, fresh) is not None
    assert "before the run started" in (stale_send(t0 - 6.0, time.time(), fresh) or "")
    assert receive(key, encode(pose(), 1, t0 - 6.0), rejects, fresh) is None  # another run's
    assert rejects.counts() == {keys.start("f"): 1, key: 1}


def test_receive_counts_what_it_refuses_by_meaning() -> None:
    rejects = RejectCounter()
    key = keys.pose("f", "m")
    assert receive(key, encode(pose(), 1, 0.0), rejects, B) is not None
    assert receive(key, encode(pose(x=(math.nan,) * 4), 1, 0.0), rejects, B) is None
    assert receive(key, encode(pose(x=(math.nan,) * 4), 1, 0.0), rejects) is not None  # without bounds: shape only
    assert rejects.counts() == {key: 1}


def test_a_summary_must_be_a_summary_of_this_fleet() -> None:
    good: dict[str, object] = {
        "robots": ["m", "s1"], "faults": [], "signature_table": {}, "events": [], "alarms": [], "isolated": [],
        "false_alarms": [], "detection_delay_s": {}, "complete": True,
    }  # fmt: skip
    assert problem(Summary("f", good), B, time.time(), ("m", "s1")) is None
    assert problem(Summary("f", {"forged": True}), B, time.time(), ("m", "s1")) == (
        "summary: robots: expected list, got NoneType"
    )
    other = problem(Summary("f", {**good, "robots": ["a"]}), B, time.time(), ("m", "s1"))
    assert other == "summary: robots: expected ['m', 's1'], got ['a']"
    assert "complete: expected bool" in str(problem(Summary("f", {**good, "complete": 1}), B, time.time()))


def test_events_must_have_a_finite_time_and_name_robots_of_the_fleet() -> None:
    from fdi.protocol.meaning import RunBounds, problem
    from fdi.protocol.messages import Event

    b, now, fleet = RunBounds(0.01, 3000), 0.0, ("m", "s1", "s2")
    assert problem(Event("isolated", 31.5, robot="m"), b, now, fleet) is None  # a window may close after the end
    assert problem(Event("ambiguous", 3.0, candidates=("m", "s1")), b, now, fleet) is None
    assert problem(Event("alarm", math.nan, robot="m"), b, now, fleet) == "event at t = nan"
    assert problem(Event("alarm", -1.0, robot="m"), b, now, fleet) == "event at t = -1.0"
    assert problem(Event("alarm", 1.0, robot="m", wall=math.inf), b, now, fleet) == "event with wall = inf"
    assert problem(Event("isolated", 1.0, robot="x9"), b, now, fleet) == "event about x9, not a robot of this fleet"
    assert problem(Event("ambiguous", 1.0, candidates=("m", "zz")), b, now, fleet) == (
        "event about zz, not a robot of this fleet"
    )
    assert problem(Event("isolated", 1.0, robot="x9"), b, now) is None  # a receiver that does not know the fleet
