"""The timing model: a causal inbox, measured staleness, and timing conditions in the diagnoser."""

from __future__ import annotations

from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.agents.inbox import Inbox, step_timing
from fdi.agents.sim import simulate
from fdi.agents.timing import FREEZE, INPUT_WAIT, input_wait
from fdi.base.scenario import Scenario
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.order import event_order
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Staleness, Thresholds, staleness
from fdi.protocol.links import LinkSpec
from fdi.protocol.messages import EVENT_KINDS, Event, Truth

from .helpers import CHAIN, IDS, crashed_s1, fleet_stream, res, unit_thresholds
from .helpers import settings as diag_settings

TE = 0.01


def truth(k: int) -> Truth:
    return Truth("m", k, k * TE, (float(k), 0.0, 0.0, 0.5), (0.0, 0.0))


class FixedDelay:
    """A link that delays every message by ``steps`` steps and loses those in ``lost``."""

    def __init__(self, steps: int = 0, lost: frozenset[int] = frozenset()) -> None:
        self.steps = steps
        self.lost = lost

    def extra_delay(self, t: float) -> float | None:
        return None if round(t / TE) in self.lost else self.steps * TE


def test_a_late_robot_never_sees_its_own_future() -> None:
    # The neighbour is 100 steps ahead (everything arrived); the robot catches up from step 10.
    box = Inbox(FixedDelay(), TE)
    for k in range(100):
        box.offer(truth(k), sent=float(k))
    for k in range(10, 60):
        held = box.at(k)
        assert held is not None and held.msg.k == k - 1
        assert step_timing(k, [held], TE).stale == 0


def test_link_delay_and_loss_give_age_and_staleness() -> None:
    box = Inbox(FixedDelay(steps=3, lost=frozenset({20})), TE)
    for k in range(40):
        box.offer(truth(k))
    # Delay 3: at step 30 the newest usable is step 26 (age 4, as the link allows: stale 0).
    h30 = box.at(30)
    assert h30 is not None and (h30.msg.k, step_timing(30, [h30], TE).age) == (26, 4)
    assert step_timing(30, [h30], TE).stale == 0
    # Step 20 was lost: at step 24 the robot still holds step 19, one step staler than the link allows.
    box2 = Inbox(FixedDelay(steps=3, lost=frozenset({20})), TE)
    for k in range(40):
        box2.offer(truth(k))
    h24 = box2.at(24)
    assert h24 is not None and h24.msg.k == 19
    timing = step_timing(24, [h24], TE)
    assert (timing.age, timing.stale, timing.age_ms) == (5, 1, pytest.approx(50.0))


def test_a_message_that_has_not_arrived_is_held_and_counted_stale() -> None:
    box = Inbox(FixedDelay(), TE)
    for k in range(10):
        box.offer(truth(k))
    held = box.at(15)  # steps 10-14 have not arrived yet
    assert held is not None and held.msg.k == 9
    assert step_timing(15, [held], TE).stale == 5
    for k in range(10, 15):
        box.offer(truth(k))
    later = box.at(15)
    assert later is not None and later.msg.k == 14


@settings(max_examples=60, deadline=None)
@given(
    delays=st.lists(st.integers(0, 6), min_size=30, max_size=30),
    arrived=st.integers(0, 30),
    k=st.integers(0, 40),
)
def test_inbox_is_causal_for_any_jitter(delays: list[int], arrived: int, k: int) -> None:
    class Jitter:
        def extra_delay(self, t: float) -> float:
            return delays[round(t / TE)] * TE

    box = Inbox(Jitter(), TE)
    for j in range(arrived):
        box.offer(truth(j))
    held = box.at(k)
    usable = [j for j in range(arrived) if j + 1 + delays[j] <= k]
    if not usable:
        assert held is None
    else:
        assert held is not None and held.msg.k == max(usable) <= k - 1


