"""The paper, reproduced: Table 1 with the fault on each robot, quiet fault-free runs.

Each case is a full 30 s simulation of the paper scenario; runs are spread over the
machine's cores with a process pool.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from typing import Any

import pytest

from fdi.base.scenario import Scenario
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Thresholds

from .helpers import sim_summary

pytestmark = pytest.mark.slow

SEEDS = (1, 2, 3, 4, 5)
CLEAN_SEEDS = tuple(range(101, 111))


def run_many(jobs: list[tuple[Scenario, Thresholds, int]]) -> list[dict[str, Any]]:
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("fork")) as pool:
        return list(pool.map(sim_summary, jobs))


@pytest.mark.parametrize("faulty", ["m", "s1", "s2"])
def test_table_1_fault_is_isolated_at_its_source(paper: Scenario, paper_thresholds: Thresholds, faulty: str) -> None:
    # The table rule matches the whole pattern of the decision window: the paper's Table 1 row.
    # (The default local rule isolates at the first innovation alarm: tests/test_detection.py.)
    scenario = paper.with_faults_on(faulty).with_decision("table")
    table = SignatureTable.from_adjacency(paper.ids, paper.adjacency)
    for seed, out in zip(SEEDS, run_many([(scenario, paper_thresholds, s) for s in SEEDS]), strict=True):
        assert out["isolated"] == [faulty], f"seed {seed}: {out['events']}"
        assert out["false_alarms"] == [], f"seed {seed}"
        isolated = next(e for e in out["events"] if e["kind"] == "isolated")
        n = len(paper.ids)
        # The fired reference pattern is the table's row for the faulty robot (Table 1).
        assert isolated["signature"][:n] == list(table.reference[paper.ids.index(faulty)])
        # Detection at the source within 0.2 s of the onset.
        assert out["detection_delay_s"][faulty] is not None and out["detection_delay_s"][faulty] <= 0.2


def test_default_detector_has_no_false_alarms_on_fault_free_runs(paper: Scenario, paper_thresholds: Thresholds) -> None:
    clean = paper.without_faults()
    outs = run_many([(clean, paper_thresholds, s) for s in CLEAN_SEEDS])
    for seed, out in zip(CLEAN_SEEDS, outs, strict=True):
        assert out["events"] == [] and out["alarms"] == [], f"seed {seed}: {out['alarms'][:3]}"


def test_paper_rule_false_alarm_rate_is_measured(
    paper: Scenario, paper_thresholds: Thresholds, record_property: pytest.RecordProperty
) -> None:
    clean = replace(paper.without_faults(), diagnoser=replace(paper.diagnoser, detector="paper"))
    seeds = CLEAN_SEEDS[:4]
    outs = run_many([(clean, paper_thresholds, s) for s in seeds])
    onsets = sum(len(o["alarms"]) for o in outs)
    robot_hours = len(seeds) * len(paper.ids) * (paper.duration - paper.diagnoser.warmup) / 3600.0
    rate = onsets / robot_hours
    record_property("paper_rule_false_alarms_per_robot_hour", rate)
    print(
        f"\npaper 3-sigma rule: {onsets} false alarm onsets in {len(seeds)} fault-free runs = {rate:.0f} per robot-hour"
    )
    # Reported, not required to be zero; the summary must classify them as false alarms.
    assert all(len(o["false_alarms"]) == len(o["alarms"]) for o in outs)


def process_fault(paper: Scenario, robot: str, kind: str, end: float | None = None) -> Scenario:
    from fdi.base.fault import Fault

    return replace(paper, faults=(Fault(robot, kind, start=15.0, end=end if end is not None else float("inf")),))


@pytest.mark.parametrize(("robot", "kind", "end"), [("s1", "crash", None), ("m", "hang", 16.0)])
def test_a_silent_robot_is_isolated(
    paper: Scenario, paper_thresholds: Thresholds, robot: str, kind: str, end: float | None
) -> None:
    out = sim_summary((process_fault(paper, robot, kind, end), paper_thresholds, 1))
    events = out["events"]
    decided = [(e["kind"], e.get("robot")) for e in events if e["kind"] in ("detected", "isolated", "ambiguous")]
    assert decided[:2] == [("detected", robot), ("isolated", robot)]
    # Silence is declared `silence` (0.5 s) after the robot's last residual, before anything is blamed.
    silent = next(e for e in events if e["kind"] == "silent")
    assert silent["robot"] == robot
    assert silent["t"] == pytest.approx(15.0 + paper.diagnoser.silence, abs=0.02)
    assert events.index(silent) < next(i for i, e in enumerate(events) if e["kind"] == "detected")
    # Its follower holds stale inputs: a timing condition, never an alarm of its own.
    follower = {"m": "s1", "s1": "s2"}[robot]
    assert ("late", follower) in [(e["kind"], e.get("robot")) for e in events]
    assert not any(a["robot"] == follower for a in out["alarms"])
    lost = [e for e in events if e["kind"] == "lost"]
    if kind == "crash":  # silent for good: lost `lost_after` after its last residual, and blamed for it
        assert [e["robot"] for e in lost] == [robot]
        assert lost[0]["t"] == pytest.approx(15.0 + paper.diagnoser.lost_after, abs=0.02)
    else:  # back after 1 s: never lost, blamed because its body stood still for that second
        assert lost == [] and ("resumed", robot) in [(e["kind"], e.get("robot")) for e in events]
    assert out["false_alarms"] == []
