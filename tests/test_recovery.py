"""Recovery: the fleet acts on its diagnosis (``fdi.diagnoser.recovery``, ``fdi.agents.accommodation``).

The paper's fault is accommodated and every body goes back to the path, in ``fdi sim`` and in ``fdi up``;
the rule that acts is stricter than the one that reports (no action without a fault, none on a kind the
identification gets wrong); an action is undone when its fault ends. A lost robot's followers are
re-routed to its nearest healthy in-neighbours, or to the path, and back when it is heard again.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fdi.agents.accommodation import Accommodation
from fdi.agents.sim import simulate as run_sim
from fdi.api import diagnose, read_recording, simulate
from fdi.base.fault import Fault
from fdi.base.loader import load, loads
from fdi.base.scenario import Scenario
from fdi.base.trace import Trace
from fdi.diagnoser.identify import Answer
from fdi.diagnoser.recovery import Recovery, command_of
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import ScenarioError
from fdi.experiments.containment import distances
from fdi.protocol.messages import Command, Event
from tests.helpers import PAPER, up_json

BIAS = Fault("m", "actuator_bias", "omega", 0.3, 12.0)
CRASH = Fault("s1", "crash", "", 0.0, 19.0)


def off_path(scenario: Scenario, trace: Trace, after: float) -> dict[str, float]:
    """Each robot's largest distance (m) from its place on the path from ``after`` s to the end."""
    t, d = distances(scenario, trace)
    return {r: float(d[t >= after, j].max()) for j, r in enumerate(scenario.ids)}


def recovered(scenario: Scenario, thresholds: Thresholds) -> tuple[Trace, dict[str, object]]:
    run = simulate(replace(scenario, recovery=True), thresholds=thresholds)
    return run.trace, diagnose(run).to_dict()


def test_the_paper_fault_is_accommodated_and_every_body_is_back_on_the_path(
    paper: Scenario, paper_thresholds: Thresholds
) -> None:
    trace, summary = recovered(paper, paper_thresholds)
    assert summary["isolated"] == ["m"] and summary["false_alarms"] == []
    (action,) = summary["recovered"]
    assert action["robot"] == "m" and action["action"] == "accommodate offset:x" and 15.0 < action["t"] <= 16.5
    worst = off_path(paper, trace, 22.0)  # 7 s after the fault
    assert max(worst.values()) < 0.15, worst
    without = off_path(paper, run_sim(paper), 22.0)
    assert min(without.values()) > 0.4, without  # the paper's: every body stays about 0.5 m off


def test_the_diagnosis_after_the_fact_has_the_events_the_run_acted_on(
    paper: Scenario, paper_thresholds: Thresholds
) -> None:
    sc = replace(paper, recovery=True)
    run = simulate(sc, thresholds=paper_thresholds)
    again = diagnose(run).to_dict()  # offline, on the trace: the same pushes in the same order
    online = [e for e in again["events"] if e["kind"] == "recovered"]
    assert [e["channel"] for e in online] == ["accommodate offset:x"]
    assert diagnose(simulate(sc, thresholds=paper_thresholds)).to_dict()["events"] == again["events"]


def test_no_action_without_a_fault(paper: Scenario, paper_thresholds: Thresholds) -> None:
    trace, summary = recovered(paper.without_faults(), paper_thresholds)
    assert summary["recovered"] == [] and summary["false_alarms"] == []
    np.testing.assert_array_equal(trace.robots["s2"].x(), run_sim(paper.without_faults()).robots["s2"].x())


def test_an_action_is_undone_when_its_fault_ends(paper: Scenario, paper_thresholds: Thresholds) -> None:
    ends = replace(paper, faults=(replace(paper.faults[0], end=21.0),))
    trace, summary = recovered(ends, paper_thresholds)
    actions = [(a["robot"], a["action"]) for a in summary["recovered"]]
    assert actions == [("m", "accommodate offset:x"), ("m", "restore offset:x")], summary["events"]
    assert 21.0 <= summary["recovered"][1]["t"] <= 21.5  # at the end's own innovation alarm, not at ``cleared``
    worst = off_path(ends, trace, summary["recovered"][1]["t"] + 5.0)
    assert max(worst.values()) < 0.15, worst


