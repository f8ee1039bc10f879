"""Link faults (``link_down``, ``link_delay``): read from a scenario, applied by the edge's receiver, and
diagnosed as a ``link`` event naming the edge, with no robot blamed."""

from __future__ import annotations

import json
import math
import tomllib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import pytest

from fdi.agents.faults import LinkFaults
from fdi.agents.inbox import Inbox, step_timing
from fdi.agents.robot import NeighbourMsg
from fdi.base.fault import Fault
from fdi.base.fleets import fleet_toml
from fdi.base.loader import loads, parse_fault
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_batch, calibration_seeds
from fdi.diagnoser.summary import format_summary
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import ScenarioError
from fdi.protocol.links import LinkModel
from fdi.protocol.messages import Truth
from tests.helpers import PAPER, sim_summary, up_json

TE = 0.01


def link_fault(kind: str = "link_down", src: str = "m", dst: str = "s1", **keys: object) -> Scenario:
    """The paper without its sensor fault, with one link fault from t = 15 s."""
    text = PAPER.read_text().split("[[faults]]")[0]
    extra = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in keys.items())
    return loads(f'{text}\n[[faults]]\nkind = "{kind}"\nfrom = "{src}"\nto = "{dst}"\nstart = 15.0\n{extra}')


def test_a_link_fault_names_an_edge_of_the_graph() -> None:
    s = link_fault(duration=5.0)
    (f,) = s.faults
    assert (f.kind, f.source, f.robot, f.start, f.end, f.edge) == ("link_down", "m", "s1", 15.0, 20.0, "m->s1")
    assert f.is_link and not (f.is_sensor or f.is_actuator or f.is_process)
    assert parse_fault(f.as_dict(), s.ids) == f  # as a command carries it, and the diagnoser reads it back
    not_an_edge = r"faults\[0\]\.to: expected an edge of the graph from 'm' \(edges: m->s1, s1->s2\), got 's2'"
    with pytest.raises(ScenarioError, match=not_an_edge):
        link_fault(dst="s2")
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.robot: unknown key"):
        link_fault(robot="s1")
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.magnitude: required key is missing"):
        link_fault("link_delay")
    with pytest.raises(ScenarioError, match=r"faults\[0\]\.duration: expected either duration or end"):
        link_fault(duration=1.0, end=20.0)
    # --fault-on moves a robot's faults, not an edge's
    assert s.with_faults_on("s2").faults == s.faults


def msg(k: int) -> NeighbourMsg:
    return Truth("m", k, k * TE, (0.0, 0.0, 0.0, 0.5), (0.0, 0.0))


def test_the_receiver_loses_what_a_down_edge_carries_and_counts_a_delay_as_staleness() -> None:
    down = Fault("s1", "link_down", start=0.2, end=0.3, source="m")
    box = Inbox(LinkModel(None, 1, "m", "s1"), TE, LinkFaults([down]))
    held = {}
    for k in range(32):  # each step: what it holds, then the neighbour's message of this step
        held[k] = box.at(k)
        box.offer(msg(k))
    assert box.lost == 10  # steps 20-29
    assert held[30].msg.k == 19  # held through the outage
    assert step_timing(30, [held[30]], TE).stale == 10
    assert held[31].msg.k == 30 and step_timing(31, [held[31]], TE).stale == 0

    delayed = Fault("s1", "link_delay", magnitude=0.05, start=0.0, source="m")
    slow = Inbox(LinkModel(None, 1, "m", "s1"), TE, LinkFaults([delayed]))
    for k in range(20):
        slow.offer(msg(k))
    held = slow.at(19)
    assert held.msg.k == 13  # usable 1 + 5 steps after it was sent
    assert step_timing(19, [held], TE).stale == 5  # the link allowed step 14: 5 steps stale
    # A link impairment the scenario runs under is not staleness: calibration saw it.
    plain = Inbox(LinkModel(None, 1, "m", "s1"), TE)
    for k in range(20):
        plain.offer(msg(k))
    assert step_timing(19, [plain.at(19)], TE).stale == 0


def _summaries(scenario: Scenario, thresholds: Thresholds, seeds: range) -> list[dict[str, object]]:
    with ProcessPoolExecutor(2) as pool:
        return list(pool.map(sim_summary, [(scenario, thresholds, s) for s in seeds]))


@pytest.mark.parametrize("edge", [("m", "s1"), ("s1", "s2")])
def test_a_down_edge_is_isolated_as_that_edge_and_no_robot_is_blamed(
    edge: tuple[str, str], paper_thresholds: Thresholds
) -> None:
    src, dst = edge
    scenario = link_fault(src=src, dst=dst)
    for seed, summary in zip(range(1, 6), _summaries(scenario, paper_thresholds, range(1, 6)), strict=True):
        links = [e for e in summary["events"] if e["kind"] == "link"]  # type: ignore[union-attr]
        assert [(e["candidates"], e["robot"]) for e in links] == [([src], dst)], (seed, summary["events"])
        assert 15.0 <= links[0]["t"] <= 17.0, seed
        assert summary["isolated"] == [] and summary["false_alarms"] == [], (seed, summary["events"])
        assert summary["links"] == [f"{src}->{dst}"]
    text = format_summary(summary, scenario)  # type: ignore[arg-type]
    assert f"link      {src}->{dst}  channel stale" in text
    assert f"injected: link_down  on {src}->{dst} from t = 15 s" in text
    assert "result: isolated nothing\n" in text and f"links: {src}->{dst} at fault (injected on {src}->{dst})" in text


