"""Feedback-linearising controller and consensus reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fdi.agents.consensus import NeighbourView, consensus_reference
from fdi.agents.controller import control
from fdi.base.path import Reference, Sinusoid
from fdi.base.scenario import Gains
from fdi.plants import unicycle


@pytest.mark.parametrize(
    "x0",
    [
        (0.0, 0.0, 0.0, 0.5),
        (-0.6, 0.4, 1.0, 0.5),
        (1.0, -1.0, -2.0, 1.5),
        (0.3, 0.2, math.pi, 0.8),
    ],
)
def test_master_converges_to_the_path_from_offset_starts(x0: tuple[float, ...]) -> None:
    path = Sinusoid()
    gains = Gains()
    te = 0.01
    x = np.array(x0)
    errors = []
    for k in range(2000):
        t = k * te
        u = control(x, path.at(t), gains)
        errors.append(np.hypot(*(x[:2] - path.at(t).p)))
        x = unicycle.f(t, x, u, te)
    assert errors[-1] < 0.01
    assert max(errors[-500:]) < 0.02


def test_singularity_guard_gives_finite_inputs_at_zero_speed() -> None:
    u = control(np.array([0.0, 0.0, 0.0, 0.0]), Sinusoid().at(0.0), Gains(v_min=0.05))
    assert np.all(np.isfinite(u))
    assert abs(u[0]) <= (1 + 2 * 1.0 + 1) / 0.05 + 1e-9


def test_error_dynamics_are_critically_damped() -> None:
    # e + 2 e' + e'' = 0: on a straight line, the lateral error from 1 m obeys (1 + t) e^-t.
    te = 0.001
    x = np.array([0.0, 1.0, 0.0, 1.0])
    for k in range(3000):
        t = k * te
        ref = Reference(np.array([t, 0.0]), np.array([1.0, 0.0]), np.zeros(2))
        x = unicycle.f(t, x, control(x, ref, Gains()), te)
    assert x[1] == pytest.approx((1 + 3.0) * math.exp(-3.0), abs=5e-3)


def test_consensus_of_one_neighbour_is_that_neighbour() -> None:
    nb = NeighbourView(x=np.array([1.0, 2.0, 0.5, 2.0]), u=np.array([0.1, 0.3]), offset=np.zeros(2))
    ref = consensus_reference([nb], np.zeros(2))
    np.testing.assert_allclose(ref.p, [1.0, 2.0])
    np.testing.assert_allclose(ref.pdot, [2 * math.cos(0.5), 2 * math.sin(0.5)])
    expected_acc = [
        0.3 * math.cos(0.5) - 2 * 0.1 * math.sin(0.5),
        0.3 * math.sin(0.5) + 2 * 0.1 * math.cos(0.5),
    ]
    np.testing.assert_allclose(ref.pddot, expected_acc)


def test_consensus_averages_and_applies_offsets() -> None:
    a = NeighbourView(x=np.array([0.0, 0.0, 0.0, 1.0]), u=np.zeros(2), offset=np.array([0.0, 1.0]))
    b = NeighbourView(x=np.array([2.0, 0.0, 0.0, 1.0]), u=np.zeros(2), offset=np.array([0.0, -1.0]))
    ref = consensus_reference([a, b], np.array([0.5, 0.0]))
    np.testing.assert_allclose(ref.p, [1.5, 0.0])
    np.testing.assert_allclose(ref.pdot, [1.0, 0.0])


def test_consensus_needs_a_neighbour() -> None:
    with pytest.raises(ValueError, match="at least one"):
        consensus_reference([], np.zeros(2))
