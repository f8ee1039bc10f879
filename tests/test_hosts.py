"""Robot hosts: many robots in one process, each stepped as its own core would step it."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from fdi.agents.hostcore import EdgeInputs, HostCore
from fdi.agents.params import robot_params
from fdi.agents.sim import simulate
from fdi.base.loader import load
from fdi.base.scenario import Scenario

#: Every fault kind at once, with relative sensing noise (drawn per in-neighbour from each robot's generator).
EVERY_FAULT: dict[str, Any] = {
    "noise.relative": 0.01,
    "faults": [
        {"robot": "m", "kind": "noise", "target": "x", "magnitude": 0.1, "start": 6.0, "end": 8.0},
        {"robot": "s1", "kind": "stuck", "target": "y", "start": 7.0, "end": 9.0},
        {"robot": "s2", "kind": "dropout", "start": 10.0, "end": 10.5},
        {"robot": "s1", "kind": "intermittent", "target": "x", "magnitude": 0.2, "start": 12.0, "period": 1.0},
        {"robot": "m", "kind": "actuator_loss", "target": "a", "magnitude": 0.5, "start": 14.0},
        {"robot": "s2", "kind": "hang", "start": 20.0, "end": 21.0},
        {"robot": "s1", "kind": "crash", "start": 25.0},
    ],
}


def _worst(a: Any, b: Any) -> float:
    """The largest difference of two traces (truth, estimate, both residual families), or inf if their steps differ."""
    worst = 0.0
    for robot, ra in a.robots.items():
        rb = b.robots[robot]
        if [m.k for m in ra.residual] != [m.k for m in rb.residual]:
            return float("inf")
        for get in ("x", "x_hat", "ref", "innov"):
            x, y = getattr(ra, get)(), getattr(rb, get)()
            assert np.array_equal(np.isnan(x), np.isnan(y)), (robot, get)
            if x.size:
                worst = max(worst, float(np.nanmax(np.abs(x - y), initial=0.0)))
    return worst


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "changes"),
    [("paper", {}), ("star", {}), ("delayed", {}), ("communicated", {}), ("paper", EVERY_FAULT)],
    ids=["paper", "star", "delayed links", "communicated", "every fault"],
)
def test_a_host_steps_each_robot_as_its_own_core(name: str, changes: dict[str, Any]) -> None:
    scenario = load(name).replace(changes)
    scalar = simulate(scenario)
    for per_host in (1, 2, len(scenario.ids)):
        assert _worst(simulate(scenario, robots_per_host=per_host), scalar) < 1e-9, per_host


@pytest.mark.slow
def test_a_host_diagnoses_as_the_scalar_cores(paper: Scenario, paper_thresholds: Any) -> None:
    from fdi.diagnoser.pipeline import diagnose

    for scenario in (paper, paper.with_faults_on("s1")):
        scalar = diagnose(scenario, simulate(scenario).residuals_in_order(), paper_thresholds)[1]
        hosted = diagnose(scenario, simulate(scenario, robots_per_host=2).residuals_in_order(), paper_thresholds)[1]
        assert hosted["events"] == scalar["events"] and hosted["alarms"] == scalar["alarms"]


def test_a_fault_injected_at_run_time_acts_on_its_robot_only() -> None:
    from fdi.base.scenario import Fault

    scenario = load("paper").without_faults()
    host = HostCore(robot_params(scenario), scenario.seed)
    inputs = EdgeInputs.empty(len(host.edges))
    for k in range(50):
        step = host.step(k, inputs)
    host.inject(1, Fault("s1", "hang", start=0.5, end=0.6))
    assert [host.is_silenced(i, 55) for i in range(3)] == [False, True, False]
    assert list(host.step(55, inputs).stepped) == [True, False, True]
    host.clear_faults(1)
    assert host.step(56, inputs).stepped.all() and step.k == 49
    with pytest.raises(ValueError, match="at least one robot"):
        HostCore([], 1)