def test_a_turn_rate_fault_is_reported_and_not_acted_on(paper: Scenario, paper_thresholds: Thresholds) -> None:
    # A 0.3 rad/s bias on m's turn rate is named right; but a 0.5 loss of it comes out a bias of -0.7 rad/s, and
    # compensating that took every body 3.5 m off the path (docs/recovery.md): turn-rate faults are reported only.
    _, summary = recovered(replace(paper, faults=(BIAS,)), paper_thresholds)
    assert summary["isolated"] == ["m"]
    assert [(i["kind"], i["target"]) for i in summary["identified"]] == [("actuator_bias", "omega")]
    assert summary["recovered"] == []


def test_a_compensated_actuator_bias_keeps_the_followers_on_the_path(paper: Scenario) -> None:
    # The accommodation itself, given the right answer (what the identification does not yet say for this
    # fault): m compensates 0.3 rad/s in its turn rate from 13 s.
    sc = replace(paper, faults=(BIAS,))
    act = Command("m", "accommodate", {"kind": "actuator_bias", "target": "omega", "magnitude": 0.3, "onset": 12.0})
    trace = run_sim(sc, on_step=lambda k, _: [act] if k == 1300 else None)
    worst, without = off_path(sc, trace, 20.0), off_path(sc, run_sim(sc), 20.0)
    assert max(worst.values()) < 0.3 < min(without.values()), (worst, without)


def test_the_rule_that_acts_is_stricter_than_the_one_that_reports() -> None:
    rec = Recovery()
    sure = Answer("offset", "x", 15.0, (0.5, 0.47, 0.53))
    assert rec.confirmed("m", "isum_x", Answer("drift", "y", 12.3, (0.26, 0.24, 0.28)), 14.0, True) is None
    assert rec.confirmed("m", "isum_x", Answer("actuator_bias", "omega", 12.0, (0.3, 0.25, 0.35)), 14.0, True) is None
    assert rec.confirmed("m", "isum_x", Answer("offset", "x", 15.0, (0.05, -0.01, 0.11)), 16.0, True) is None
    assert rec.confirmed("m", "isum_x", Answer("offset", "x", 15.0, (0.2, 0.05, 0.35)), 16.0, True) is None
    assert rec.confirmed("m", "ref_x", sure, 16.0, True) is None  # a pattern, not the robot's own evidence
    assert rec.confirmed("m", "isum_x", sure, 16.0, False) is None  # a timing condition is active
    assert rec.confirmed("m", "isum_x", Answer(None, "", 15.0, None), 16.0, True) is None
    event = rec.confirmed("m", "isum_x", sure, 16.0, True)
    assert event is not None and event.channel == "accommodate offset:x"
    assert rec.confirmed("m", "nis", sure, 16.5, True) is None  # one action per robot at a time
    cmd = command_of(event)
    assert cmd == Command("m", "accommodate", {"kind": "offset", "target": "x", "magnitude": 0.5, "onset": 15.0})
    (undo,) = rec.cleared(25.0)
    assert undo.channel == "restore offset:x"
    assert command_of(undo) == Command("m", "restore", {"kind": "offset", "target": "x"})
    assert rec.acting == {} and rec.cleared(26.0) == []


def test_a_lost_robots_follower_is_re_routed_to_the_robot_the_lost_one_followed(
    paper: Scenario, paper_thresholds: Thresholds
) -> None:
    sc = replace(paper, faults=(replace(CRASH, start=10.0),), duration=20.0)
    trace, summary = recovered(sc, paper_thresholds)
    assert summary["isolated"] == ["s1"] and summary["false_alarms"] == []
    (route,) = summary["recovered"]
    assert (route["robot"], route["action"], route["follows"]) == ("s2", "route around s1", ["m"])
    assert 11.0 < route["t"] < 13.0  # lost (lost_after) 1.5 s after it went silent
    worst, without = off_path(sc, trace, 16.0), off_path(sc, run_sim(sc), 16.0)
    assert worst["s2"] < 0.3 and without["s2"] > 5.0, (worst, without)  # without: it chases s1's last pose


