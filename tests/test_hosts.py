"""Robot hosts: many robots in one process, each stepped as its own core would step it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fdi.agents.hostcore import EdgeInputs, HostCore
from fdi.agents.params import robot_params
from fdi.agents.sim import simulate
from fdi.base.loader import load
from fdi.base.scenario import Scenario
from fdi.protocol.messages import Command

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


#: A plant whose limits cut the start's turns and a 2 m/s^2 bias on s1 (``[plant]``, ``fdi.plants.unicycle``).
LIMITED: dict[str, Any] = {
    "plant.max_turn_rate": 2.0, "plant.max_accel": 1.0, "plant.max_speed": 1.3,
    "faults": [{"robot": "s1", "kind": "actuator_bias", "target": "a", "magnitude": 2.0, "start": 10.0}],
}  # fmt: skip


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
    [("paper", {}), ("star", {}), ("delayed", {}), ("communicated", {}), ("paper", EVERY_FAULT), ("paper", LIMITED)],
    ids=["paper", "star", "delayed links", "communicated", "every fault", "limits that bite"],
)
def test_a_host_steps_each_robot_as_its_own_core(name: str, changes: dict[str, Any]) -> None:
    scenario = load(name).replace(changes)
    scalar = simulate(scenario)
    for per_host in (1, 2, len(scenario.ids)):
        assert _worst(simulate(scenario, robots_per_host=per_host), scalar) < 1e-9, per_host


#: The diagnoser's recovery, scripted by step: a stuck x on m dead-reckoned (replayed from its onset), a bias
#: compensated on s2, s2 routed around s1 (crashed) to m and back, m restored.
RECOVERY = {
    1600: Command("m", "accommodate", {"kind": "stuck", "target": "x", "magnitude": 0.0, "onset": 15.0}),
    1700: Command("s2", "accommodate", {"kind": "actuator_bias", "target": "a", "magnitude": 0.2, "onset": 16.0}),
    2000: Command("s2", "route", {"inputs": ["m"]}),
    2300: Command("s2", "route", {"inputs": ["s1"]}),
    2500: Command("m", "restore", {"kind": "stuck", "target": "x"}),
}


@pytest.mark.slow
def test_a_host_recovers_each_robot_as_its_own_core() -> None:
    scenario = load("paper").replace({
        "recovery.enabled": True, "noise.relative": 0.01,
        "faults": [{"robot": "m", "kind": "stuck", "target": "x", "start": 15.0},
                   {"robot": "s2", "kind": "actuator_bias", "target": "a", "magnitude": 0.2, "start": 16.0},
                   {"robot": "s1", "kind": "crash", "start": 19.0}],
    })  # fmt: skip

    def script(k: int, _: object) -> list[Command]:
        return [RECOVERY[k]] if k in RECOVERY else []

    scalar = simulate(scenario, on_step=script)
    for per_host in (2, 3):
        assert _worst(simulate(scenario, on_step=script, robots_per_host=per_host), scalar) < 1e-9, per_host
    # and the script did act: s2 followed m while s1 was down
    assert abs(scalar.robots["s2"].x()[2200, 0] - simulate(scenario).robots["s2"].x()[2200, 0]) > 0.1


@pytest.mark.slow
def test_a_host_diagnoses_as_the_scalar_cores(paper: Scenario, paper_thresholds: Any) -> None:
    from fdi.diagnoser.pipeline import diagnose

    for scenario in (paper, paper.with_faults_on("s1")):
        scalar = diagnose(scenario, simulate(scenario).residuals_in_order(), paper_thresholds)[1]
        hosted = diagnose(scenario, simulate(scenario, robots_per_host=2).residuals_in_order(), paper_thresholds)[1]
        assert hosted["events"] == scalar["events"] and hosted["alarms"] == scalar["alarms"]


def test_a_hosts_rows_build_the_steps_its_outputs_do() -> None:
    """``HostStep.rows().step`` (what a host publishes) equals ``Step.of`` of ``HostStep.output``, field for field,
    types included: through a dropout (NaN innovations, no measurement) and a crash."""
    from fdi.agents.timing import StepTiming
    from fdi.protocol.messages import Step

    scenario = load("paper").replace(EVERY_FAULT)
    host = HostCore(robot_params(scenario), scenario.seed)
    inputs = EdgeInputs.empty(len(host.edges))
    timing = StepTiming(1, 0, 10.0, 0.5)
    for k in range(0, scenario.steps, 7):
        step = host.step(k, inputs)
        rows, some = step.rows(), step.rows([2, 0])  # every robot, or those only (a host converts what it sends)
        for i, robot in enumerate(host.ids):
            out = step.output(i, robot, timing)
            built, reference = rows.step(i, robot, timing), Step.of(out.truth, out.state, out.residual)
            if i in (0, 2):
                assert repr(some.step(i, robot, timing)) == repr(reference), (k, robot)
            assert repr(built) == repr(reference), (k, robot)  # repr: NaN equals NaN, and float is not np.float64
            assert [type(getattr(built, f)) for f in Step.__slots__] == [
                type(getattr(reference, f)) for f in Step.__slots__
            ]


def test_a_fault_injected_at_run_time_acts_on_its_robot_only() -> None:
    from fdi.base.fault import Fault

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


def test_a_fleet_is_shared_among_hosts_of_nearly_equal_size() -> None:
    from fdi.deploy.plan import UpOptions, hosts, plan, started_here

    star = (
        load("paper")
        .without_faults()
        .replace({"robots": [{"id": f"r{i}"} for i in range(10)], "graph.adjacency": [[0] * 10] * 10})
    )
    assert hosts(star, 1) == []
    assert [len(rs) for _, rs in hosts(star, 4)] == [4, 3, 3]
    assert [name for name, _ in hosts(star, 4)] == ["host0", "host1", "host2"]
    assert [r for _, rs in hosts(star, 4) for r in rs] == list(star.ids)
    assert hosts(star, 10) == [("host0", star.ids)]
    options = UpOptions(Path("star.toml"), robots_per_process=4, secure=False)
    assert started_here(star, options) == {"router", "recorder", "diagnoser", "host0", "host1", "host2"}
    services = plan(star, options, "tcp/127.0.0.1:7447", "f", Path("run"), Path("th.json"))
    hosted = [s for s in services if s.kind == "host"]
    assert [s.robots for s in hosted] == [rs for _, rs in hosts(star, 4)]
    assert hosted[1].argv[-4:] == ["--name", "host1", "--robots", "r4,r5,r6"]
    assert not any(s.kind == "robot" for s in services)
    by_scenario = plan(star.replace({"deploy.robots_per_process": 5}), UpOptions(Path("s.toml")), "tcp/h:1", "f",
                       Path("run"), Path("th.json"))  # fmt: skip
    assert [s.name for s in by_scenario if s.kind == "host"] == ["host0", "host1"]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"only": ("m",), "fleet": "f"}, "--only: not with robot hosts yet"),
        ({"except_": ("s1",), "fleet": "f"}, "--except: not with robot hosts yet"),
        ({"robots_per_process": 0}, "--robots-per-process: expected a whole number >= 1, got 0"),
    ],
)
def test_what_cannot_run_with_hosts_is_refused_by_name(options: dict[str, Any], message: str) -> None:
    from fdi.deploy.plan import UpOptions, check_options
    from fdi.errors import UserError

    with pytest.raises(UserError, match=message):
        check_options(load("paper"), UpOptions(Path("p.toml"), secure=False, **({"robots_per_process": 2} | options)))


def test_a_robot_named_like_a_host_is_refused() -> None:
    from fdi.deploy.plan import UpOptions, check_options
    from fdi.errors import UserError

    odd = load("paper").replace({"robots[2].id": "host1"})
    with pytest.raises(UserError, match="robot 'host1' has a host's name"):
        check_options(odd, UpOptions(Path("p.toml"), robots_per_process=2))
    check_options(odd, UpOptions(Path("p.toml")))  # one process per robot: no host, no clash


def test_a_host_exits_as_its_robots_would() -> None:
    from fdi.deploy.exits import on_exit

    assert on_exit("host", 0, "no", 0, 0) == "finished"
    assert on_exit("host", 1, "no", 0, 0) == "robot_lost"
    assert on_exit("host", 1, "on-failure", 0, 3) == "restart"