def test_a_sustained_link_delay_is_a_link_and_its_end_resumes(paper_thresholds: Thresholds) -> None:
    scenario = link_fault("link_delay", magnitude=0.3, duration=5.0)
    (summary,) = _summaries(scenario, paper_thresholds, range(1, 2))
    kinds = [(e["kind"], e.get("robot"), e.get("channel")) for e in summary["events"]]  # type: ignore[union-attr]
    assert kinds[:2] == [("late", "s1", "stale"), ("link", "s1", "stale")], kinds
    assert ("resumed", "s1", "late") in kinds
    assert summary["isolated"] == [] and summary["false_alarms"] == []


def test_a_crashed_leader_is_lost_not_a_link(paper_thresholds: Thresholds) -> None:
    text = PAPER.read_text().split("[[faults]]")[0]
    scenario = loads(f'{text}\n[[faults]]\nrobot = "m"\nkind = "crash"\nstart = 15.0\n')
    (summary,) = _summaries(scenario, paper_thresholds, range(1, 2))
    kinds = [e["kind"] for e in summary["events"]]  # type: ignore[union-attr]
    assert "link" not in kinds and "lost" in kinds and summary["isolated"] == ["m"], kinds


@pytest.mark.slow
def test_a_down_edge_in_a_star_of_ten_is_that_edge() -> None:
    base = tomllib.loads(PAPER.read_text())
    star = replace(loads(fleet_toml(base, "star", 10)), duration=17.0)  # down from 15 s, a link by 15.11 s
    th = calibrate_batch(star.without_faults(), calibration_seeds(star))
    scenario = replace(star, faults=(Fault("r7", "link_down", start=15.0, end=math.inf, source="m"),))
    for summary in _summaries(scenario, th, range(1, 4)):
        links = [(e["candidates"], e["robot"]) for e in summary["events"] if e["kind"] == "link"]  # type: ignore[union-attr]
        assert links == [(["m"], "r7")], summary["events"]
        assert summary["isolated"] == [] and summary["false_alarms"] == []


def test_a_link_fault_commanded_at_run_time_goes_to_its_receiving_end(paper: Scenario) -> None:
    from fdi.agents.commands import commanded_fault
    from fdi.protocol.messages import Command

    down = {"kind": "link_down", "from": "m", "duration": 2.0}
    f = commanded_fault(Command("s1", "inject", down), "s1", 1200, paper)
    assert f is not None and (f.edge, f.start, f.end) == ("m->s1", 12.0, 14.0)
    assert commanded_fault(Command("s2", "inject", down), "s2", 1200, paper) is None  # m->s2 is no edge
    assert commanded_fault(Command("s2", "inject", down | {"to": "s1"}), "s2", 1200, paper) is None  # s1's edge


@pytest.mark.multiprocess
@pytest.mark.parametrize("per_process", [1, 3], ids=["processes", "one-host"])
def test_up_with_a_down_edge_reports_a_link_and_isolates_no_robot(
    per_process: int, tmp_path: Path, paper: Scenario, paper_thresholds_file: Path
) -> None:
    # The example on processes (m->s1, from robot to robot over Zenoh); in one host, s1->s2 gets an
    # inbox of its own inside the host, as a fault needs.
    src, dst = ("m", "s1") if per_process == 1 else ("s1", "s2")
    scenario = tmp_path / "link.toml"
    faults = (Fault(dst, "link_down", start=15.0, source=src),)
    scenario.write_text(replace(paper, duration=20.0, faults=faults).to_toml())
    out, _ = up_json(tmp_path / "runs", paper_thresholds_file, "--robots-per-process", str(per_process),
                     scenario=scenario)  # fmt: skip
    links = [e for e in out["events"] if e["kind"] == "link"]
    assert [(e["candidates"], e["robot"]) for e in links] == [([src], dst)], out["events"]
    assert 15.0 <= links[0]["t"] <= 17.0
    assert out["isolated"] == [] and out["false_alarms"] == [] and out["complete"], out["events"]
    assert out["links"] == [f"{src}->{dst}"]
    edge = out["latency_ms"][f"{src}->{dst}"]
    assert edge["n"] >= 1400 and edge["lost"] >= 450, edge  # 15 s of its 20 arrived, the rest was lost there


@pytest.mark.multiprocess
def test_a_link_fault_injected_at_run_time_is_a_link(tmp_path: Path, paper_thresholds_file: Path) -> None:
    from fdi.deploy.processes import wait_pid_exit
    from tests.helpers import SPEED, assert_all_gone, fdi, supervisor_stopped_after, up_background

    runs = tmp_path / "runs"
    run_dir, state = up_background(runs, PAPER, "--no-faults", "--speed", SPEED, "--thresholds",
                                   str(paper_thresholds_file))  # fmt: skip
    sup = state["supervisor_pid"]
    with supervisor_stopped_after(sup):
        bad = fdi("inject", "s2", "--kind", "link_down", "--from", "m", "--runs-dir", str(runs), check=False)
        assert bad.returncode == 2 and "expected an edge of the graph from 'm'" in bad.stderr
        sent = fdi("inject", "s1", "--kind", "link_down", "--from", "m", "--start", "15", "--duration", "5",
                   "--runs-dir", str(runs)).stdout  # fmt: skip
        assert "sent inject" in sent
        assert wait_pid_exit(sup, 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    links = [(e["t"], e["candidates"], e["robot"]) for e in summary["events"] if e["kind"] == "link"]
    assert [(c, r) for _, c, r in links] == [(["m"], "s1")] and 15.0 <= links[0][0] <= 17.0, summary["events"]
    assert ("resumed", "s1") in [(e["kind"], e.get("robot")) for e in summary["events"]]  # the edge came back
    assert summary["isolated"] == [] and summary["false_alarms"] == [] and summary["complete"]
    assert {"kind": "link_down", "from": "m", "to": "s1", "start": 15.0, "end": 20.0} in summary["faults"]
