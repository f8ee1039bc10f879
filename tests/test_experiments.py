"""Experiments at a tiny size: the sweep on the simulator and on real processes, and its resume."""

from __future__ import annotations

import csv
import itertools
import json
import statistics
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from fdi.base.loader import load
from fdi.errors import DeployError, ScenarioError, UserError
from fdi.experiments.sweep import SweepSpec, run_sweep
from fdi.experiments.sweep_points import ROW_FIELDS

from .helpers import PAPER, ROOT, scenario_file


def short_paper(tmp_path: Path) -> Path:
    """The paper scenario in 16 s, its fault on m at t = 9 s."""
    return scenario_file(tmp_path / "short.toml", {"faults[0].start": 9.0}, duration=16.0)


def median_delay(rows: list[dict[str, Any]], delay: float, robot: str) -> float:
    vals = [r["detection_delay_s"] for r in rows if r["delay_ms"] == delay and r["robot"] == robot]
    assert all(v is not None for v in vals), (delay, robot, vals)
    return statistics.median(vals)


@pytest.mark.slow
def test_sim_sweep_detection_delay_grows_with_the_link_delay(tmp_path: Path) -> None:
    scenario = short_paper(tmp_path)
    out = tmp_path / "sweep"
    proc = subprocess.run(
        [sys.executable, "-m", "fdi.cli", "sweep", str(scenario), "--backend", "sim", "--delays", "0,200",
         "--seeds", "2", "-o", str(out), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = json.loads(proc.stdout)["rows"]
    assert len(rows) == 2 * 2 * 3 and {tuple(sorted(r)) for r in rows} == {tuple(sorted(ROW_FIELDS))}
    assert "[2/4 points]" in proc.stderr  # progress, one line per point off a terminal
    # The fault on m reaches s1 and s2 later when m -> s1 is slower; m itself does not wait.
    for robot in ("s1", "s2"):
        assert median_delay(rows, 200, robot) > median_delay(rows, 0, robot) + 0.1
    assert median_delay(rows, 200, "m") == median_delay(rows, 0, "m")
    assert all(r["correct"] and r["isolated"] == ["m"] for r in rows if r["delay_ms"] == 0)
    assert all(r["measured_latency_ms"] is None for r in rows)  # the simulator measures no latency
    assert all(0.0 < r["tracking_rmse_m"] < 1.0 for r in rows)
    with (out / "rows.csv").open() as f:
        table = list(csv.DictReader(f))
    assert len(table) == 12 and table[0]["isolated"] in ("m", "")
    assert (out / "sweep.png").stat().st_size > 10_000


@pytest.mark.slow
def test_an_interrupted_sweep_resumes_without_redoing_finished_points(tmp_path: Path) -> None:
    path = short_paper(tmp_path)
    base = load(path)
    out = tmp_path / "sweep"

    def spec(delays: tuple[float, ...]) -> SweepSpec:
        return SweepSpec(path, delays, (1, 2), (("m", "s1"),), out, backend="sim", workers=1)

    first = run_sweep(spec((0.0,)), base)
    assert len(first) == 6
    with pytest.raises(UserError, match=r"holds a sweep already \(2 points\); resume \(--resume\) goes on"):
        run_sweep(spec((0.0, 100.0)), base)
    ran: list[tuple[float, int]] = []
    rows = run_sweep(
        spec((0.0, 100.0)), base, resume=True, on_point=lambda p, done, total: ran.append((p["delay_ms"], p["seed"]))
    )
    assert ran == [(100.0, 1), (100.0, 2)]  # only the points not finished before
    assert len(rows) == 12 and rows[:6] == first
    # A point cut in the middle of its line (an interrupt while writing) is simply run again.
    with (out / "points.jsonl").open("a") as f:
        f.write('{"delay_ms": 200.0, "se')
    ran.clear()
    run_sweep(spec((0.0, 100.0, 200.0)), base, resume=True, on_point=lambda p, done, total: ran.append(p["seed"]))
    assert ran == [1, 2]


@pytest.mark.multiprocess
def test_deploy_sweep_measures_the_delay_on_real_processes(tmp_path: Path) -> None:
    path = short_paper(tmp_path)
    base = load(path)
    spec = SweepSpec(path, (0.0, 150.0), (1,), (("m", "s1"),), tmp_path / "sweep", backend="deploy", speed=2.0)
    rows = run_sweep(spec, base)
    s1 = {r["delay_ms"]: r for r in rows if r["robot"] == "s1"}
    # What s1 measured on m -> s1: the transport (about a millisecond) plus the emulated 150 ms.
    assert s1[0.0]["measured_latency_ms"] < 20 and 145 <= s1[150.0]["measured_latency_ms"] < 250
    assert s1[150.0]["detection_delay_s"] > s1[0.0]["detection_delay_s"]
    assert all(r["backend"] == "deploy" and r["isolated"] == ["m"] for r in rows)
    assert [r["measured_latency_ms"] for r in rows if r["robot"] == "m"] == [None, None]  # nothing is swept into m


# --------------------------------------------------------------------------- the Monte-Carlo batch


@pytest.mark.slow
@pytest.mark.parametrize("coupling", ["sensed", "communicated", "actuator faults", "limits that bite"])
def test_the_batch_follows_the_scalar_simulator_run_for_run(tmp_path: Path, coupling: str) -> None:
    from dataclasses import replace

    import numpy as np

    from fdi.agents.sim import simulate
    from fdi.base.fault import Fault
    from fdi.experiments.mc import Batch

    faulty = coupling in ("actuator faults", "limits that bite")
    path = scenario_file(tmp_path / "paper.toml", coupling="sensed" if faulty else coupling)
    scenario = load(path)
    if coupling == "limits that bite":  # the start's turns cut, and a 2 m/s^2 bias on s1 against the speed's limit
        scenario = scenario.replace({"plant.max_turn_rate": 2.0, "plant.max_accel": 1.0, "plant.max_speed": 1.3,
                                     "faults": [{"robot": "s1", "kind": "actuator_bias", "target": "a",
                                                 "magnitude": 2.0, "start": 10.0}]})  # fmt: skip
    if coupling == "actuator faults":  # a loss on s1's acceleration, a bias on s2's turn rate that ends
        faults = (Fault("s1", "actuator_loss", "a", 0.8, 10.0), Fault("s2", "actuator_bias", "omega", 0.3, 12.0, 20.0))
        scenario = replace(scenario, faults=faults)
    seeds = [1, 2, 7]
    batch = Batch(scenario, seeds, trajectories=True)
    for _ in range(scenario.steps):
        batch.step()
    assert batch.trajectories is not None
    traj = np.stack(batch.trajectories)  # (steps, runs, robots, 4)
    for i, seed in enumerate(seeds):
        trace = simulate(scenario.with_seed(seed))
        for j, robot in enumerate(scenario.ids):
            assert np.abs(trace.robots[robot].x() - traj[:, i, j]).max() < 1e-9, (seed, robot)
    assert np.abs(traj[:, 0] - traj[:, 1]).max() > 1e-3  # different seeds, different runs


def test_batch_calibration_gives_the_scalar_bands(paper: Any, paper_thresholds: Any) -> None:
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.mc import calibrate_batch

    seeds = calibration_seeds(paper)
    # Over runs (the paper's 3 robots), and over robots (as a big fleet is stepped): the scalar bands both times.
    for over in ("runs", "robots"):
        batch_thresholds = calibrate_batch(paper, seeds, over)  # type: ignore[arg-type]
        for r in paper.ids:
            for c, band in paper_thresholds.bands[r].items():
                other = batch_thresholds.band(r, c)
                assert abs(other.mean - band.mean) <= 1e-9 * band.std and abs(other.std / band.std - 1) < 1e-9, over


@pytest.mark.slow
def test_the_batch_judges_as_the_scalar_diagnoser(paper: Any, paper_thresholds: Any) -> None:
    """Every detector, on the same runs: the batch's alarms, false alarms and isolations are the scalar diagnoser's.

    The runs are simulated once (a run's trajectory does not depend on its detector) and
    judged by each detector; the batch judges its own runs with every detector at once.
    """
    from dataclasses import replace

    from fdi.agents.sim import simulate
    from fdi.diagnoser.calibration import calibration_seeds, with_glr
    from fdi.diagnoser.pipeline import diagnose
    from fdi.experiments.mc import run_variants

    detectors = ("isum", "cusum", "persistence", "paper", "glr")
    short = paper.replace({"faults[0].start": 6.0}, duration=10.0)  # the paper's bands, its runs cut short
    thresholds = with_glr(paper_thresholds, short, calibration_seeds(short))
    for scenario in (short, short.with_faults_on("s1")):
        variants = [replace(scenario.diagnoser, detector=d) for d in detectors]
        results = run_variants(scenario, thresholds, 4, variants, first_seed=500, chunk=3)  # two chunks
        residuals = [simulate(scenario.with_seed(seed)).residuals_in_order() for seed in range(500, 504)]
        for detector, result in zip(detectors, results, strict=True):
            judged = scenario.with_detector(detector)
            summaries = [diagnose(judged.with_seed(500 + i), r, thresholds)[1] for i, r in enumerate(residuals)]
            alarms = sum(len(s["alarms"]) for s in summaries)
            assert result.alarm_onsets == alarms > 0, detector
            assert result.false_alarms == sum(len(s["false_alarms"]) for s in summaries), detector
            if detector in ("cusum", "isum", "glr"):
                # The batch's verdict is the first episode's; the scalar summary lists every episode's. They agree
                # where no false alarm opens an episode of its own (the noisier rules do, many times a run).
                isolated = sum(s["isolated"] == [scenario.faults[0].robot] for s in summaries)
                assert result.isolated == isolated, detector


@pytest.mark.slow
def test_fdi_mc_reports_false_alarms_per_robot_hour() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "fdi.cli", "mc", str(PAPER), "--no-faults", "--runs", "24", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout)
    assert out["runs"] == 24 and out["robot_hours"] == pytest.approx(24 * 3 * 25 / 3600, abs=1e-3)
    assert out["false_alarms_per_robot_hour"] == pytest.approx(out["false_alarms"] / out["robot_hours"], rel=1e-3)
    assert out["isolated_fraction"] is None  # no faults
    assert out["robot_steps_per_s"] > out["scalar_robot_steps_per_s"] > 0


def test_what_the_batch_does_not_model_is_refused_by_name(tmp_path: Path) -> None:
    from fdi.experiments.mc import check_supported

    paper = load(PAPER)
    with pytest.raises(ScenarioError, match=r"link impairments \(\[\[links\]\]\) are not batched"):
        check_supported(paper.replace(links=[{"from": "m", "to": "s1", "delay": 0.1}]))
    with pytest.raises(ScenarioError, match=r"fault noise on m\.x is not batched"):
        check_supported(paper.replace({"faults[0].kind": "noise"}))


@pytest.mark.slow
def test_compare_ranks_the_detectors_on_the_same_runs(tmp_path: Path) -> None:
    from fdi.base.scenario import DETECTORS
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.detectors import OFFSETS, ROC, compare, format_comparison
    from fdi.experiments.mc import calibrate_batch

    scenario = load(PAPER).replace({"faults[0].start": 6.0}, duration=9.0)
    thresholds = calibrate_batch(scenario, calibration_seeds(scenario), glr=True)
    c = compare(scenario, thresholds, clean_runs=24, faulty_runs=12)
    d = c["detectors"]
    assert list(d) == list(DETECTORS)
    # The per-sample rule is the noisiest, the CUSUM the quietest (measured on the same fault-free runs).
    assert d["paper"]["false_alarms_per_robot_hour"] > d["persistence"]["false_alarms_per_robot_hour"] > 0
    assert d["cusum"]["false_alarms_per_robot_hour"] < d["persistence"]["false_alarms_per_robot_hour"]
    cusum = d["cusum"]["detected_in_time_by_offset"]
    assert len(cusum) == len(OFFSETS) and cusum[0] == 0.0 and cusum[-1] == 1.0
    assert d["cusum"]["minimum_detectable_offset_m"] in OFFSETS
    assert d["cusum"]["isolated_fraction"] == 1.0 and d["cusum"]["missed"]["m"] == 0
    for det, (_, values) in ROC.items():
        points = c["roc"][det]["points"]
        assert [p["value"] for p in points] == list(values)
    # A higher CUSUM level never raises more false alarms, nor detects more.
    h = sorted(c["roc"]["cusum"]["points"], key=lambda p: p["value"])
    assert all(a["false_alarms_per_robot_hour"] >= b["false_alarms_per_robot_hour"] for a, b in itertools.pairwise(h))
    assert all(a["detected_in_time"] >= b["detected_in_time"] for a, b in itertools.pairwise(h))
    # Beside each detector's delays, the bound at its own false-alarm rate: no quiet detector finds an offset
    # within 1 s more often than the best the residuals allow (beyond the sampling of 12 runs; a noisy one
    # "finds" it by chance).
    b = c["bound"]
    for det, dd in d.items():
        best = b["fleet"]["detected_within"]["1"][det]
        found = dd["detected_in_time_by_offset"]
        quiet = dd["false_alarms_per_robot_hour"] < 1.0
        assert not quiet or all(p <= q + 0.25 for p, q in zip(found, best, strict=True)), (det, found, best)
        assert len(dd["delay_s_by_offset"]) == len(OFFSETS)
    assert b["robot"]["delay_s"]["cusum"][0] is None  # 0.02 m: beyond every detector at 0 false alarms
    assert "Lorden's delay at isum's false-alarm rate" in format_comparison(c)


@pytest.mark.slow
def test_the_campaign_confusion_of_the_paper_offsets_is_diagonal(tmp_path: Path) -> None:
    from fdi.experiments.campaign import CampaignSpec, run_campaign

    base = load(PAPER).replace(duration=20.0)
    spec = CampaignSpec(base, topologies=("chain",), couplings=("sensed", "communicated"),
                        kinds=("offset", "crash"), seeds=(1,))  # fmt: skip
    sensed, communicated = run_campaign(spec)["cases"]
    ids = sensed["robots"]
    assert ids == ["m", "r1", "r2"]
    for r in ids:  # every offset isolated at its robot, and so is every crash
        assert sensed["confusion"][r] == {c: (2 if c == r else 0) for c in [*ids, "ambiguous", "none"]}
    assert sensed["measured"]["offset"] == {r: [float(b) for b in row] for r, row in sensed["structural"].items()}
    assert not [d for d in sensed["differences"] if d["kind"] == "offset"]
    # A crash shows as its robot lost; its followers wait (stale inputs, masked): a difference, reported.
    assert sensed["measured"]["crash"]["m"] == [1.0, 0.0, 0.0]
    assert {(d["fault_on"], d["robot"]) for d in sensed["differences"]} == {("m", "r1"), ("m", "r2"), ("r1", "r2")}
    # Communicated coupling: a sensor offset fires only its own robot's reference residual. The table rule
    # calls that pattern ambiguous; the local rule isolates the robot by its own innovation.
    assert communicated["measured"]["offset"]["m"] == [1.0, 0.0, 0.0]
    assert communicated["confusion"]["m"]["m"] == 2 and communicated["confusion"]["m"]["ambiguous"] == 0


@pytest.mark.slow
def test_the_campaign_with_recovery_contains_offsets_and_reroutes_around_crashes() -> None:
    from fdi.experiments.campaign import CampaignSpec, format_campaign, run_campaign

    spec = CampaignSpec(load(PAPER), topologies=("chain",), couplings=("sensed",), kinds=("offset", "crash"),
                        seeds=(1,), recover=True)  # fmt: skip
    (case,) = run_campaign(spec)["cases"]
    offset, crash = case["recovery"]["offset"], case["recovery"]["crash"]
    assert offset["runs"] == crash["runs"] == 3 and case["recovery_wrong_robot"] == 0
    assert offset["off"]["contained"] == 0.0 and offset["on"]["contained"] == 1.0  # every body back on the path
    # A crashed robot stays where it stopped; its followers are routed around it and come back to the path.
    assert crash["on"]["late_healthy_m_max"] < 0.3 < 5.0 < crash["off"]["late_healthy_m_max"], crash
    assert crash["actions"] == 2  # r1 around m, r2 around r1 (a crash of r2 leaves no follower)
    assert "recovery, off -> on" in format_campaign({"cases": [case]})


@pytest.mark.slow
def test_report_writes_every_section_with_its_command_and_figures(tmp_path: Path) -> None:
    from fdi.experiments.report import ReportSpec, write_report

    base = scenario_file(tmp_path / "paper10.toml", {"faults[0].start": 6.0}, duration=10.0)
    index = write_report(ReportSpec(base, tmp_path / "report", size="tiny"))
    text = index.read_text()
    for heading in ("## Link delay on m->s1 (sim backend)", "## False alarms of the default detector",
                    "## Detectors compared on the same runs", "## Fault-injection campaign",
                    "## Consensus under delay: the delay margin",
                    "## Recovery: what the fleet's own diagnosis contains"):  # fmt: skip
        assert heading in text
    for command in ("`fdi sweep ", "`fdi mc ", "`fdi compare ", "`fdi campaign", "`fdi margin", " --recover --runs 2`"):
        assert command in text
    assert "Lorden's delay at isum's false-alarm rate" in text and "| Lorden's delay |" in text
    # The paper's offset, 4 s before the end: acted on, never on a robot without a fault, not contained yet.
    assert "| off | 0% |" in text and "| on | 0% |" in text and "2 actions, 0 on a robot without a fault" in text
    for figure in ("sweep/sweep.png", "compare.png", "recovery/containment.png"):
        assert f"]({figure})" in text and (index.parent / figure).stat().st_size > 10_000
    assert json.loads((index.parent / "campaign.json").read_text())["cases"][0]["topology"] == "chain"
    # The sweep's rows say what the table says: the fault reaches s1 later at 100 ms.
    rows = json.loads((index.parent / "sweep" / "rows.json").read_text())["rows"]
    s1 = {r["delay_ms"]: r["detection_delay_s"] for r in rows if r["robot"] == "s1"}
    assert s1[100.0] > s1[0.0]


@pytest.mark.slow
@pytest.mark.multiprocess
def test_the_delay_margin_matches_the_theory_of_a_late_message(tmp_path: Path) -> None:
    from fdi.experiments.margin import MarginSpec, depths, measure_margin

    base = load(PAPER).replace(duration=12.0)
    m = measure_margin(base, MarginSpec(("chain",), (0.0, 200.0, 400.0), criterion=0.5, deploy_at=(200.0,), speed=2.0))
    chain = m["fleets"]["chain"]
    assert chain["depth"] == {"m": 0, "r1": 1, "r2": 2}
    by = {row["delay_ms"]: row for row in chain["rows"]}
    for d in (200.0, 400.0):  # the follower at depth 2 runs two message ages late: twice r1's error
        sim, theory = by[d]["simulated"], by[d]["predicted"]
        for r in ("r1", "r2"):
            assert abs(sim[r] / theory[r] - 1) < 0.1, (d, r, sim, theory)
        assert sim["r2"] > 1.8 * sim["r1"]
    assert by[400.0]["simulated"]["r2"] > 2 * by[200.0]["simulated"]["r2"] * 0.9  # linear in the delay
    # A real deployment at 200 ms tracks as the simulator says.
    real = by[200.0]["deployed"]
    assert abs(real["r2"] / by[200.0]["simulated"]["r2"] - 1) < 0.1
    # The margin: between 0 and 400 ms for r2 at 0.5 m, where the theory puts it.
    assert 150 < chain["margin_ms_simulated"] < 400
    assert abs(chain["margin_ms_simulated"] - chain["margin_ms_predicted_exact"]) < 40
    assert depths(load(PAPER)) == {"m": 0, "s1": 1, "s2": 2}


def test_the_specs_refuse_what_cannot_run_naming_the_parameter(tmp_path: Path) -> None:
    from fdi.experiments.campaign import CampaignSpec
    from fdi.experiments.margin import MarginSpec

    paper = load(PAPER)

    def sweep(**kw: Any) -> SweepSpec:
        return SweepSpec.of(paper, tmp_path, **kw)

    assert (
        sweep().edges == (("m", "s1"),)
        and sweep().seeds == (1, 2, 3)
        and sweep(all_edges=True).edges[1] == ("s1", "s2")
    )
    for kw, message in (
        ({"seeds": 0}, r"^seeds: expected a count >= 1, got 0$"),
        ({"delays": "0,-5"}, r"^delays: expected milliseconds >= 0"),
        ({"delays": "0,fast"}, r"^delays: expected milliseconds separated by commas"),
        ({"edge": "s2->m"}, r"^edge: 's2->m' is not an edge of the graph \(edges: m->s1, s1->s2\)$"),
        ({"loss": 1.5}, r"^loss: expected a probability 0-1, got 1.5$"),
        ({"jitter_ms": -1.0}, r"^jitter: expected ms >= 0"),
        ({"backend": "cloud"}, r"^backend: expected one of deploy, sim, got 'cloud'$"),
        ({"speed": 0.0}, r"^speed: expected a number > 0, got 0$"),
    ):
        with pytest.raises(UserError, match=message):
            sweep(**kw)
    with pytest.raises(UserError, match=r"^topologies: 'ring' is not one of chain, star \(graphs without cycles\)$"):
        MarginSpec(topologies=("ring",))
    with pytest.raises(UserError, match=r"^deploy_at: every delay must also be one of the delays$"):
        MarginSpec(delays_ms=(0.0, 100.0), deploy_at=(200.0,))
    from fdi.experiments.detectors import parse_offsets

    assert parse_offsets("0.05, 0.1,") == (0.05, 0.1)
    for text, message in (("0.1,x", r"^offsets: expected metres separated by commas, got '0.1,x'$"),
                          ("0.1,0", r"^offsets: expected metres > 0"), ("nan", r"^offsets: expected metres > 0"),
                          ("", r"^offsets: expected metres > 0")):  # fmt: skip
        with pytest.raises(UserError, match=message):
            parse_offsets(text)
    with pytest.raises(UserError, match=r"^kinds: 'melt' is not one of offset, drift"):
        CampaignSpec(paper, kinds=("melt",))
    with pytest.raises(UserError, match=r"^couplings: expected at least one"):
        CampaignSpec(paper, couplings=())


def test_a_child_deployment_that_fails_is_an_error_with_its_cause(tmp_path: Path) -> None:
    from fdi.deploy.child import up_child

    missing = tmp_path / "gone.toml"
    with pytest.raises(
        DeployError, match=r"^fdi up \(delay 0 ms\) exited with code 2 and no summary: .*gone\.toml: cannot read"
    ):
        up_child(missing, ["--runs-dir", str(tmp_path / "runs")], 60, "delay 0 ms")
