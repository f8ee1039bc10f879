"""Unicycle robot model: Euler-discretised dynamics, measurement and their Jacobians.

State ``X = [x, y, theta, v]``, input ``u = [omega, a]``, output ``z = C X``.
"""

from __future__ import annotations

import math

import numpy as np

from fdi.base.path import Array
from fdi.base.plants import Limits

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


def commanded(u: Array, v: Array | float, limits: Limits, te: float) -> Array:
    """The controller's command ``u = [omega, a]`` (rows of any leading shape) cut to what the body can do.

    The turn rate and the acceleration within the actuators' limits, the acceleration also within what
    keeps the speed ``v`` (the estimate's) within its own: the filter predicts with the input the body
    can follow. The simulator, the batch and the hosts call this, and :func:`delivered`, on their arrays
    (one robot's in floats: numpy's calls on two numbers cost more than the maths, and cut the same).
    """
    top = (limits.max_speed - v) / te
    bottom = (-limits.max_speed - v) / te
    if u.ndim == 1:
        omega, a = float(u[0]), float(u[1])
        cut_a = _cut(_cut(a, float(bottom), float(top)), -limits.max_accel, limits.max_accel)
        cut_omega = _cut(omega, -limits.max_turn_rate, limits.max_turn_rate)
        return u if (cut_omega, cut_a) == (omega, a) else np.array([cut_omega, cut_a])
    omega_rows = np.clip(u[..., 0], -limits.max_turn_rate, limits.max_turn_rate)
    a_rows = np.clip(np.clip(u[..., 1], bottom, top), -limits.max_accel, limits.max_accel)
    out: Array = np.stack([omega_rows, a_rows], axis=-1)
    return out


def delivered(u: Array, limits: Limits) -> Array:
    """The input the actuators deliver when ``u`` is applied (a fault's may exceed the command's): cut to
    their limits."""
    w, a = limits.max_turn_rate, limits.max_accel
    if u.ndim == 1:
        cut = (_cut(float(u[0]), -w, w), _cut(float(u[1]), -a, a))
        return u if cut == (float(u[0]), float(u[1])) else np.array(cut)
    out: Array = np.stack([np.clip(u[..., 0], -w, w), np.clip(u[..., 1], -a, a)], axis=-1)
    return out


def speed_within(x: Array, limits: Limits) -> Array:
    """The states ``x`` (rows of any leading shape) with the speed cut to the body's: the plant's last step."""
    vmax = limits.max_speed
    if x.ndim == 1:
        v = float(x[3])
        if not (v > vmax or v < -vmax):  # within (or NaN, kept as np.clip keeps it)
            return x
        out = np.array(x, dtype=float)
        out[3] = vmax if v > vmax else -vmax
        return out
    rows = np.array(x, dtype=float)
    rows[..., 3] = np.clip(rows[..., 3], -vmax, vmax)
    return rows


def _cut(value: float, low: float, high: float) -> float:
    """``value`` within ``[low, high]``, as ``np.clip`` cuts it (NaN stays NaN)."""
    return high if value > high else low if value < low else value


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