def test_simulator_residuals_carry_the_step_clock_timing(paper: Scenario) -> None:
    short = replace(paper.without_faults(), duration=1.0).with_link(LinkSpec("m", "s1", delay=0.03))
    trace = simulate(short)
    s1 = trace.robots["s1"].residual
    assert {m.age for m in s1[5:]} == {4} and {m.stale for m in s1} == {0}
    assert s1[10].age_ms == pytest.approx(40.0) and s1[10].lag_ms == 0.0
    m = trace.robots["m"].residual
    assert {r.age for r in m} == {0}  # no in-neighbours


def test_calibration_records_the_staleness_of_lossy_links(paper: Scenario) -> None:
    lossy = replace(paper.without_faults(), duration=8.0).with_link(LinkSpec("m", "s1", loss=0.3))
    got = staleness(simulate(lossy).residuals_in_order(), lossy.ids, 5.0, 1.0)
    assert got["m"] == Staleness() and got["s2"] == Staleness()
    assert got["s1"].max >= 2 and 0.2 < got["s1"].mean_max < 1.5


def test_a_step_waits_for_a_talking_neighbour_and_gives_up_on_a_quiet_one() -> None:
    # The neighbour spoke 10 ms before the step began: wait up to INPUT_WAIT after the step began.
    left, began = input_wait(now=100.0, began=100.0, last_arrival=99.99)
    assert (left, began) == (pytest.approx(INPUT_WAIT), 100.0)
    # A message arrived meanwhile (still not step k - 1): the deadline moves with it.
    left, _ = input_wait(now=100.2, began=100.0, last_arrival=100.15)
    assert left == pytest.approx(INPUT_WAIT - 0.05)
    # Nothing for INPUT_WAIT, woken on time: the neighbour has stopped talking.
    assert input_wait(now=100.0 + INPUT_WAIT + FREEZE / 2, began=100.0, last_arrival=99.99)[0] is None


def test_a_frozen_wait_gives_the_backlog_time_to_arrive() -> None:
    # The whole machine froze for 0.4 s while the step waited: that is no silence of the neighbour.
    now = 100.4 + INPUT_WAIT
    left, began = input_wait(now=now, began=100.0, last_arrival=99.99)
    assert left == FREEZE
    # Its backlog gets FREEZE to arrive; then the neighbour is quiet (freezes never add up).
    assert input_wait(now=now + FREEZE / 2, began=began, last_arrival=99.99)[0] == pytest.approx(FREEZE / 2)
    assert input_wait(now=now + FREEZE * 1.5, began=began, last_arrival=99.99)[0] is None


# --------------------------------------------------------------------------- the diagnoser


def diagnoser(th: Thresholds | None = None, **kw: object) -> Diagnoser:
    return Diagnoser(SignatureTable.from_adjacency(IDS, CHAIN), th or unit_thresholds(), diag_settings(**kw))


def run(d: Diagnoser, msgs: list) -> Diagnoser:  # type: ignore[type-arg]
    for m in msgs:
        d.push(m)
    d.finish()
    return d


def test_a_sensor_fault_during_stale_inputs_is_still_isolated() -> None:
    # s1's inputs go stale at step 40 and its reference drifts off; at step 60 its own x sensor fails: the
    # innovation still judges it, the reference bits of s1 and s2 are unknown. Its leader m talks on time
    # meanwhile, so the staleness is blamed on the edge m->s1 (a ``link`` event), not on a robot.
    stream = []
    for m in fleet_stream(300, {"s1": (60, 0.0, 60.0)}):
        if m.robot == "s1" and m.k >= 40:
            m = replace(m, stale=30, ref=(8.0, 0.0, 0.0, 0.0))
        if m.robot == "s2" and m.k >= 45:
            m = replace(m, ref=(8.0, 0.0, 0.0, 0.0))
        stream.append(m)
    d = run(diagnoser(detector="cusum", cusum_nu=4.0, cusum_h=10.0, nis_window=3, nis_alpha=1e-3), stream)
    kinds = [(e.kind, e.robot) for e in d.ordered_events() if e.kind != "alarm"]
    assert kinds[:4] == [("late", "s1"), ("link", "s1"), ("detected", "s1"), ("isolated", "s1")]
    assert [e.candidates for e in d.ordered_events() if e.kind == "link"] == [("m",)]
    assert {a.channel for a in d.alarm_onsets} == {"nis"}  # no reference alarm while masked


