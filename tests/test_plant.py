"""The plant saturates (``[plant]``, ``fdi.plants.unicycle.commanded``, ``delivered``, ``speed_within``).

The limits are read and refused by name, they bound the body where they bite and change nothing where
they do not (the shipped scenarios run as before), and they keep a diverging fleet finite. The batch and
the hosts follow the scalar core with limits that bite: ``tests/test_experiments.py`` and
``tests/test_hosts.py`` (``limits that bite``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.loader import from_dict, load, loads
from fdi.base.plants import Limits
from fdi.errors import ScenarioError

LIMITED = {"plant.max_turn_rate": 2.0, "plant.max_accel": 1.0, "plant.max_speed": 1.3}
UNLIMITED = {"plant.max_turn_rate": float("inf"), "plant.max_accel": float("inf"), "plant.max_speed": float("inf")}


def test_the_limits_are_read_with_their_defaults_and_a_bad_one_is_refused_by_name() -> None:
    paper = load("paper")
    assert paper.limits == Limits() and Limits().max_speed == 2.0
    assert from_dict(paper.as_dict(), source="<again>") == paper
    text = 'name = "x"\n[plant]\nmax_speed = 1.5\n[[robots]]\nid = "m"\n'
    assert loads(text).limits == replace(Limits(), max_speed=1.5)
    with pytest.raises(ScenarioError, match=r"plant.max_accel: expected a number > 0, got -1"):
        loads('name = "x"\n[plant]\nmax_accel = -1\n[[robots]]\nid = "m"\n')
    known = r"known keys here: max_accel, max_speed, max_turn_rate"
    with pytest.raises(ScenarioError, match=rf"plant.max_jerk: unknown key \({known}\)"):
        loads('name = "x"\n[plant]\nmax_jerk = 1\n[[robots]]\nid = "m"\n')


def test_limits_that_bite_bound_the_body_and_its_commands() -> None:
    bias = Fault("s1", "actuator_bias", "a", 2.0, 10.0)  # pushes s1 past every limit
    scenario = replace(load("paper").replace(LIMITED), faults=(bias,))
    trace = simulate(scenario)
    speeds = np.concatenate([np.abs(r.x()[:, 3]) for r in trace.robots.values()])
    applied = np.concatenate([np.abs([m.u for m in r.truth]) for r in trace.robots.values()])
    commanded = np.concatenate([np.abs(r.u()) for r in trace.robots.values()])
    assert speeds.max() == pytest.approx(1.3, abs=0.01)  # reached (with the plant's disturbance), not passed
    for inputs in (applied, commanded):
        assert inputs[:, 0].max() == 2.0 and inputs[:, 1].max() == 1.0  # the start's turns and the bias are cut


def test_limits_that_do_not_bite_leave_the_papers_runs_as_they_were() -> None:
    """The defaults lie above all the shipped scenarios command: their runs equal unlimited ones to the bit."""
    for name in ("paper", "actuator"):
        scenario = load(name)
        limited, free = simulate(scenario), simulate(scenario.replace(UNLIMITED))
        for robot in scenario.ids:
            assert np.array_equal(limited.robots[robot].x(), free.robots[robot].x()), (name, robot)
            assert np.array_equal(limited.robots[robot].u(), free.robots[robot].u()), (name, robot)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the unlimited fleet overflows, as it did
def test_a_stuck_sensor_on_a_sensed_ring_keeps_every_state_finite_and_near_the_path() -> None:
    """The 5-ring under sensed coupling with a stuck x sensor: unlimited, its states ran to 4e9 m and NaN
    (the campaign's 219 false alarms); the saturated plant keeps them within 100 m of the path."""
    from fdi.experiments.campaign import topology_scenario

    ring = topology_scenario(load("paper"), "ring", "sensed")
    stuck = replace(ring, faults=(Fault(ring.ids[1], "stuck", "x", 0.0, 15.0),))

    def worst(trace: object) -> float:
        """The largest distance of any robot from its place on the path (inf once a state is not finite)."""
        out = 0.0
        for spec in stuck.robots:
            x = trace.robots[spec.id].x()  # type: ignore[attr-defined]
            t = np.arange(len(x)) * stuck.te
            path = np.array([stuck.path.nominal_state(ti, np.array(spec.offset))[:2] for ti in t])
            out = max(out, float(np.max(np.abs(x[:, :2] - path))) if np.isfinite(x).all() else np.inf)
        return out

    assert worst(simulate(stuck)) < 100.0
    assert worst(simulate(stuck.replace(UNLIMITED))) > 1e3
