"""Unicycle robot model: Euler-discretised dynamics, measurement and their Jacobians.

State ``X = [x, y, theta, v]``, input ``u = [omega, a]``, output ``z = C X``.
"""

from __future__ import annotations

import math

import numpy as np

from fdi.base.path import Array

#: Output matrix: the robot measures its position only.
C: Array = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])


def f(t: float, x: Array, u: Array, te: float) -> Array:
    """One Euler step of the unicycle (paper eq. 6).

    Notes
    -----
    ``x' = x + Te v cos(theta)``, ``y' = y + Te v sin(theta)``,
    ``theta' = theta + Te omega``, ``v' = v + Te a``. ``t`` is unused (the model is
    time invariant) but kept so the signature reads ``f(t, x, u, params)``.
    """
    _, _, theta, v = x
    omega, a = u
    return np.array(
        [
            x[0] + te * v * math.cos(theta),
            x[1] + te * v * math.sin(theta),
            theta + te * omega,
            v + te * a,
        ]
    )


def jacobian_f(x: Array, te: float) -> Array:
    """Jacobian of :func:`f` with respect to the state.

    Notes
    -----
    The paper's ``A_k`` misses ``Te`` in the last column; this is the correct one::

        [[1, 0, -Te v sin(theta), Te cos(theta)],
         [0, 1,  Te v cos(theta), Te sin(theta)],
         [0, 0, 1, 0],
         [0, 0, 0, 1]]
    """
    _, _, theta, v = x
    s, c = math.sin(theta), math.cos(theta)
    return np.array(
        [
            [1.0, 0.0, -te * v * s, te * c],
            [0.0, 1.0, te * v * c, te * s],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def h(x: Array) -> Array:
    """Measurement function ``z = C X`` (position)."""
    return C @ x


def jacobian_h(x: Array) -> Array:
    """Jacobian of :func:`h`: the constant ``C``."""
    return C


def h_past(x: Array, u: Array, age: float) -> Array:
    """The position the state ``x`` (moving with input ``u``) was at ``age`` seconds earlier: a measurement's model
    when it was taken before its step's time.

    Notes
    -----
    The position's Taylor expansion back in time, ``p(t - a) = p - a pdot + a^2 / 2 pddot`` with
    ``pdot = v e(theta)`` and ``pddot = acc e(theta) + v omega e_perp(theta)``,
    ``e = (cos, sin)``, ``e_perp = (-sin, cos)``: exact to ``O(a^3)`` (under 1 mm for
    ``a`` of 0.2 s at 0.5 m/s and 1 rad/s). ``age = 0`` is :func:`h`.
    """
    _, _, theta, v = x
    omega, acc = u
    s, c = math.sin(theta), math.cos(theta)
    half = 0.5 * age * age
    return np.array(
        [
            x[0] - age * v * c + half * (acc * c - v * omega * s),
            x[1] - age * v * s + half * (acc * s + v * omega * c),
        ]
    )


def jacobian_h_past(x: Array, u: Array, age: float) -> Array:
    """Jacobian of :func:`h_past` with respect to the state (``C`` at ``age = 0``)."""
    _, _, theta, v = x
    omega, acc = u
    s, c = math.sin(theta), math.cos(theta)
    half = 0.5 * age * age
    return np.array(
        [
            [1.0, 0.0, age * v * s + half * (-acc * s - v * omega * c), -age * c - half * omega * s],
            [0.0, 1.0, -age * v * c + half * (acc * c - v * omega * s), -age * s + half * omega * c],
        ]
    )


def wrap_angle(a: float) -> float:
    """Wrap an angle to ``(-pi, pi]``."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w