def test_stale_inputs_alone_are_never_blamed() -> None:
    stream = []
    for m in fleet_stream(400, {}):
        if m.robot == "s1" and 100 <= m.k < 150:
            m = replace(m, stale=m.k - 99)
        if m.robot in ("s1", "s2") and 110 <= m.k < 250:  # the physical after-effect, downstream too
            m = replace(m, ref=(6.0, 0.0, 0.0, 0.0))
        stream.append(m)
    d = run(diagnoser(detector="paper", late_settle=0.2), stream)
    kinds = [(e.kind, e.robot, e.channel) for e in d.ordered_events()]
    # m talks on time throughout: the staleness is its edge's to s1 (no robot is blamed for a link).
    assert kinds == [("late", "s1", "stale"), ("link", "s1", "stale"), ("resumed", "s1", "late")]
    resumed = d.ordered_events()[-1]
    assert resumed.t == pytest.approx(2.50 + 0.2)  # quiet from step 250 on, settled 0.2 s later
    assert d.alarm_onsets == []


def test_a_sustained_small_staleness_is_late_and_isolated_spikes_are_not() -> None:
    spikes = [replace(m, stale=8) if m.robot == "s2" and m.k % 50 == 0 else m for m in fleet_stream(300, {})]
    assert run(diagnoser(detector="paper"), spikes).events == []
    sustained = [replace(m, stale=2) if m.robot == "s2" and m.k >= 100 else m for m in fleet_stream(300, {})]
    d = run(diagnoser(detector="paper"), sustained)
    assert [(e.kind, e.robot, e.channel) for e in d.events] == [("late", "s2", "stale"), ("link", "s2", "stale")]


def test_staleness_within_calibration_is_not_late() -> None:
    base = unit_thresholds()
    calibrated = replace(base, staleness={"s1": Staleness(max=5, mean_max=0.8)})
    stream = [replace(m, stale=5 if m.k % 3 == 0 else 0) if m.robot == "s1" else m for m in fleet_stream(300, {})]
    assert run(diagnoser(calibrated, detector="paper"), stream).events == []
    assert [e.kind for e in run(diagnoser(base, detector="paper"), stream).events] == ["late", "link"]


def test_a_step_that_starts_too_late_is_late_by_lag() -> None:
    stream = [replace(m, lag_ms=1500.0) if m.robot == "m" and m.k == 120 else m for m in fleet_stream(200, {})]
    d = run(diagnoser(detector="paper"), stream)
    assert [(e.kind, e.robot, e.channel) for e in d.events][:1] == [("late", "m", "lag")]


def test_events_are_ordered_by_time_then_kind_then_fleet() -> None:
    events = [
        Event("isolated", 2.0, robot="s1"),
        Event("detected", 1.0, robot="s1"),
        Event("alarm", 1.0, robot="s2"),
        Event("alarm", 1.0, robot="m"),
        Event("silent", 1.0, robot="s2"),
    ]
    got = [(e.kind, e.robot) for e in event_order(events, IDS)]
    assert got == [("silent", "s2"), ("alarm", "m"), ("alarm", "s2"), ("detected", "s1"), ("isolated", "s1")]
    assert EVENT_KINDS.index("silent") < EVENT_KINDS.index("detected")