def test_followers_route_past_lost_robots_to_the_path_and_back_when_one_is_heard_again() -> None:
    # m -> s1 -> s2 -> s3, and s1 -> s4.
    table = SignatureTable(("m", "s1", "s2", "s3", "s4"), ((), ("m",), ("s1",), ("s2",), ("s1",)))
    rec = Recovery()
    events, table = rec.rerouted("s1", 12.0, table, lost=True)
    assert [(e.robot, e.channel, e.candidates) for e in events] == [
        ("s2", "route around s1", ("m",)),
        ("s4", "route around s1", ("m",)),
    ]
    assert command_of(events[0]) == Command("s2", "route", {"inputs": ["m"]})
    assert "recovered s2 channel route around s1 follows m" in events[0].text()
    # The lost robot's edges stay in the table: its followers' settling is its doing.
    assert table.inputs == ((), ("m",), ("m", "s1"), ("s2",), ("m", "s1")) and table.reaches("s1", "s4")
    events, table = rec.rerouted("s2", 13.0, table, lost=True)  # past s2 and s1, both lost, to m
    assert [(e.robot, e.candidates) for e in events] == [("s3", ("m",))]
    events, table = rec.rerouted("m", 14.0, table, lost=True)  # the leader: the followers track the path
    assert [(e.robot, e.candidates) for e in events] == [("s3", ()), ("s4", ())]
    assert events[0].follows() == "the path"
    # s1 is heard again: s1, whose m was lost meanwhile, tracks the path; s4 follows it again, and so does s3 (s2,
    # what it followed, is still lost).
    events, table = rec.rerouted("s1", 20.0, table, lost=False)
    assert [(e.robot, e.channel, e.candidates) for e in events] == [
        ("s1", "route around m", ()),
        ("s3", "route back s1", ("s1",)),
        ("s4", "route back s1", ("s1",)),
    ]
    assert table.inputs[3:] == (("s1", "s2"), ("s1",))
    events, table = rec.rerouted("m", 21.0, table, lost=False)  # and s1 back to m when m is
    assert [(e.robot, e.channel, e.candidates) for e in events] == [("s1", "route back m", ("m",))]
    assert rec.rerouted("s3", 22.0, table, lost=False) == ([], table)  # never lost: nothing to undo
    assert command_of(Event("recovered", 22.0, robot="s3", channel="route around m")) == Command(
        "s3", "route", {"inputs": []}
    )


def test_an_accommodation_names_what_is_wrong_with_it() -> None:
    assert Accommodation.of({"kind": "stuck", "target": "y", "onset": 3.0}) == Accommodation("stuck", "y", 0.0, 3.0)
    with pytest.raises(ValueError, match="cannot accommodate offset:omega"):
        Accommodation.of({"kind": "offset", "target": "omega", "magnitude": 0.5, "onset": 1.0})
    with pytest.raises(ValueError, match="magnitude and onset must be numbers"):
        Accommodation.of({"kind": "offset", "target": "x", "magnitude": "big", "onset": 1.0})
    with pytest.raises(ValueError, match="finite size and onset"):
        Accommodation.of({"kind": "offset", "target": "x", "magnitude": float("nan"), "onset": 1.0})
    with pytest.raises(ValueError, match="actuator_loss of 1 is not compensated"):
        Accommodation.of({"kind": "actuator_loss", "target": "a", "magnitude": 1.0, "onset": 1.0})


def test_recovery_is_read_from_the_scenario_and_refused_by_name(paper: Scenario) -> None:
    base = 'name = "x"\n[[robots]]\nid = "m"\n'
    assert not loads(base).recovery and loads(base + "[recovery]\nenabled = true\n").recovery
    with pytest.raises(ScenarioError, match=r"recovery.enabled: expected true or false, got 'yes'"):
        loads(base + '[recovery]\nenabled = "yes"\n')
    with pytest.raises(ScenarioError, match=r"recovery.after: unknown key"):
        loads(base + "[recovery]\nafter = 1\n")
    on = replace(paper, recovery=True)
    assert loads(on.to_toml()) == on


