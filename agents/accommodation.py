"""Accommodation: what a robot does about its own fault once the diagnoser has identified it.

The diagnoser (``fdi.diagnoser.recovery``) sends an :class:`Accommodation`: the fault's
kind, target, size and onset. The robot then runs a second filter, the *control*
filter, beside the one it always runs:

- the **diagnostic** filter goes on as before, on the raw measurement and the
  command sent to the actuators. Its innovations are what the robot reports, so the
  diagnoser still sees the fault, and sees it end;
- the **control** filter takes the measurement corrected by the estimate (``offset``:
  ``z_c - m``; ``drift``: ``z_c - m (t - onset)``), weighs a noisy channel by its noise
  (``noise``: ``R_cc + m^2``), or goes without the faulty channel (``stuck``: the other
  coordinate only, the model predicts the rest, replayed from the onset on the steps the
  robot kept, :data:`HISTORY_S`, so the reading it froze never steers it), and predicts
  with the input that reaches the body once compensated. Its estimate is the one the
  controller follows and the robot publishes.

An actuator fault is compensated in the command, within the actuators' limits:
``actuator_bias`` ``u_c - m``, ``actuator_loss`` ``u_c / (1 - m)``.

:meth:`restore` (the fault has ended: the diagnoser's ``cleared``) drops the control
filter; the diagnostic one, which saw the fault end, is the robot's estimate again.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fdi.agents.ekf import EkfStep, UnicycleEkf
from fdi.base.fault import ACTUATOR_TARGETS, SENSOR_TARGETS
from fdi.base.path import Array
from fdi.base.plants import Limits
from fdi.plants import unicycle

__all__ = ["ACCOMMODATED", "HISTORY_S", "Accommodation", "Accommodator", "Kept"]

#: The kinds a robot can accommodate, and on which targets.
ACCOMMODATED: dict[str, tuple[str, ...]] = {
    "offset": tuple(SENSOR_TARGETS),
    "drift": tuple(SENSOR_TARGETS),
    "stuck": tuple(SENSOR_TARGETS),
    "noise": tuple(SENSOR_TARGETS),
    "actuator_bias": tuple(ACTUATOR_TARGETS),
    "actuator_loss": tuple(ACTUATOR_TARGETS),
}
#: The largest loss compensated: beyond it the command would be multiplied past any actuator's range.
MAX_LOSS = 0.9
#: How much of its past a robot that may be told to accommodate keeps (s): from before a fault's onset to the
#: diagnoser's last fit (``fdi.diagnoser.identify``: 1.5 s before the alarm to 4 s after), and some.
HISTORY_S = 8.0


@dataclass(frozen=True, slots=True)
class Kept:
    """One step of a robot's past, as its diagnostic filter saw it: the measurement it took (None: none), the
    input it predicted with, and its posterior."""

    k: int
    z: Array | None
    u: Array
    x: Array
    P: Array


@dataclass(frozen=True, slots=True)
class Accommodation:
    """One identified fault to accommodate: its kind, target, size (0 for ``stuck``) and onset (s)."""

    kind: str
    target: str
    magnitude: float
    onset: float

    def __post_init__(self) -> None:
        if self.target not in ACCOMMODATED.get(self.kind, ()):
            raise ValueError(f"cannot accommodate {self.kind}:{self.target}")
        if not (math.isfinite(self.magnitude) and math.isfinite(self.onset)):
            raise ValueError(f"accommodation of {self.kind}:{self.target} needs a finite size and onset")
        if self.kind == "actuator_loss" and not 0.0 < self.magnitude <= MAX_LOSS:
            raise ValueError(f"an actuator_loss of {self.magnitude:g} is not compensated (0 to {MAX_LOSS:g})")

    @classmethod
    def of(cls, data: Mapping[str, object]) -> Accommodation:
        """From a command's fields (``kind``, ``target``, ``magnitude``, ``onset``); ValueError names what is wrong."""
        kind, target = data.get("kind"), data.get("target")
        magnitude, onset = data.get("magnitude", 0.0), data.get("onset")
        if not isinstance(kind, str) or not isinstance(target, str):
            raise ValueError("an accommodation names its kind and target")
        if not isinstance(magnitude, int | float) or not isinstance(onset, int | float):
            raise ValueError(f"accommodation of {kind}:{target}: magnitude and onset must be numbers")
        return cls(kind, target, float(magnitude), float(onset))

    def as_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "target": self.target, "magnitude": self.magnitude, "onset": self.onset}

    @property
    def is_actuator(self) -> bool:
        return self.kind.startswith("actuator_")

    def correction(self, t: float) -> float:
        """What the sensor adds at ``t`` by this estimate (offset, drift; 0 otherwise)."""
        if self.kind == "offset":
            return self.magnitude
        if self.kind == "drift":
            return self.magnitude * max(0.0, t - self.onset)
        return 0.0

    def command(self, u: Array, limits: Limits) -> Array:
        """The command that makes the faulty actuator deliver ``u``, within its limits."""
        if not self.is_actuator:
            return u
        out = np.array(u, dtype=float)
        c = ACTUATOR_TARGETS[self.target]
        out[c] = out[c] - self.magnitude if self.kind == "actuator_bias" else out[c] / (1.0 - self.magnitude)
        return unicycle.delivered(out, limits)


class Accommodator:
    """A robot's control filter while it accommodates a fault: started from the diagnostic filter's state (a
    stuck sensor's: replayed from the onset over ``kept``, the robot's past, oldest first)."""

    def __init__(self, action: Accommodation, diagnostic: UnicycleEkf, t: float, kept: Sequence[Kept] = ()) -> None:
        self.action = action
        self.filter: UnicycleEkf = copy.deepcopy(diagnostic)
        if action.is_actuator:
            return
        c = SENSOR_TARGETS[action.target]
        if action.kind == "noise":
            self.filter.R = self.filter.R.copy()
            self.filter.R[c, c] += action.magnitude**2
        elif action.kind == "stuck":
            self._replay(c, kept, round(action.onset / diagnostic.te))
        else:  # the estimate has followed the faulty sensor: take its error out
            self.filter.x[c, 0] -= action.correction(t)

    def _replay(self, c: int, kept: Sequence[Kept], k_onset: int) -> None:
        """From the posterior before the onset, every step since again without channel ``c``."""
        past = [step for step in kept if step.k >= k_onset - 1]
        if not past:  # nothing kept from before the onset: go on from now
            return
        f = self.filter
        f.x, f.P = past[0].x.reshape(4, 1).copy(), past[0].P.copy()
        for step in past[1:]:
            if step.z is None:
                f.step(None, step.u)
            else:
                f.step_one(float(step.z[1 - c]), 1 - c, step.u)

    def step(self, z: Array | None, u_prev: Array, t: float, age: float) -> EkfStep:
        """The control filter's step on the raw measurement ``z``: corrected, or without the faulty channel."""
        a = self.action
        if z is None or a.is_actuator:
            return self.filter.step(z, u_prev, age)
        c = SENSOR_TARGETS[a.target]
        if a.kind in ("offset", "drift"):
            fixed = np.array(z, dtype=float)
            fixed[c] -= a.correction(t)
            return self.filter.step(fixed, u_prev, age)
        if a.kind == "noise":
            return self.filter.step(z, u_prev, age)
        return self.filter.step_one(float(z[1 - c]), 1 - c, u_prev)