def test_unknown_reference_bits_match_anything() -> None:
    table = SignatureTable.from_adjacency(IDS, CHAIN)
    # s1's sensor fault, with s1's and s2's reference residuals not judged.
    m = table.match((0, 0, 0), (0, 1, 0), frozenset({1, 2}))
    assert m.isolated == "s1"
    # Without the mask the same pattern is not an exact signature.
    assert table.match((0, 0, 0), (0, 1, 0)).isolated is None
    # Innovation bits are never unknown.
    assert table.match((0, 0, 0), (0, 0, 0), frozenset({0, 1, 2})).isolated is None


def test_a_follower_waiting_for_a_silent_robot_is_not_silent() -> None:
    # s1 stops at step 100; s2 waits for it (no residuals) for 60 steps, then holds it stale.
    stream = []
    for m in fleet_stream(400, {}):
        if m.robot == "s1" and m.k >= 100:
            continue
        if m.robot == "s2" and m.k >= 100:
            m = replace(m, stale=m.k - 99)
        stream.append(m)
    s2_waits = [m for m in stream if m.robot == "s2" and 100 <= m.k < 160]
    others = [m for m in stream if m not in s2_waits]
    cut = next(i for i, m in enumerate(others) if m.robot == "m" and m.k == 160)
    d = run(diagnoser(detector="paper", silence=0.3, lost_after=3.0), others[:cut] + s2_waits + others[cut:])
    # s2 lagged as long as s1, but waiting for s1: only s1 is silent.
    assert [e.robot for e in d.events if e.kind == "silent"] == ["s1"]


def test_silence_is_a_wall_clock_span_at_any_speed() -> None:

    # At speed 3, 0.2 s of silence on the wall clock is 0.6 s of simulation time.
    d = Diagnoser(
        SignatureTable.from_adjacency(IDS, CHAIN),
        unit_thresholds(),
        diag_settings(silence=0.2, lost_after=0.6),
        timing_scale=3.0,
    )
    run(d, crashed_s1(n=600))
    times = {e.kind: e.t for e in d.events if e.kind in ("silent", "lost")}
    assert times == {"silent": pytest.approx(0.99 + 0.6), "lost": pytest.approx(0.99 + 1.8)}


def test_silence_timers_of_an_earlier_silence_never_fire_later() -> None:
    # s1 goes silent twice; the first silence ends before lost_after, the second lasts.
    stream = []
    for m in fleet_stream(700, {}):
        if m.robot == "s1" and (100 <= m.k < 170 or m.k >= 300):
            continue
        stream.append(m)
    d = run(diagnoser(detector="paper", silence=0.3, lost_after=1.0), stream)
    lost = [e for e in d.events if e.kind == "lost"]
    # The first silence (from step 100, back at 170) would have been lost at 1.99 s: it never is.
    assert [(e.robot, round(e.t, 2)) for e in lost] == [("s1", 3.99)]


#: A star of 10: the hub m, and its followers r1 .. r9.
STAR10 = ("m", *(f"r{i}" for i in range(1, 10)))


def star10(**kw: object) -> Diagnoser:
    """A diagnoser of :data:`STAR10` on unit thresholds: the paper's rule, the local decision, silent after 0.3 s
    and lost 1 s later (``kw``: more settings)."""
    star = tuple(tuple(1 if (j == 0 and i > 0) else 0 for j in range(10)) for i in range(10))
    settings = diag_settings(detector="paper", decision="local", silence=0.3, lost_after=1.0, **kw)
    return Diagnoser(SignatureTable.from_adjacency(STAR10, star), unit_thresholds(STAR10), settings)


def crashed_hub(d: Diagnoser, lagging: tuple[str, ...] = ()) -> Diagnoser:
    """400 steps of :data:`STAR10` into ``d``: m stops at step 150, its followers' inputs staler each step from
    then on, and ``lagging`` start their own steps 1.5 s late from step 200."""
    for k in range(400):
        for r in STAR10:
            if r == "m" and k >= 150:
                continue
            m = res(r, k)
            if r != "m" and k >= 150:
                m = replace(m, stale=k - 149, lag_ms=1500.0 if r in lagging and k >= 200 else 0.0)
            d.push(m)
    d.finish()
    return d