@pytest.mark.multiprocess
def test_up_recovers_the_paper_fault_and_routes_around_a_crash_over_zenoh(
    tmp_path: Path, paper_thresholds_file: Path
) -> None:
    # The paper's fault on m (accommodated), then s1 crashes at 19 s: s2 is told to follow m instead, and it
    # subscribes to m's poses from then on. lost_after is wall-clock: 1 s is 3 s of the run at speed 3.
    paper = load(PAPER)
    sc = replace(paper, faults=(*paper.faults, CRASH), diagnoser=replace(paper.diagnoser, lost_after=1.0))
    path = tmp_path / "crash.toml"
    path.write_text(sc.to_toml())
    out, run_dir = up_json(tmp_path / "runs", paper_thresholds_file, "--recover", scenario=path)
    assert out["isolated"] == ["m", "s1"] and out["false_alarms"] == [] and out["crashed"] == ["s1"]
    actions = [(a["robot"], a["action"], a.get("follows")) for a in out["recovered"]]
    assert actions == [("m", "accommodate offset:x", None), ("s2", "route around s1", ["m"])], out["recovered"]
    rec = read_recording(run_dir / "recording.mcap")
    assert rec.scenario.recovery
    assert off_path(rec.scenario, rec.trace, 22.0)["m"] < 0.15
    assert off_path(rec.scenario, rec.trace, 28.0)["s2"] < 0.3  # 6 s after the route


def test_the_batch_refuses_recovery_by_name(paper: Scenario) -> None:
    from fdi.agents.batch import check_supported

    with pytest.raises(ScenarioError, match=r"recovery \(\[recovery\] enabled\) is not batched"):
        check_supported(replace(paper, recovery=True))


def test_a_stuck_sensor_is_dead_reckoned_from_its_onset(paper: Scenario, paper_thresholds: Thresholds) -> None:
    # The control filter goes without x, replayed from before the onset: the frozen reading never steers it.
    stuck = replace(paper, faults=(Fault("m", "stuck", "x", 0.0, 15.0),))
    trace, summary = recovered(stuck, paper_thresholds)
    assert [a["action"] for a in summary["recovered"]] == ["accommodate stuck:x"]
    worst, without = off_path(stuck, trace, 15.0), off_path(stuck, run_sim(stuck), 15.0)
    assert max(worst.values()) < 1.5 and min(without.values()) > 10.0, (worst, without)


def test_fdi_mc_recover_measures_containment_off_and_on(paper: Scenario, paper_thresholds: Thresholds) -> None:
    from fdi.api import containment

    out = containment(paper, runs=2, thresholds=paper_thresholds).to_dict()
    assert out["runs"] == 2 and out["actions"] == 2 and out["wrong_robot"] == out["wrong_kind"] == 0
    assert out["on"]["late_m_max"] < 0.15 < 0.4 < out["off"]["late_m_max"]
    assert out["off"]["contained"] == 0.0 and out["on"]["max_m_median"] < out["off"]["max_m_median"]
    assert all(r["on"]["late_m"] < 0.15 for r in out["per_run"])


def test_a_non_finite_measurement_never_reaches_the_filter(paper: Scenario) -> None:
    from fdi.agents.params import robot_params
    from fdi.agents.robot import RobotCore

    class Broken:  # a body fdi does not simulate, whose sensor sends NaN from step 100 on
        def __init__(self) -> None:
            self.k = 0

        def measure(self, t: float) -> tuple[np.ndarray, float]:
            self.k += 1
            return (np.array([t, 0.0]) if self.k <= 100 else np.array([np.nan, np.inf])), 0.0

        def truth(self) -> None:
            return None

        def command(self, x_hat: np.ndarray, u: np.ndarray, te: float) -> None:
            pass

    core = RobotCore(robot_params(paper)[0], 1, Broken())
    outs = [core.step(k, {}) for k in range(300)]
    assert core.nonfinite == 200
    assert all(o is not None and np.all(np.isfinite(o.state.x_hat)) for o in outs)
    assert [o.residual.measured for o in outs if o is not None].count(False) == 200  # a dropout: the robot's fault
