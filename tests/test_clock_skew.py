"""Clock faults (``clock_skew``): a robot process's wall clock off the fleet's, named by the diagnoser as that
robot's clock from its stamps, and not as a robot fault or a link."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import pytest

from fdi.agents.clock import WallClock
from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.loader import loads, parse_fault
from fdi.base.scenario import Scenario
from fdi.deploy.chaos import Row, expected
from fdi.diagnoser.clocks import CONFIRM, CONFIRM_S, ClockChange, ClockWatch
from fdi.diagnoser.conditions import TimingConditions, link_sources
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.order import Stream
from fdi.diagnoser.signatures import SignatureTable
from fdi.errors import ScenarioError
from tests.helpers import CHAIN, IDS, PAPER, SPEED, res, settings, unit_thresholds, up_json

TOL = 0.1  # the tolerance of a fleet at te = 0.01 s and speed 1: AHEAD_STEPS steps


def skewed(magnitude: float, **keys: object) -> Scenario:
    """The paper without its sensor fault, with s1's clock ``magnitude`` s off."""
    text = PAPER.read_text().split("[[faults]]")[0]
    extra = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in keys.items())
    return loads(f'{text}\n[[faults]]\nrobot = "s1"\nkind = "clock_skew"\nmagnitude = {magnitude}\n{extra}')


def test_a_clock_skew_is_a_fault_of_one_robot_process_and_needs_one() -> None:
    s = skewed(0.5, start=10.0, duration=5.0)
    (f,) = s.faults
    assert (f.robot, f.kind, f.magnitude, f.start, f.end) == ("s1", "clock_skew", 0.5, 10.0, 15.0)
    assert f.is_clock and not (f.is_link or f.is_sensor or f.explains_alarms)
    assert parse_fault(f.as_dict(), s.ids) == f  # as a command carries it
    for bad in (0.0, 5.0, -7.5):
        with pytest.raises(ScenarioError, match=r"faults\[0\]\.magnitude: expected seconds of offset, not 0"):
            skewed(bad)
    with pytest.raises(ScenarioError, match="clock_skew on s1 offsets a robot process's wall clock"):
        simulate(s)
    with pytest.raises(ScenarioError, match="lockstep: clock_skew on s1 needs the realtime clock"):
        s.pace("lockstep")
    hosted = replace(s, deploy=replace(s.deploy, robots_per_process=3))
    with pytest.raises(ScenarioError, match="clock_skew on s1, a robot of a host"):
        hosted.pace()
    assert s.pace() == ("realtime", s.deploy.speed)
    from fdi.deploy.plan import UpOptions, check_options
    from fdi.errors import UserError

    with pytest.raises(UserError, match="--robots-per-process: clock_skew on s1, whose host's robots would share"):
        check_options(s, UpOptions(PAPER, robots_per_process=3))
    assert expected(Row(10.0, "fault", "s1", fault=f), s) == "clock s1"


def test_a_wall_clock_is_off_by_the_skews_active_at_its_step() -> None:
    clock = WallClock([Fault("s1", "clock_skew", magnitude=0.5, start=10.0, end=15.0), Fault("s1", "offset")])
    assert len(clock.faults) == 1  # only the clock's own kind
    for t, offset in ((9.99, 0.0), (10.0, 0.5), (14.0, 0.5), (15.0, 0.0)):
        clock.at(t)
        assert clock.offset == offset and abs(clock() - time.time() - offset) < 0.01, t
    clock.add(Fault("s1", "clock_skew", magnitude=-0.25, start=20.0))
    clock.at(21.0)
    assert clock.offset == -0.25
    clock.clear()
    clock.at(22.0)
    assert clock.offset == 0.0


def batches(watch: ClockWatch, offsets: dict[str, float], start: float, n: int, every: float = 0.1) -> list:
    """``n`` rounds of one batch per sender, ``every`` s apart; 1 ms of latency; the changes they made."""
    out = []
    for i in range(n):
        arrived = start + i * every
        for sender, offset in offsets.items():
            if (c := watch.observe(sender, arrived - 0.001 + offset, arrived)) is not None:
                out.append((i, c))
    return out


