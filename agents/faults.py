"""Fault models: what a faulty sensor, actuator or process does to one robot.

A :class:`~fdi.base.fault.Fault` is the frozen description (kind, target, size,
active interval) a scenario or a run-time command gives. Here sensor faults act on
the measurement ``z``, actuator faults on the input ``u`` before it reaches the
plant, process faults silence the robot. A link fault (an edge down, or delayed
beyond what its link allows) acts on what the edge's receiver takes in
(:class:`LinkFaults`, held by its :class:`~fdi.agents.inbox.Inbox`). The link
impairments a scenario runs under (delay, jitter, loss) are not faults: they belong
to the links (``fdi.protocol.links``), and calibration sees them.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fdi.base.fault import ACTUATOR_TARGETS, SENSOR_TARGETS, Fault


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


@dataclass(slots=True)
class LinkFaults:
    """The link faults of one edge, as its receiver applies them (a run-time injection adds one)."""

    faults: list[Fault] = field(default_factory=list)

    @classmethod
    def of(cls, faults: Iterable[Fault], src: str, dst: str) -> LinkFaults:
        """The faults of ``src -> dst`` among ``faults``."""
        return cls([f for f in faults if f.is_link and f.source == src and f.robot == dst])

    def __bool__(self) -> bool:
        return bool(self.faults)

    def add(self, fault: Fault) -> None:
        self.faults.append(fault)

    def clear(self) -> None:
        self.faults.clear()

    def down(self, t: float) -> bool:
        """Whether a message sent at simulation time ``t`` is lost to a ``link_down``."""
        return any(f.kind == "link_down" and f.active(t) for f in self.faults)

    def delay(self, t: float) -> float:
        """Extra seconds a message sent at ``t`` is held back by ``link_delay`` faults."""
        return sum(f.magnitude for f in self.faults if f.kind == "link_delay" and f.active(t))
