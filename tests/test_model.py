"""Unicycle model: Euler step, Jacobian against finite differences, angle wrapping."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from fdi.plants import unicycle

finite = st.floats(-10, 10, allow_nan=False)
state = st.tuples(finite, finite, st.floats(-math.pi, math.pi), st.floats(-3, 3))


def test_euler_step_matches_paper_equation_6() -> None:
    x = np.array([1.0, 2.0, math.pi / 2, 0.5])
    u = np.array([0.2, -1.0])
    out = unicycle.f(0.0, x, u, 0.01)
    np.testing.assert_allclose(out, [1.0, 2.0 + 0.005, math.pi / 2 + 0.002, 0.5 - 0.01], atol=1e-12)


@given(state, st.floats(0.001, 0.1))
def test_jacobian_matches_finite_differences(x: tuple[float, ...], te: float) -> None:
    x0 = np.array(x)
    u = np.array([0.3, -0.2])
    J = unicycle.jacobian_f(x0, te)
    eps = 1e-6
    num = np.empty((4, 4))
    for j in range(4):
        d = np.zeros(4)
        d[j] = eps
        num[:, j] = (unicycle.f(0.0, x0 + d, u, te) - unicycle.f(0.0, x0 - d, u, te)) / (2 * eps)
    np.testing.assert_allclose(J, num, atol=1e-7)


def test_jacobian_has_te_in_last_column() -> None:
    # The paper prints cos(theta) / sin(theta) without Te there; DESIGN.md section 3.
    J = unicycle.jacobian_f(np.array([0.0, 0.0, 0.0, 1.0]), 0.01)
    assert J[0, 3] == 0.01
    assert J[1, 2] == 0.01


def test_measurement_is_position() -> None:
    np.testing.assert_array_equal(unicycle.h(np.array([1.0, 2.0, 3.0, 4.0])), [1.0, 2.0])
    np.testing.assert_array_equal(unicycle.jacobian_h(np.zeros(4)), unicycle.C)


@given(st.floats(-100, 100, allow_nan=False))
def test_wrap_angle_range(a: float) -> None:
    w = unicycle.wrap_angle(a)
    assert -math.pi < w <= math.pi
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
    assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)


def test_a_resumed_robot_goes_on_from_its_published_step_not_from_its_start() -> None:
    from fdi.agents.params import robot_params
    from fdi.agents.robot import RobotCore
    from fdi.base.loader import load

    from .helpers import PAPER

    params = robot_params(load(PAPER))[0]  # the master: no inputs needed
    original = RobotCore(params, seed=1)
    outs = [original.step(k, {}) for k in range(400)]
    published = outs[300]
    assert published is not None
    resumed = RobotCore(params, seed=1)
    resumed.resume(published.truth, published.state, 320)  # 0.2 s later, as a restarted process
    after = resumed.step(320, {})
    expected = outs[320]
    assert after is not None and expected is not None
    # It coasted from where it was (the body moves about 0.2 m meanwhile), not from x0 at (0, 0).
    assert np.hypot(*np.subtract(after.truth.x[:2], expected.truth.x[:2])) < 0.05
    assert np.hypot(*np.subtract(after.state.x_hat[:2], expected.state.x_hat[:2])) < 0.1
    assert after.truth.x[0] > 2.5
