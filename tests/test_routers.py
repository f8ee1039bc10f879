"""Two meshed routers (``[deploy] routers = 2``): every client lists both, and the run outlives either."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from fdi.deploy.processes import wait_pid_exit
from fdi.diagnoser import thresholds as th
from fdi.protocol.security import access_control, router_zid
from fdi.recorder.reader import read_recording
from tests.helpers import (
    SPEED,
    assert_all_gone,
    kill_as_it_runs,
    offline,
    scenario_file,
    sim_summary,
    supervisor_stopped_after,
    up_background,
)

#: Events about timing: a router's death may cost a robot's inputs a few steps, which is not a fault.
TIMING = ("late", "link", "silent", "resumed")


def test_the_second_router_is_a_user_of_the_first_and_the_first_is_named_by_its_id() -> None:
    acl = access_control("f", ("m", "s1"), routers=("router", "router-2"))
    mesh = next(r for r in acl["rules"] if r["id"] == "mesh")
    assert set(mesh["flows"]) == {"ingress", "egress"} and mesh["key_exprs"] == ["fdi/f/**"]
    assert {"id": "first-router", "zids": [router_zid("f", "router")]} in acl["subjects"]
    assert {"rules": ["mesh"], "subjects": ["router-2", "first-router"]} in acl["policies"]
    assert not any(r["id"] == "mesh" for r in access_control("f", ("m", "s1"))["rules"])  # one router: no link
    assert router_zid("f", "router") != router_zid("g", "router") and len(router_zid("f", "router")) == 32


@pytest.mark.multiprocess
@pytest.mark.parametrize("killed", ["router", "router-2"])
def test_killing_either_router_loses_under_a_second_and_changes_no_diagnosis(
    killed: str, tmp_path: Path, paper_thresholds_file: Path
) -> None:
    runs = tmp_path / "runs"
    scenario = scenario_file(tmp_path / "two.toml", {"deploy.routers": 2}, duration=20.0)  # fault at 15 s
    run_dir, state = up_background(runs, scenario, "--speed", SPEED, "--thresholds", str(paper_thresholds_file))
    assert len(state["router"].split(",")) == 2  # every client lists both
    with supervisor_stopped_after(state["supervisor_pid"]):
        kill_as_it_runs(run_dir, "m", [(8.0, killed)])  # secure mode, restart = "no"
        assert wait_pid_exit(state["supervisor_pid"], 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["complete"], summary.get("incomplete_reason")
    assert [f["service"] for f in summary["failovers"]] == [killed]
    # No robot's recorded steps have a hole of a second.
    rec = read_recording(run_dir / "recording.mcap")
    for robot, trace in rec.trace.robots.items():
        ks = [m.k for m in trace.residual]
        holes = [b - a - 1 for a, b in itertools.pairwise(ks) if b - a > 1]
        assert ks[-1] == rec.scenario.steps - 1 and max(holes, default=0) < 100, (robot, holes)
    # The diagnosis is the simulator's, but for what timing a failover may cost.
    expected = sim_summary((rec.scenario, th.load(paper_thresholds_file), rec.scenario.seed))
    verdicts = [e for e in offline(summary["events"]) if e["kind"] not in TIMING]
    assert verdicts == [e for e in expected["events"] if e["kind"] not in TIMING], summary["events"]
    assert summary["isolated"] == ["m"] and summary["false_alarms"] == []
