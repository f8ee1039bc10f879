"""Fault models: each kind does what DESIGN.md section 7 says, only while active."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fdi.agents.faults import SensorFaultState, apply_actuator_faults, apply_sensor_faults, silenced
from fdi.base.fault import Fault


def sensed(fault: Fault, t: float, z=(1.0, 2.0), memory: SensorFaultState | None = None):
    return apply_sensor_faults(np.array(z), t, (fault,), memory or SensorFaultState({}), np.random.default_rng(0))


def test_offset_only_while_active() -> None:
    f = Fault("m", "offset", "x", 0.5, start=15.0, end=20.0)
    np.testing.assert_allclose(sensed(f, 14.99), [1.0, 2.0])
    np.testing.assert_allclose(sensed(f, 15.0), [1.5, 2.0])
    np.testing.assert_allclose(sensed(f, 20.0), [1.0, 2.0])


def test_drift_grows_linearly() -> None:
    f = Fault("m", "drift", "y", 0.1, start=10.0)
    np.testing.assert_allclose(sensed(f, 12.0), [1.0, 2.2])


def test_stuck_holds_the_first_faulty_value() -> None:
    f = Fault("m", "stuck", "x", start=1.0)
    mem = SensorFaultState({})
    assert sensed(f, 1.0, (3.0, 0.0), mem)[0] == 3.0
    assert sensed(f, 1.5, (7.0, 0.0), mem)[0] == 3.0


def test_noise_burst_adds_noise_of_the_given_std() -> None:
    f = Fault("m", "noise", "x", 0.5, start=0.0)
    rng = np.random.default_rng(1)
    xs = [apply_sensor_faults(np.zeros(2), 1.0, (f,), SensorFaultState({}), rng)[0] for _ in range(4000)]
    assert np.std(xs) == pytest.approx(0.5, rel=0.05)


def test_dropout_removes_the_measurement() -> None:
    assert sensed(Fault("m", "dropout", "x", start=2.0), 2.5) is None


def test_intermittent_switches_on_and_off() -> None:
    f = Fault("m", "intermittent", "x", 1.0, start=10.0, period=2.0, duty=0.25)
    assert f.active(10.1) and not f.active(10.6) and f.active(12.2) and not f.active(9.9)


def test_actuator_loss_and_bias() -> None:
    u = np.array([1.0, 2.0])
    loss = Fault("m", "actuator_loss", "a", 0.25, start=0.0)
    bias = Fault("m", "actuator_bias", "omega", 0.1, start=0.0)
    np.testing.assert_allclose(apply_actuator_faults(u, 1.0, (loss,)), [1.0, 1.5])
    np.testing.assert_allclose(apply_actuator_faults(u, 1.0, (bias,)), [1.1, 2.0])
    np.testing.assert_allclose(apply_actuator_faults(u, 1.0, (Fault("m", "offset", "x", 9.0),)), u)


def test_process_faults_silence() -> None:
    assert silenced(5.0, (Fault("m", "crash", start=4.0),))
    assert not silenced(3.0, (Fault("m", "crash", start=4.0),))
    hang = Fault("m", "hang", start=4.0, end=6.0)
    assert silenced(5.0, (hang,)) and not silenced(6.5, (hang,))


def test_as_dict_round_trips_through_the_scenario_parser() -> None:
    from fdi.base.loader import parse_fault

    f = Fault("s1", "intermittent", "y", 0.3, start=1.0, end=9.0, period=0.5, duty=0.3)
    assert parse_fault(f.as_dict(), ("m", "s1")) == f
    g = Fault("m", "offset", "x", 0.5, start=15.0)
    assert parse_fault(g.as_dict(), ("m",)) == g
    assert math.isinf(parse_fault(g.as_dict(), ("m",)).end)