def test_a_clock_ahead_is_named_at_its_first_batch_and_resumes_when_back() -> None:
    watch = ClockWatch(IDS, TOL)
    assert batches(watch, {"m": 0.0, "s1": 0.5, "s2": 0.0}, 100.0, 5) == [(0, ClockChange("s1", pytest.approx(0.499)))]
    assert watch.offset("s1") == pytest.approx(0.499) and watch.named() == {"s1": 0.499}
    back = batches(watch, {"m": 0.0, "s1": 0.0, "s2": 0.0}, 101.0, 5)
    assert back == [(CONFIRM - 1, ClockChange("s1", 0.0))] and watch.offset("s1") == 0.0


def test_a_clock_behind_is_named_over_batches_that_span_the_confirmation() -> None:
    watch = ClockWatch(IDS, TOL)
    changes = batches(watch, {"m": 0.0, "s1": -0.5, "s2": 0.0}, 100.0, 10)
    assert changes == [(round(CONFIRM_S / 0.1), ClockChange("s1", pytest.approx(-0.501)))]


def test_below_the_tolerance_or_a_host_nothing_is_named() -> None:
    watch = ClockWatch(IDS, TOL, hosts=("host0",))
    assert batches(watch, {"m": 0.0, "s1": 0.09, "s2": -0.09, "host0": 0.5}, 100.0, 20) == []
    # A sender of no one's is ignored: it neither counts in the fleet's reference nor costs a slot.
    for i in range(50):
        assert watch.observe(f"forged{i}", 200.0 + 9.0, 200.0) is None
    assert watch.named() == {} and watch.offsets_named() == {}


def test_a_named_clock_is_named_again_when_its_offset_moves_and_suspected_before_it_is_named() -> None:
    watch = ClockWatch(IDS, TOL)
    first = [c for _, c in batches(watch, {"m": 0.0, "s1": 0.3, "s2": 0.0}, 100.0, 3)]
    assert first == [ClockChange("s1", pytest.approx(0.299))]
    # A second skew, then one the other way: named again after CONFIRM batches each, never resumed between.
    again = [c for _, c in batches(watch, {"m": 0.0, "s1": 1.3, "s2": 0.0}, 101.0, 5)]
    assert again == [ClockChange("s1", pytest.approx(1.299))]
    assert [c for _, c in batches(watch, {"m": 0.0, "s1": -0.5, "s2": 0.0}, 102.0, 5)] == [
        ClockChange("s1", pytest.approx(-0.501))
    ]
    assert watch.offsets_named() == {"s1": -0.501}
    # Pointing behind, not named yet: a suspect, whose lag is not silence yet.
    assert batches(watch, {"m": 0.0, "s1": -0.5, "s2": -0.5}, 103.0, 2) == []
    assert watch.suspect("s2") and not watch.suspect("s1") and not watch.suspect("m")


def test_a_frozen_diagnoser_delays_every_batch_alike_and_names_no_clock() -> None:
    # Frozen for 2 s: every robot's 20 batches of that time arrive within 20 ms, interleaved, each
    # stamped up to 2 s before; then the fleet goes on as before.
    watch = ClockWatch(IDS, TOL)
    assert batches(watch, dict.fromkeys(IDS, 0.0), 100.0, 10) == []
    wake = 103.0
    for i in range(20):
        for j, r in enumerate(IDS):
            sent = 101.0 + i * 0.1
            assert watch.observe(r, sent, wake + (i * 3 + j) * 0.0003) is None, (i, r)
    assert batches(watch, dict.fromkeys(IDS, 0.0), wake + 0.1, 20) == []


def test_a_named_clock_is_no_silence_and_no_link_and_sets_not_the_fleets_time() -> None:
    table = SignatureTable.from_adjacency(IDS, CHAIN)
    core = Diagnoser(table, unit_thresholds(), settings(warmup=0.0), own_silence=False)
    # s1 runs 1 s behind on the wire (its clock); s2, which follows it, waits for it.
    core.push_many([res("m", k) for k in range(301)] + [res(r, k) for r in ("s1", "s2") for k in range(201)])
    assert core.lagging(core.fleet_time()) == ["s1"]
    (named,) = core.clock("s1", -1.0)
    assert (named.kind, named.robot, named.channel) == ("clock", "s1", "behind")
    assert core.lagging(core.fleet_time()) == []  # nor s2: it waits for s1
    assert core.clock("s1", -0.98) == []  # a new estimate of the same
    (other_way,) = core.clock("s1", 0.5)
    assert (other_way.kind, other_way.channel) == ("clock", "ahead")
    assert core.clock("s1", -1.0)[0].channel == "behind"
    (back,) = core.clock("s1", 0.0)
    assert (back.kind, back.robot, back.channel) == ("resumed", "s1", "clock")
    assert core.lagging(core.fleet_time()) == ["s1"]

    ahead = Diagnoser(table, unit_thresholds(), settings(warmup=0.0), own_silence=False)
    ahead.clock("s1", 1.0)
    ahead.push_many([res(r, k) for r in ("m", "s2") for k in range(301)] + [res("s1", k) for k in range(401)])
    assert ahead.fleet_time() == pytest.approx(3.0) and ahead.lagging(ahead.fleet_time()) == []

    conditions = TimingConditions(IDS, unit_thresholds(), settings())
    streams = {r: Stream(newest_k=100) for r in IDS}
    assert link_sources("s2", 100, ("s1",), streams, conditions) == ("s1",)  # an edge, as far as timing says
    streams["s1"].offset = -0.5
    assert link_sources("s2", 100, ("s1",), streams, conditions) == ()  # s1's clock: it takes its poses late
    assert link_sources("s1", 100, ("m",), streams, conditions) == ()  # s1 refuses m's poses as from its future