def test_an_overloaded_fleet_is_declared_blames_nobody_and_still_finds_a_sensor_fault() -> None:
    d = star10(late_settle=0.2)
    stream = []
    for k in range(600):
        for r in STAR10:
            if r == "r5" and 150 <= k < 250:
                continue  # starved: nothing from it for a second (silent, and lost were it not overloaded)
            behind = r in ("r1", "r2", "r3", "r4") and 100 <= k < 300  # 4 of 10 robots start their steps 1.5 s late
            m = res(r, k, ref=6.0 if behind else 0.0, nis=60.0 if r == "r6" and k >= 200 else 1.0,
                    innov=60.0 if r == "r6" and k >= 200 else 0.0)  # fmt: skip
            stream.append(replace(m, lag_ms=1500.0) if behind else m)
    for m in stream:
        d.push(m)
    d.finish()
    events = [(e.kind, e.robot, e.channel) for e in d.ordered_events() if e.kind != "alarm"]
    overloads = [e for e in d.events if e.kind == "overload"]
    assert len(overloads) == 1 and overloads[0].t == pytest.approx(1.0)
    assert set(overloads[0].candidates) <= {"r1", "r2", "r3", "r4"} and len(overloads[0].candidates) == 3
    assert ("resumed", None, "overload") in events
    assert not [e for e in events if e[0] == "lost"]  # r5 was starved, not crashed: it spoke again
    assert [e for e in events if e[0] == "isolated"] == [("isolated", "r6", "innov_x")]  # the real fault, found
    assert {a.channel for a in d.alarm_onsets} <= {"innov_x", "nis"}  # no reference alarm while overloaded


def test_a_crashed_hub_whose_followers_all_go_stale_is_lost_not_an_overload() -> None:
    # The star's hub m stops at step 150; its 9 followers keep their own time, their inputs staler each step.
    # Every one of them is late (stale), which is past overload_min: still one fault, m's, isolated as lost.
    d = crashed_hub(star10())
    kinds = [(e.kind, e.robot) for e in d.ordered_events() if e.kind != "alarm"]
    assert ("late", "r1") in kinds and ("late", "r9") in kinds  # the followers' stale inputs are seen
    assert "overload" not in {kind for kind, _ in kinds}
    lost = next(e for e in d.events if e.kind == "lost")
    assert lost.robot == "m" and lost.t == pytest.approx(1.49 + 1.0, abs=0.05)
    assert [e for e in kinds if e[0] == "isolated"] == [("isolated", "m")]


def test_followers_late_by_a_crashed_hub_count_toward_an_overload_once_their_own_steps_lag() -> None:
    # As above, and from step 200 four followers also start their own steps 1.5 s late: the fleet is overloaded.
    d = crashed_hub(star10(), lagging=("r1", "r2", "r3", "r4"))
    overloads = [e for e in d.events if e.kind == "overload"]
    assert len(overloads) == 1 and overloads[0].t == pytest.approx(2.0, abs=0.05)


def test_a_robot_still_silent_when_the_overload_ends_is_lost() -> None:
    d = star10(late_settle=0.2)
    for k in range(600):
        for r in STAR10:
            if r == "r5" and k >= 150:
                continue  # crashed for good during the overload
            behind = r in ("r1", "r2", "r3") and 100 <= k < 300
            m = res(r, k, ref=6.0 if behind else 0.0)
            d.push(replace(m, lag_ms=1500.0) if behind else m)
    d.finish()
    kinds = [(e.kind, e.robot) for e in d.ordered_events() if e.kind != "alarm"]
    lost = next(e for e in d.events if e.kind == "lost")
    resumed = next(e for e in d.events if e.kind == "resumed" and e.channel == "overload")
    assert lost.robot == "r5" and lost.t == pytest.approx(resumed.t)  # declared as the fleet keeps time again
    assert ("isolated", "r5") in kinds
