"""A standby diagnoser (``[deploy] diagnosers = 2``): who publishes, and a hand-over that loses nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fdi.diagnoser import thresholds as th
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.standby import Roles
from fdi.diagnoser.summary import event_dict
from fdi.protocol.messages import Event
from fdi.recorder.reader import read_recording
from tests.helpers import (
    SPEED,
    assert_all_gone,
    kill_as_it_runs,
    offline,
    scenario_file,
    supervisor_stopped_after,
    up_background,
)

ALARM = Event("alarm", 15.0, robot="m", channel="innov_x")
DETECTED = Event("detected", 15.0, robot="m", channel="innov_x")
ISOLATED = Event("isolated", 15.0, robot="m", candidates=("m",), channel="innov_x")


def test_the_lowest_ranked_diagnoser_alive_publishes_and_a_standby_takes_over_what_was_not_heard() -> None:
    now = [100.0]
    first, second = Roles("diagnoser"), Roles("diagnoser-2", clock=lambda: now[0])
    for roles in (first, second):
        roles.token("diagnoser", True)
        roles.token("diagnoser-2", True)
        roles.token("s1", True)  # a robot's token: not a diagnoser
    assert first.active() and not second.active()
    assert first.to_publish([ALARM, DETECTED], 15.0) == [ALARM, DETECTED]
    assert second.to_publish([ALARM, DETECTED], 15.0) == []  # held
    second.heard(ALARM)  # the first's ALARM arrived; its DETECTED was lost with it
    second.token("diagnoser", False)  # SIGKILL: its token goes
    assert not second.active()  # not yet: the own link's change may be told after the token's loss
    now[0] += 0.25
    assert second.active()
    assert second.to_publish([ISOLATED], 15.1) == [DETECTED, ISOLATED]  # nothing missing, nothing twice
    assert second.to_publish([], 15.2) == []
    second.heard(Event("cleared", 20.0, robot="m", wall=123.0))
    assert second.to_publish([Event("cleared", 20.0, robot="m", wall=456.0)], 20.0) == []  # heard: same event
    assert second.timeline(30.0) == [{"name": "diagnoser", "from": 15.0, "to": 15.1},
                                     {"name": "diagnoser-2", "from": 15.1, "to": 30.0}]  # fmt: skip


def test_a_standby_cut_off_from_its_router_does_not_take_over() -> None:
    linked = [True]
    second = Roles("diagnoser-2", connected=lambda: linked[0])
    second.token("diagnoser", True)
    linked[0] = False
    second.token("diagnoser", False)  # every other token goes when the own router link does
    assert not second.active() and second.to_publish([ALARM], 15.0) == []
    second.token("diagnoser", True)  # back with the link
    linked[0] = True
    assert not second.active()
    # Its own router goes: the tokens go with it, dated by the link's change, and stay "there" once it is back.
    now = [100.0]
    third = Roles("diagnoser-2", settle=1.0, rejoin=3.0, clock=lambda: now[0])
    third.token("diagnoser", True)
    third.token("diagnoser", False)  # heard before the transport's own close...
    third.transport()
    third.transport()  # ... and then the link is back (on the other router)
    assert not third.active() and third.active_name() == "diagnoser"
    third.token("diagnoser", True)  # it is back too
    now[0] += 2.0
    third.token("diagnoser", False)  # and now it dies, on a steady link: gone, once the grace has passed
    now[0] += 0.25
    assert third.active()


def test_tokens_heard_going_just_after_the_own_link_changed_went_with_it() -> None:
    """Zenoh tells the link's change and the tokens' loss on threads of its own: either may come first."""
    now = [100.0]
    second = Roles("diagnoser-2", settle=1.0, rejoin=3.0, clock=lambda: now[0])
    second.token("diagnoser", True)
    second.transport()  # closed ...
    second.transport()  # ... and open on the other router, 2 ms later
    now[0] += 0.05
    second.token("diagnoser", False)  # the old router's loss, told after both
    assert not second.active() and second.to_publish([ALARM], 10.0) == []
    now[0] += 0.01
    second.token("diagnoser", True)  # the first diagnoser is on the other router too
    assert not second.active() and second.to_publish([], 10.1) == []
    assert second.timeline(20.0) == [{"name": "diagnoser", "from": 10.0, "to": 20.0}]
    # A predecessor that died as the link changed: not back within rejoin s of the change, so gone.
    second.transport()
    second.transport()
    now[0] += 0.2
    second.token("diagnoser", False)
    now[0] += 2.0
    assert not second.active()
    now[0] += 1.0
    assert second.active() and second.to_publish([], 30.0) == [ALARM]
    # Cut off for longer than rejoin: back on a router, the first diagnoser has rejoin s to show its token again.
    third = Roles("diagnoser-2", settle=1.0, rejoin=3.0, clock=lambda: now[0])
    third.token("diagnoser", True)
    third.token("diagnoser", False)
    third.transport()
    now[0] += 10.0
    third.transport()
    assert not third.active()
    third.token("diagnoser", True)
    now[0] += 10.0
    assert not third.active()


def test_tokens_heard_going_just_before_the_own_link_changed_went_with_it() -> None:
    """The busy-machine order seen in CI: the primary's token went 0.1 s before this process's link closed."""
    now = [100.0]
    second = Roles("diagnoser-2", grace=0.25, clock=lambda: now[0])
    second.token("diagnoser", True)
    second.token("diagnoser", False)  # the router died: its tokens go first ...
    now[0] += 0.1
    assert not second.active() and second.to_publish([ALARM], 10.0) == []
    second.transport()  # ... then this process's link to it closes
    now[0] += 0.002
    second.transport()  # and opens on the other router
    now[0] += 0.5
    assert not second.active() and second.to_publish([], 10.5) == []
    assert second.timeline(20.0) == [{"name": "diagnoser", "from": 10.0, "to": 20.0}]


def test_a_bad_diagnoser_name_is_refused() -> None:
    for bad in ("diagnoser-1", "diagnoser-s1", "diagnoser-s2-1", "diagnoser-x", "s1"):
        with pytest.raises(ValueError, match="diagnoser, diagnoser-sS"):
            Roles(bad)


def test_a_shards_standby_takes_over_its_shard_only() -> None:
    """With shards, each shard's diagnosers decide among themselves: another shard's token changes nothing."""
    now = [100.0]
    standby = Roles("diagnoser-s2-2", clock=lambda: now[0])
    for name in ("diagnoser", "diagnoser-2", "diagnoser-s2", "diagnoser-s3"):
        standby.token(name, True)
    assert standby.active_name() == "diagnoser-s2" and not standby.active()
    standby.token("diagnoser", False)  # the first shard's first: not this shard's
    standby.token("diagnoser-s3", False)
    now[0] += 1.0
    assert not standby.active() and standby.to_publish([ALARM], 10.0) == []
    standby.token("diagnoser-s2", False)
    now[0] += 0.25
    assert standby.active() and standby.to_publish([], 10.5) == [ALARM]
    assert [d["name"] for d in standby.timeline(20.0)] == ["diagnoser-s2", "diagnoser-s2-2"]
    first_standby = Roles("diagnoser-2", clock=lambda: now[0])  # the first shard's standby: diagnoser is its first
    first_standby.token("diagnoser-s2", False)
    assert first_standby.active()


@pytest.mark.multiprocess
@pytest.mark.parametrize("killed", ["diagnoser", "diagnoser-2"])
def test_killing_either_diagnoser_leaves_the_diagnosis_whole(
    killed: str, tmp_path: Path, paper_thresholds_file: Path
) -> None:
    runs = tmp_path / "runs"
    scenario = scenario_file(tmp_path / "two.toml", {"deploy.diagnosers": 2}, duration=20.0)  # fault at 15 s
    run_dir, state = up_background(runs, scenario, "--speed", SPEED, "--thresholds", str(paper_thresholds_file))
    sup = state["supervisor_pid"]
    with supervisor_stopped_after(sup):
        kill_as_it_runs(run_dir, "m", [(8.0, killed)])  # restart = "no"
        from fdi.deploy.processes import wait_pid_exit

        assert wait_pid_exit(sup, 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["complete"], summary.get("incomplete_reason")
    assert [f["service"] for f in summary["failovers"]] == [killed]
    # The diagnosis is what one diagnoser gives the recorded residuals, uninterrupted: each event once.
    rec = read_recording(run_dir / "recording.mcap")
    _, expected = diagnose(rec.scenario, rec.trace.residuals_in_order(), th.load(paper_thresholds_file))
    assert offline(summary["events"]) == expected["events"]
    # What went out on the bus, as the recorder heard it: every event (alarms too) once, in order.
    published = offline([event_dict(e) for e in rec.events])
    assert [e for e in published if e["kind"] != "alarm"] == expected["events"]
    assert [e for e in published if e["kind"] == "alarm"] == expected["alarms"]
    assert summary["isolated"] == ["m"] and summary["false_alarms"] == []
    served = [d["name"] for d in summary["diagnosers"]]
    assert served == (["diagnoser", "diagnoser-2"] if killed == "diagnoser" else ["diagnoser"]), summary["diagnosers"]
    if killed == "diagnoser":
        assert 7.5 <= summary["diagnosers"][1]["from"] <= 10.0  # the fleet time it had judged up to
        assert "diagnoser-2 takes over" in (run_dir / "logs" / "diagnoser-2.log").read_text()
