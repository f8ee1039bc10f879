"""Diagnosis at the limit, on the paper chain in the simulator: small offsets, actuator faults, persistence, two faults.

Each case is a full 30 s run diagnosed with the defaults (``isum`` detector,
``local`` decision), 3 seeds spread over two processes. The rates behind these cases
(thousands of runs) are measured with ``fdi compare`` and ``fdi mc`` (README).
"""

from __future__ import annotations

import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from typing import Any

import pytest

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.thresholds import Thresholds

pytestmark = pytest.mark.slow  # each case is a full simulated run of the paper scenario

SEEDS = (1, 2, 3)


def _run(args: tuple[Scenario, Thresholds, int]) -> dict[str, Any]:
    scenario, thresholds, seed = args
    scenario = scenario.with_seed(seed)
    return diagnose(scenario, simulate(scenario).residuals_in_order(), thresholds)[1]


def run_seeds(scenario: Scenario, thresholds: Thresholds, seeds: tuple[int, ...] = SEEDS) -> list[dict[str, Any]]:
    with ProcessPoolExecutor(max_workers=2, mp_context=get_context("fork")) as pool:
        return list(pool.map(_run, [(scenario, thresholds, s) for s in seeds]))


def with_faults(paper: Scenario, *faults: Fault) -> Scenario:
    return replace(paper, faults=faults)


def kinds(out: dict[str, Any]) -> list[tuple[str, str | None]]:
    return [(e["kind"], e.get("robot")) for e in out["events"] if e["kind"] in ("isolated", "ambiguous", "cleared")]


@pytest.mark.parametrize("faulty", ["m", "s1", "s2"])
def test_a_tenth_of_the_paper_offset_is_isolated_at_its_source_within_a_second(
    paper: Scenario, paper_thresholds: Thresholds, faulty: str
) -> None:
    scenario = with_faults(paper, Fault(faulty, "offset", "x", 0.1, 15.0))
    for seed, out in zip(SEEDS, run_seeds(scenario, paper_thresholds), strict=True):
        isolated = [e for e in out["events"] if e["kind"] == "isolated"]
        assert [e["robot"] for e in isolated] == [faulty], f"seed {seed}: {out['events']}"
        assert isolated[0]["t"] - 15.0 <= 1.0, f"seed {seed}"
        assert out["false_alarms"] == [], f"seed {seed}"


def test_the_table_rule_with_the_cusum_detector_misses_what_the_defaults_find(
    paper: Scenario, paper_thresholds: Thresholds
) -> None:
    # The same 0.1 m offsets with the cusum detector and the table rule: not one isolated within a second.
    scenario = with_faults(paper, Fault("m", "offset", "x", 0.1, 15.0)).with_detector("cusum").with_decision("table")
    for out in run_seeds(scenario, paper_thresholds):
        assert not [e for e in out["events"] if e["kind"] == "isolated" and e["t"] - 15.0 <= 1.0]


@pytest.mark.parametrize(
    ("kind", "target", "magnitude"),
    [("actuator_loss", "a", 0.8), ("actuator_loss", "a", 0.5), ("actuator_bias", "a", 0.2)],
)
def test_an_actuator_fault_that_shows_downstream_first_is_isolated_at_its_source(
    paper: Scenario, paper_thresholds: Thresholds, kind: str, target: str, magnitude: float
) -> None:
    scenario = with_faults(paper, Fault("s1", kind, target, magnitude, 15.0))
    for seed, out in zip(SEEDS, run_seeds(scenario, paper_thresholds), strict=True):
        assert out["isolated"] == ["s1"], f"seed {seed}: {out['events']}"


def test_the_decision_window_grows_for_a_fault_its_source_shows_late(
    paper: Scenario, paper_thresholds: Thresholds
) -> None:
    # Without window sums s1's own alarm comes ~3 s after s2's: the local rule waits for it, the table does not.
    scenario = with_faults(paper, Fault("s1", "actuator_loss", "a", 0.8, 15.0)).with_detector("cusum")
    local = _run((scenario, paper_thresholds, 1))
    table = _run((scenario.with_decision("table"), paper_thresholds, 1))
    assert local["detection_delay_s"]["s2"] < local["detection_delay_s"]["s1"]  # downstream first
    assert local["isolated"] == ["s1"]
    assert table["isolated"] == ["s2"]


@pytest.mark.parametrize("end", [math.inf, 20.0])
def test_an_offset_stays_isolated_while_it_is_on_and_is_cleared_once_it_ends(
    paper: Scenario, paper_thresholds: Thresholds, end: float
) -> None:
    scenario = with_faults(paper, Fault("s2", "offset", "x", 0.5, 15.0, end))
    for seed, out in zip(SEEDS, run_seeds(scenario, paper_thresholds), strict=True):
        if math.isinf(end):
            # The filter absorbs the constant bias within a second; the step stays latched.
            assert kinds(out) == [("isolated", "s2")], f"seed {seed}: {out['events']}"
        else:
            assert kinds(out) == [("isolated", "s2"), ("cleared", "s2")], f"seed {seed}: {out['events']}"
            cleared = next(e for e in out["events"] if e["kind"] == "cleared")
            assert cleared["t"] > end + paper.diagnoser.clear_after
        assert out["false_alarms"] == [], f"seed {seed}"


def test_two_sensor_faults_half_a_second_apart_are_both_isolated(paper: Scenario, paper_thresholds: Thresholds) -> None:
    scenario = with_faults(paper, Fault("m", "offset", "x", 0.3, 15.0), Fault("s2", "offset", "y", 0.3, 15.5))
    for seed, out in zip(SEEDS, run_seeds(scenario, paper_thresholds), strict=True):
        assert [r for k, r in kinds(out) if k == "isolated"] == ["m", "s2"], f"seed {seed}: {out['events']}"
        assert out["false_alarms"] == [], f"seed {seed}"


@pytest.mark.parametrize(
    "kept", [lambda k: (k // 10) % 2 == 0, lambda k: (k // 10) % 3 != 1], ids=["half", "a third lost"]
)
def test_batches_lost_on_the_way_raise_no_alarm(paper: Scenario, paper_thresholds: Thresholds, kept: Any) -> None:
    """A fault-free run whose diagnoser misses batches of 10 steps (lost on a link, or refused as too old).

    The innovations are anti-correlated: summed across the gaps they vary several
    times more than the calibrated sum of consecutive samples, and every robot used
    to be isolated. The window sums start afresh after a gap.
    """
    clean = paper.without_faults()
    residuals = [r for r in simulate(clean).residuals_in_order() if kept(r.k)]
    summary = diagnose(clean, residuals, paper_thresholds)[1]
    assert summary["alarms"] == [] and summary["events"] == []
