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


def wrap_angle(a: float) -> float:
    """Wrap an angle to ``(-pi, pi]``."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w
