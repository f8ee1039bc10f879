"""Fault models: what a faulty sensor, actuator or process does to one robot.

A :class:`Fault` is a frozen description (kind, target, size, active interval).
Sensor faults act on the measurement ``z``, actuator faults on the input ``u``
before it reaches the plant, process faults silence the robot. Network faults
(delay, jitter, loss) are not here: they belong to the links (``protocol.links``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray

SENSOR_KINDS: Final = ("offset", "drift", "stuck", "noise", "dropout", "intermittent")
ACTUATOR_KINDS: Final = ("actuator_loss", "actuator_bias")
PROCESS_KINDS: Final = ("crash", "hang")
KINDS: Final = SENSOR_KINDS + ACTUATOR_KINDS + PROCESS_KINDS

SENSOR_TARGETS: Final = {"x": 0, "y": 1}
ACTUATOR_TARGETS: Final = {"omega": 0, "a": 1}


@dataclass(frozen=True, slots=True)
class Fault:
    """One injected fault.

    Parameters
    ----------
    robot : id of the faulty robot.
    kind : one of :data:`KINDS`.
    target : ``x``/``y`` for sensor faults, ``omega``/``a`` for actuator faults,
        empty for process faults.
    magnitude : offset (m), drift rate (m/s), noise std (m), loss fraction (0-1)
        or actuator bias (rad/s or m/s^2), depending on ``kind``.
    start, end : active interval in simulation seconds (``end`` may be ``inf``).
    period, duty : on/off switching of an ``intermittent`` offset: on during the
        first ``duty`` fraction of every ``period`` seconds after ``start``.
    """

    robot: str
    kind: str
    target: str = ""
    magnitude: float = 0.0
    start: float = 0.0
    end: float = math.inf
    period: float = 1.0
    duty: float = 0.5

    def active(self, t: float) -> bool:
        """Whether the fault acts at simulation time ``t``."""
        if not self.start <= t < self.end:
            return False
        if self.kind == "intermittent":
            phase = ((t - self.start) % self.period) / self.period
            return phase < self.duty
        return True

    @property
    def is_sensor(self) -> bool:
        return self.kind in SENSOR_KINDS

    @property
    def is_actuator(self) -> bool:
        return self.kind in ACTUATOR_KINDS

    @property
    def is_process(self) -> bool:
        return self.kind in PROCESS_KINDS

    def as_dict(self) -> dict[str, object]:
        """The fault as the keys of a scenario ``[[faults]]`` table."""
        out: dict[str, object] = {"robot": self.robot, "kind": self.kind}
        if self.target:
            out["target"] = self.target
        if self.kind not in ("dropout", "crash", "hang", "stuck"):
            out["magnitude"] = self.magnitude
        out["start"] = self.start
        if math.isfinite(self.end):
            out["end"] = self.end
        if self.kind == "intermittent":
            out["period"] = self.period
            out["duty"] = self.duty
        return out


@dataclass(slots=True)
class SensorFaultState:
    """Memory a sensor fault needs across steps (the value a stuck sensor holds)."""

    stuck: dict[int, float]


def apply_sensor_faults(
    z: NDArray[np.float64],
    t: float,
    faults: tuple[Fault, ...],
    memory: SensorFaultState,
    rng: np.random.Generator,
) -> NDArray[np.float64] | None:
    """Return the measurement after the active sensor faults, or None on dropout.

    Notes
    -----
    offset: ``z_c + m``; drift: ``z_c + m (t - start)``; stuck: ``z_c`` frozen at
    its value when the fault began; noise: ``z_c + N(0, m^2)``; intermittent:
    offset while switched on; dropout: no measurement at all.
    """
    out = z.copy()
    for fault in faults:
        if not fault.is_sensor:
            continue
        c = SENSOR_TARGETS.get(fault.target, 0)
        if not fault.active(t):
            if fault.kind == "stuck":
                memory.stuck.pop(c, None)
            continue
        if fault.kind == "dropout":
            return None
        if fault.kind in ("offset", "intermittent"):
            out[c] += fault.magnitude
        elif fault.kind == "drift":
            out[c] += fault.magnitude * (t - fault.start)
        elif fault.kind == "stuck":
            out[c] = memory.stuck.setdefault(c, float(out[c]))
        elif fault.kind == "noise":
            out[c] += rng.normal(0.0, fault.magnitude)
    return out


def apply_actuator_faults(u: NDArray[np.float64], t: float, faults: tuple[Fault, ...]) -> NDArray[np.float64]:
    """Return the input the plant receives after the active actuator faults.

    Notes
    -----
    actuator_loss: ``u_c (1 - m)`` (loss of effectiveness, ``m`` in [0, 1]);
    actuator_bias: ``u_c + m``.
    """
    out = u.copy()
    for fault in faults:
        if not fault.is_actuator or not fault.active(t):
            continue
        c = ACTUATOR_TARGETS.get(fault.target, 0)
        if fault.kind == "actuator_loss":
            out[c] *= 1.0 - fault.magnitude
        else:
            out[c] += fault.magnitude
    return out


def silenced(t: float, faults: tuple[Fault, ...]) -> bool:
    """Whether a process fault (crash or hang) keeps the robot silent at ``t``."""
    for fault in faults:
        if fault.kind == "crash" and t >= fault.start:
            return True
        if fault.kind == "hang" and fault.active(t):
            return True
    return False
