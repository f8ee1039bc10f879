"""Diagnoser shards (``fdi.diagnoser.shards``): the fleet cut along its graph, each part judged by a diagnoser
of its own, and their events merged into the one diagnosis a single diagnoser makes.

The 40-robot tree of these tests is cut into 3 shards; its faults sit on both sides of the cut edges, and the
master's reaches every shard. One test runs shards as processes (``fdi up --diagnoser-shards``), with a standby
each, on a 12-tree.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from fdi.agents.sim import simulate
from fdi.api import generate
from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.deploy.plan import diagnosers_of
from fdi.deploy.processes import wait_pid_exit
from fdi.diagnoser import thresholds as th
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.diagnoser.order import event_order
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.shards import ShardDiagnoser, ShardPlan, diagnose_sharded, merge, partition
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.summary import event_dict
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.diagnosers import diagnoser_role
from fdi.protocol.messages import Event, Residual
from fdi.recorder.reader import read_recording

from .helpers import assert_all_gone, kill_as_it_runs, offline, supervisor_stopped_after, up_background


def _table(topology: str, robots: int) -> SignatureTable:
    _, sc = generate(topology, robots)
    return SignatureTable.from_inputs(sc.ids, sc.inputs)


@pytest.mark.parametrize(("topology", "shards", "most_cut"), [("chain", 3, 2), ("tree", 3, 3), ("ring", 4, 4)])
def test_a_fleet_is_cut_into_balanced_parts_along_its_graph(topology: str, shards: int, most_cut: int) -> None:
    table = _table(topology, 40)
    plan = ShardPlan.of(table, shards)
    assert sorted(r for part in plan.parts for r in part) == sorted(table.robots)  # every robot, once
    assert all(0.8 * 40 / shards <= len(part) <= 1.2 * 40 / shards + 1 for part in plan.parts), plan.parts
    assert len(plan.cut) <= most_cut, plan.cut  # a stretch of a chain or ring per part; mostly whole subtrees
    where = {r: plan.shard_of(r) for r in table.robots}
    assert all(where[a] != where[b] for a, b in plan.cut)
    every_edge = [(src, r) for r in table.robots for src in table.in_neighbours(r)]
    assert sum(where[a] != where[b] for a, b in every_edge) == len(plan.cut)
    with pytest.raises(ValueError, match="diagnoser_shards: expected 1 to 40"):
        partition(table, 41)


@pytest.fixture(scope="module")
def tree() -> tuple[Scenario, Thresholds, list[Residual]]:
    """The 40-tree, three offsets: the master's (shard 0, reaching every shard), r4's (shard 1, below the cut
    r1 -> r4) and r2's (shard 2, below m -> r2); stepped as hosts step it, 22 s."""
    _, sc = generate("tree", 40)
    faults = (Fault("r4", "offset", "y", 0.5, 12.0), Fault("m", "offset", "x", 0.5, 15.0),
              Fault("r2", "offset", "x", 0.5, 19.0))  # fmt: skip
    sc = replace(sc, faults=faults, duration=22.0)
    plan = ShardPlan.of(SignatureTable.from_inputs(sc.ids, sc.inputs), 3)
    assert [plan.shard_of(r) for r in ("m", "r4", "r2")] == [0, 1, 2]
    assert {("r1", "r4"), ("m", "r2")} <= set(plan.cut)
    return sc, calibrate_scenario(sc), simulate(sc, robots_per_host=40).residuals_in_order()


def test_sharded_events_equal_one_diagnosers_bitwise(tree: tuple[Scenario, Thresholds, list[Residual]]) -> None:
    sc, th, residuals = tree
    single, one = diagnose(sc, residuals, th)
    shards, merged = diagnose_sharded(sc, residuals, th, 3)
    ours = event_order(merge([d.events for d in shards], sc.ids), sc.ids)
    assert ours == event_order(single.events, sc.ids)  # every field of every event, alarms included
    assert merged["isolated"] == one["isolated"] == ["r4", "m", "r2"]
    assert merged["false_alarms"] == one["false_alarms"] and merged["events"] == one["events"]
    # The master's fault fires the reference residuals of shard 2's robots before r2's own fault: shard 2 says
    # so, naming m. (Shard 1's episode was decided on r4's fault already: like one diagnoser's, it takes them in.)
    explained = merged["shards"]["explained"]
    assert not explained[0] and not explained[1], explained
    assert [e["robot"] for e in explained[2]] == ["m"] and 15.0 < explained[2][0]["t"] < 19.0, explained
    assert sum(len(d.table.robots) for d in shards) == 40 and len(shards) == 3


