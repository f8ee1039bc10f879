"""Feedback-linearising tracking controller of the unicycle (paper eq. 5).

Notes
-----
With reference ``p_r, pdot_r, pddot_r`` and the *estimated* state::

    ax = pddot_rx + kd (pdot_rx - v cos theta) + kp (p_rx - x)
    ay = pddot_ry + kd (pdot_ry - v sin theta) + kp (p_ry - y)
    [omega, a] = M^-1 [ax, ay],  M = [[-v sin theta, cos theta], [v cos theta, sin theta]]

``det M = -v``, so ``|v|`` is clamped to ``v_min`` inside the inverse. With the
paper's gains (kp = 1, kd = 2) the error obeys ``e + 2 e' + e'' = 0``.
"""

from __future__ import annotations

import math

import numpy as np

from fdi.base.path import Array, Reference
from fdi.base.scenario import Gains


def control(x_hat: Array, ref: Reference, gains: Gains) -> Array:
    """Input ``[omega, a]`` that drives the position ``(x, y)`` onto ``ref``."""
    _, _, theta, v = x_hat
    c, s = math.cos(theta), math.sin(theta)
    ax = ref.pddot[0] + gains.kd * (ref.pdot[0] - v * c) + gains.kp * (ref.p[0] - x_hat[0])
    ay = ref.pddot[1] + gains.kd * (ref.pdot[1] - v * s) + gains.kp * (ref.p[1] - x_hat[1])
    v_safe = v if abs(v) >= gains.v_min else math.copysign(gains.v_min, v if v else 1.0)
    # M^-1 = (1 / -v) [[sin, -cos], [-v cos, -v sin]]
    omega = (c * ay - s * ax) / v_safe
    a = c * ax + s * ay
    return np.array([omega, a])
