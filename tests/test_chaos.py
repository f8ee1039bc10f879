"""``fdi chaos``: a plan read and checked, and a live run's rows against it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fdi.base.loader import load
from fdi.deploy.chaos import expected, load_plan
from fdi.errors import ScenarioError
from tests.helpers import PAPER, ROOT, fdi

EXAMPLE = ROOT / "examples" / "chaos.toml"


def plan_file(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "plan.toml"
    path.write_text(text)
    return path


def test_a_plan_changes_its_scenario_and_each_row_says_what_it_should_give(tmp_path: Path) -> None:
    plan = load_plan(EXAMPLE, load(PAPER))
    sc = plan.scenario
    assert (sc.duration, sc.deploy.routers, sc.deploy.diagnosers, sc.faults) == (60.0, 2, 2, ())
    assert [expected(r, sc) for r in plan.rows] == [
        "failover from router", "failover from diagnoser", "link m->s1", "isolated s2"
    ]  # fmt: skip
    assert plan.rows[2].fault is not None and (plan.rows[2].fault.start, plan.rows[2].fault.end) == (30.0, 35.0)
    pauses = load_plan(plan_file(tmp_path, '[[chaos]]\nat = 5.0\npause = "s2"\nduration = 1.0\n'
                                           '[[chaos]]\nat = 2.0\nkill = "s1"\n'), load(PAPER))  # fmt: skip
    assert [(r.at, r.action, r.target) for r in pauses.rows] == [(2.0, "kill", "s1"), (5.0, "pause", "s2")]
    assert [expected(r, pauses.scenario) for r in pauses.rows] == ["lost s1", "silent s2"]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[[chaos]]\nat = 5.0\nkill = "s9"\n', r"chaos\[0\]\.kill: expected one of .*'s1'.*, got 's9'"),
        ('[[chaos]]\nat = 5.0\nkill = "diagnoser-2"\n', r"chaos\[0\]\.kill: expected one of"),  # no standby here
        ('[[chaos]]\nat = 5.0\nkill = "s1"\npause = "s2"\n', r"chaos\[0\]\.at: expected one of kill, pause or fault"),
        ('[[chaos]]\nat = 5.0\npause = "s2"\n', r"chaos\[0\]\.duration: required key is missing"),
        ('[[chaos]]\nat = 50.0\nkill = "s1"\n', r"chaos\[0\]\.at: expected a number > 0 and <= 30"),
        (
            '[[chaos]]\nat = 5.0\nfault = { kind = "link_down", from = "m", to = "s2" }\n',
            r"chaos\[0\]\.fault\.to: expected an edge of the graph",
        ),
        ('[[chaos]]\nat = 5.0\nkill = "s1"\nwhen = 3\n', r"chaos\[0\]\.when: unknown key"),
        ('[scenario]\nduration = -1.0\n[[chaos]]\nat = 5.0\nkill = "s1"\n', r"\[scenario\]: .*duration"),
        ("", "no \\[\\[chaos\\]\\] rows"),
    ],
)
def test_a_bad_plan_is_refused_by_its_row_and_key(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        load_plan(plan_file(tmp_path, text), load(PAPER))


@pytest.mark.multiprocess
def test_a_sixty_second_plan_of_a_router_a_diagnoser_a_link_and_a_sensor_matches_row_for_row(
    tmp_path: Path, paper_thresholds_file: Path
) -> None:
    out = fdi("chaos", str(PAPER), "--plan", str(EXAMPLE), "--speed", "3", "--thresholds",
              str(paper_thresholds_file), "--runs-dir", str(tmp_path / "runs"), "--json", timeout=240)  # fmt: skip
    rows = json.loads(out.stdout)
    assert [r["at"] for r in rows] == [10.0, 20.0, 30.0, 45.0]
    assert [r["expected"] for r in rows] == ["failover from router", "failover from diagnoser", "link m->s1",
                                             "isolated s2"]  # fmt: skip
    assert [r["diagnosed"] for r in rows] == ["failover from router", "failover to diagnoser-2", "link m->s1",
                                              "isolated s2"], rows  # fmt: skip
    assert all(set(r) == {"at", "fault", "expected", "diagnosed", "detect_s", "isolate_s", "lost"} for r in rows)
    # A standby's takeover is timed by the steps it had judged, which trail the fleet's progress by up to a batch.
    assert all(r["isolate_s"] is not None and -0.2 <= r["isolate_s"] <= 2.0 for r in rows), [
        (r["detect_s"], r["isolate_s"]) for r in rows
    ]
    assert all(r["lost"]["recorded_s"] <= 1.0 for r in rows), rows
    # The router's death moved both diagnosers' links at once: the standby did not take over then, only at 20 s.
    (run,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir() and not p.is_symlink()]
    summary = json.loads((run / "summary.json").read_text())
    assert [d["name"] for d in summary["diagnosers"]] == ["diagnoser", "diagnoser-2"], summary["diagnosers"]
    assert summary["complete"] and summary["isolated"] == ["s2"] and summary["links"] == ["m->s1"]