@pytest.mark.multiprocess
@pytest.mark.parametrize("channel", ["behind", "within"])
def test_up_names_a_skewed_clock_as_its_robots_and_nothing_else(
    channel: str, tmp_path: Path, paper: Scenario, paper_thresholds_file: Path
) -> None:
    speed = float(SPEED)
    tolerance = 10 * paper.te / speed  # AHEAD_STEPS steps of wall time
    magnitude = {"behind": -0.5, "within": tolerance / 3}[channel]
    scenario = tmp_path / "skew.toml"
    scenario.write_text(
        replace(paper, duration=20.0, faults=(Fault("s1", "clock_skew", magnitude=magnitude),)).to_toml()
    )
    out, _ = up_json(tmp_path / "runs", paper_thresholds_file, scenario=scenario)
    assert out["complete"] and out["isolated"] == [] and out["false_alarms"] == [], out["events"]
    kinds = [(e["kind"], e.get("robot"), e.get("channel")) for e in out["events"]]
    if channel == "within":
        assert kinds == [] and out["clocks"] == [] and out["clock_offsets_s"] == {}
        return
    assert out["clocks"] == ["s1"] and ("clock", "s1", channel) in kinds, kinds
    assert abs(out["clock_offsets_s"]["s1"] - magnitude) < 0.05
    assert not [k for k in kinds if k[0] in ("link", "silent", "lost", "isolated", "ambiguous", "detected")], kinds
    assert sum(out["diagnoser_received"].values()) == 3 * 2000  # every batch taken, none refused as from the future


@pytest.mark.multiprocess
def test_a_clock_skew_injected_at_run_time_is_named_ahead_and_resumes(
    tmp_path: Path, paper_thresholds_file: Path
) -> None:
    import json

    from fdi.deploy.processes import wait_pid_exit
    from tests.helpers import assert_all_gone, fdi, supervisor_stopped_after, up_background

    runs = tmp_path / "runs"
    scenario = tmp_path / "short.toml"
    scenario.write_text(replace(loads(PAPER.read_text()), duration=20.0).without_faults().to_toml())
    run_dir, state = up_background(runs, scenario, "--speed", SPEED, "--thresholds", str(paper_thresholds_file))
    with supervisor_stopped_after(state["supervisor_pid"]):
        bad = fdi("inject", "s1", "--kind", "clock_skew", "--magnitude", "9", "--runs-dir", str(runs), check=False)
        assert bad.returncode == 2 and "magnitude: expected seconds of offset, not 0, within +-5 s" in bad.stderr
        sent = fdi("inject", "s1", "--kind", "clock_skew", "--magnitude", "0.5", "--start", "12", "--duration", "3",
                   "--runs-dir", str(runs)).stdout  # fmt: skip
        assert "sent inject" in sent
        assert wait_pid_exit(state["supervisor_pid"], 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    kinds = [(e["kind"], e.get("robot"), e.get("channel")) for e in summary["events"]]
    assert kinds == [("clock", "s1", "ahead"), ("resumed", "s1", "clock")], kinds
    named = next(e["t"] for e in summary["events"] if e["kind"] == "clock")
    assert 11.9 <= named <= 13.0 and summary["clocks"] == ["s1"], summary["events"]
    assert summary["isolated"] == [] and summary["false_alarms"] == [] and summary["complete"]
    assert {"robot": "s1", "kind": "clock_skew", "magnitude": 0.5, "start": 12.0, "end": 15.0} in summary["faults"]
