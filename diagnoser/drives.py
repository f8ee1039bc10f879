"""The inputs of the bank's driven shapes (``fdi.diagnoser.identify``): what a stuck sensor or a lost actuator
takes from the robot, step by step from an onset.

A ``stuck`` sensor is an offset that cancels the robot's motion since the onset, so its input is minus that
motion (the path's, nominal). An ``actuator_loss`` of ``m`` takes ``m u`` off the command ``u`` the robot
made, so its input is minus that command. The robot's own command (each residual carries it,
:attr:`fdi.protocol.messages.Residual.u`) holds its feedback too, and the command a loss takes grows as the
robot falls behind: driven by the path's command instead, a loss of 0.5 of the master's turn rate came out a
turn-rate bias of -0.74, and with its own command a loss of 0.64 (measured, docs/detection.md). Where a step's
command is unknown (a robot that does not send it) the path's stands in.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fdi.base.path import Sinusoid

__all__ = ["drives", "nominal"]

Array = NDArray[np.float64]


def nominal(path: Sinusoid, offset: Sequence[float], t: Array) -> Array:
    """The nominal state ``(..., 4)`` at times ``t`` (:meth:`Sinusoid.nominal_state` over arrays)."""
    w, amp = path.frequency, path.amplitude
    ydot = amp * w * np.cos(w * t)
    return np.stack([path.speed * t + offset[0], amp * np.sin(w * t) + offset[1],
                     np.arctan2(ydot, path.speed), np.hypot(path.speed, ydot)], axis=-1)  # fmt: skip


def drives(
    path: Sinusoid, offset: Sequence[float], te: float, k0s: Array, window: int, command: Array | None = None
) -> Array:
    """The driven directions' inputs from each onset ``k0``: ``(L, W, 4)``: minus the motion in x and y since it
    (a stuck sensor's error), minus the command (turn rate, acceleration) each step was predicted with (a lost
    actuator's): ``command`` ``(L, W, 2)``, the robot's own from the step before, NaN where unknown; there, and
    without it, the path's nominal turn rate and acceleration.
    """
    n = np.arange(window + 1)
    state = nominal(path, offset, (k0s[:, None] + n[None, :]) * te)  # (L, W + 1, 4)
    motion = state[:, :-1, :2] - state[:, :1, :2]
    rates = np.diff(state[..., 2:4], axis=1) / te  # (L, W, 2): d theta / dt, dv / dt
    rates[..., 0] = np.angle(np.exp(1j * rates[..., 0] * te)) / te  # theta wraps
    if command is not None:
        rates = np.where(np.isfinite(command), command, rates)
    return np.concatenate([-motion, -rates], axis=-1)