def test_without_the_other_shards_verdicts_a_shard_blames_its_own_robots(
    tree: tuple[Scenario, Thresholds, list[Residual]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """What the exchange of verdicts is for: alone, a shard takes the alarms of a fault upstream of its cut for
    a fault of its own most upstream robots."""
    sc, th, residuals = tree
    monkeypatch.setattr(ShardDiagnoser, "upstream", lambda self, event: None)
    _, alone = diagnose_sharded(sc, residuals, th, 3)
    starts = {f.robot: f.start for f in sc.faults}
    verdicts = [e for e in alone["events"] if e["kind"] in ("isolated", "ambiguous")]
    wrong = [e for e in verdicts if e["kind"] == "ambiguous" or e["t"] < starts.get(e["robot"], float("inf"))]
    assert wrong and all(e.get("channel") is None for e in wrong), verdicts  # decided on reference alarms alone


def test_the_merged_episode_opens_once_and_clears_when_every_shard_has() -> None:
    a, b = Event("detected", 1.0, robot="m"), Event("detected", 2.0, robot="r2")
    iso_a, iso_b = (
        Event("isolated", 1.0, robot="m", channel="nis", candidates=("m",)),
        Event("isolated", 2.0, robot="r2", channel="nis", candidates=("r2",)),
    )
    clear_a, clear_b = (
        Event("cleared", 9.0, robot="m", candidates=("m",)),
        Event("cleared", 7.0, robot="r2", candidates=("r2",)),
    )
    told = Event("explained", 3.0, robot="m", candidates=("r4",))
    events = merge([[a, iso_a, clear_a], [b, iso_b, told, clear_b]], ("m", "r2", "r4"))
    assert [e.kind for e in events] == ["detected", "isolated", "isolated", "cleared"]
    assert events[0] is a and events[-1].t == 9.0 and events[-1].candidates == ("m", "r2") and events[-1].robot is None


@pytest.mark.multiprocess
def test_fdi_up_on_three_shards_with_standbys_diagnoses_as_one_diagnoser_through_a_takeover(tmp_path: Path) -> None:
    """Three shards of two diagnosers each, the robots in hosts of two (each host within its shard), secure mode,
    lockstep. ``diagnoser-s2`` is killed mid-run and its standby takes its shard over: the fleet's merged events
    still equal one diagnoser's over the same recorded residuals, each published once, and shard 2 (taken over)
    says m explains its alarms."""
    _, sc = generate("tree", 12)
    faults = (Fault("r2", "offset", "y", 0.5, 6.5), Fault("m", "offset", "x", 0.5, 8.0),
              Fault("r5", "offset", "x", 0.5, 11.0))  # fmt: skip
    sc = replace(sc, faults=faults, duration=14.0, deploy=replace(sc.deploy, diagnosers=2))
    parts = sc.with_diagnoser_shards(3).shards()
    assert [i for i, part in enumerate(parts) for r in part if r in ("m", "r4", "r2")] == [0, 1, 2]
    # m in the first shard, r4 in the second below the cut r1 -> r4, r2 in the third below the cut m -> r2
    path = tmp_path / "tree12.toml"
    path.write_text(sc.to_toml())
    thresholds = tmp_path / "tree12.thresholds.json"
    calibrate_scenario(sc).save(thresholds)
    run_dir, state = up_background(tmp_path / "runs", path, "--clock", "lockstep", "--diagnoser-shards", "3",
                                   "--robots-per-process", "2", "--thresholds", str(thresholds))  # fmt: skip
    with supervisor_stopped_after(state["supervisor_pid"]):
        kill_as_it_runs(run_dir, "m", [(7.0, "diagnoser-s2")])  # before m's fault reaches shard 2
        assert wait_pid_exit(state["supervisor_pid"], 240), "the run did not end"
    assert_all_gone(run_dir)
    out = json.loads((run_dir / "summary.json").read_text())
    assert out["complete"] and out["isolated"] == ["r2", "m", "r5"], out["events"]
    assert [f["service"] for f in out["failovers"]] == ["diagnoser-s2"]
    rec = read_recording(run_dir / "recording.mcap")
    _, one = diagnose(rec.scenario, rec.trace.residuals_in_order(), th.load(thresholds))
    assert offline(out["events"]) == one["events"] and offline(out["alarms"]) == one["alarms"]
    published = offline([event_dict(e) for e in rec.events])  # what went out on the bus: each event once
    assert [e for e in published if e["kind"] != "alarm"] == one["events"]
    shards = out["shards"]
    assert list(shards) == ["diagnoser", "diagnoser-s2", "diagnoser-s3"]
    assert [e["robot"] for e in shards["diagnoser-s2"]["explained"]] == ["m"], shards
    assert [d["name"] for d in shards["diagnoser-s2"]["diagnosers"]] == ["diagnoser-s2", "diagnoser-s2-2"], shards
    assert [d["name"] for d in shards["diagnoser-s3"]["diagnosers"]] == ["diagnoser-s3"], shards
    assert sum(out["diagnoser_received"].values()) == 12 * sc.steps  # every residual, each judged by one shard
    logs = {p.stem: p.read_text() for p in (run_dir / "logs").glob("diagnoser*.log")}
    assert set(logs) == {"diagnoser", "diagnoser-2", "diagnoser-s2", "diagnoser-s2-2", "diagnoser-s3", "diagnoser-s3-2"}
    assert "diagnoser-s2-2 takes over shard diagnoser-s2" in logs["diagnoser-s2-2"]
    assert all("rejected payload" not in text for text in logs.values())


def test_a_scenario_refuses_shards_it_cannot_run_naming_the_keys() -> None:
    from fdi.base.loader import loads
    from fdi.errors import ScenarioError

    _, sc = generate("tree", 12)
    base = sc.to_toml()
    assert (
        loads(base.replace("diagnoser_shards = 1", "diagnoser_shards = 3")).shards()
        == sc.with_diagnoser_shards(3).shards()
    )
    refused = {
        "deploy.diagnoser_shards: expected 1 to 12": base.replace("diagnoser_shards = 1", "diagnoser_shards = 13"),
        'needs diagnoser.decision = "local"': base.replace("diagnoser_shards = 1", "diagnoser_shards = 2").replace(
            'decision = "local"', 'decision = "table"'
        ),
    }
    for why, text in refused.items():
        with pytest.raises(ScenarioError, match=why):
            loads(text)
    both = loads(
        base.replace("diagnoser_shards = 1", "diagnoser_shards = 2").replace("diagnosers = 1\n", "diagnosers = 2\n")
    )
    assert diagnosers_of(both) == ("diagnoser", "diagnoser-2", "diagnoser-s2", "diagnoser-s2-2")  # a standby per shard
    assert [diagnoser_role(n) for n in diagnosers_of(both)] == [("diagnoser", 1), ("diagnoser", 2),
                                                                ("diagnoser-s2", 1), ("diagnoser-s2", 2)]  # fmt: skip
    hosts = sc.with_diagnoser_shards(3).with_robots_per_process(2).hosts()
    parts = sc.with_diagnoser_shards(3).shards()
    assert all(any(set(rs) <= set(p) for p in parts) for rs in hosts.values())  # a host's robots in one shard


def test_secure_mode_lets_a_later_shard_publish_its_shard_key_and_not_the_fleets_diagnosis() -> None:
    from fdi.protocol import keys
    from fdi.protocol.security import access_control

    acl = access_control("f", ("m", "r1", "r2"), diagnosers=("diagnoser", "diagnoser-2", "diagnoser-s2",
                                                             "diagnoser-s2-2"))  # fmt: skip
    puts = {r["id"]: set(r["key_exprs"]) for r in acl["rules"] if r["id"].endswith("-put")}
    for first, later in (("diagnoser", "diagnoser-s2"), ("diagnoser-2", "diagnoser-s2-2")):  # a standby as its first
        assert {keys.shard("f", "diagnoser"), keys.diagnosis("f"), keys.summary("f"), "fdi/f/cmd/*"} <= puts[
            f"{first}-put"
        ]
        assert (
            keys.shard("f", "diagnoser-s2") in puts[f"{later}-put"]
            and keys.shard("f", "diagnoser") not in puts[f"{later}-put"]
        )
        assert not puts[f"{later}-put"] & {keys.diagnosis("f"), keys.summary("f"), "fdi/f/cmd/*"}
    assert keys.shard("f", "diagnoser-s2-2") not in puts["diagnoser-s2-2-put"]  # the shard's key, not its own


def test_a_shards_message_about_another_shards_robots_or_a_summary_that_cannot_be_joined_is_refused() -> None:
    from fdi.diagnoser.shard_link import _beyond
    from fdi.protocol.messages import Progress, Summary

    part = frozenset({"r2", "r5"})
    assert _beyond(Event("isolated", 9.0, robot="r2", channel="nis", candidates=("r2",)), part) is None
    assert _beyond(Event("explained", 9.0, robot="m", candidates=("r2", "r5")), part) is None  # m: the explanation
    assert "about m, robots of another shard" in str(
        _beyond(Event("isolated", 9.0, robot="m", candidates=("m",)), part)
    )
    assert "about r4" in str(_beyond(Event("explained", 9.0, robot="m", candidates=("r4",)), part))
    assert _beyond(Progress("diagnoser-s2", 1.0, 100, 0), part) is None
    assert _beyond(Summary("f", {"rejected": {"fdi/f/m/steps": 2}, "crashed": []}), part) is None
    assert "rejected: expected dict" in str(_beyond(Summary("f", {"rejected": [1]}), part))
    assert "expected counts" in str(_beyond(Summary("f", {"rejected": {"k": -1}}), part))
