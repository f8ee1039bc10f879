"""The master's desired path and the nominal state derived from it.

``x_d = speed t``, ``y_d = amplitude sin(frequency t)``; the paper uses 1, 1, 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: A float array (states, inputs, positions).
Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Reference:
    """A reference for the controller: position, velocity and acceleration."""

    p: Array
    pdot: Array
    pddot: Array


@dataclass(frozen=True, slots=True)
class Sinusoid:
    """The desired path ``(speed t, amplitude sin(frequency t))``."""

    speed: float = 1.0
    amplitude: float = 1.0
    frequency: float = 1.0

    def at(self, t: float) -> Reference:
        """Desired position, velocity and acceleration at ``t``."""
        w, amp = self.frequency, self.amplitude
        return Reference(
            p=np.array([self.speed * t, amp * math.sin(w * t)]),
            pdot=np.array([self.speed, amp * w * math.cos(w * t)]),
            pddot=np.array([0.0, -amp * w * w * math.sin(w * t)]),
        )

    def nominal_state(self, t: float, offset: Array) -> Array:
        """Nominal robot state ``[x_d, y_d, theta_d, v_d]`` shifted by a formation offset.

        Notes
        -----
        ``theta_d = atan2(ydot_d, xdot_d)``, ``v_d = |pdot_d|``; an offset translates
        the position only.
        """
        w, amp = self.frequency, self.amplitude
        ydot = amp * w * math.cos(w * t)
        return np.array(
            [
                self.speed * t + offset[0],
                amp * math.sin(w * t) + offset[1],
                math.atan2(ydot, self.speed),
                math.hypot(self.speed, ydot),
            ]
        )
