"""A fault to inject, as a frozen value: the kinds, their targets, and :class:`Fault`.

A scenario's ``[[faults]]`` (read by :func:`fdi.base.loader.parse_fault`) and ``fdi
inject`` give them; ``fdi.agents.faults`` says what each does, at the robot it names
or, for a link fault, at its edge's receiving end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

__all__ = [
    "ACTUATOR_KINDS", "ACTUATOR_TARGETS", "CLOCK_KINDS", "DEFAULT_TARGETS", "KINDS", "LINK_KINDS", "NO_MAGNITUDE",
    "PROCESS_KINDS", "SENSOR_KINDS", "SENSOR_TARGETS", "Fault",
]  # fmt: skip

SENSOR_KINDS: Final = ("offset", "drift", "stuck", "noise", "dropout", "intermittent")
ACTUATOR_KINDS: Final = ("actuator_loss", "actuator_bias")
PROCESS_KINDS: Final = ("crash", "hang")
#: Network faults: on one directed edge of the graph (``from`` -> ``to``), applied by its receiver.
LINK_KINDS: Final = ("link_down", "link_delay")
#: A fault of a robot process's wall clock (``fdi.agents.clock``): it exists only where processes run on one.
CLOCK_KINDS: Final = ("clock_skew",)
KINDS: Final = SENSOR_KINDS + ACTUATOR_KINDS + PROCESS_KINDS + LINK_KINDS + CLOCK_KINDS

SENSOR_TARGETS: Final = {"x": 0, "y": 1}
ACTUATOR_TARGETS: Final = {"omega": 0, "a": 1}
#: The target of a sensor or actuator fault that names none.
DEFAULT_TARGETS: Final = {"sensor": "x", "actuator": "a"}
#: Fault kinds that take no ``magnitude``.
NO_MAGNITUDE: Final = ("dropout", "stuck", "crash", "hang", "link_down")


@dataclass(frozen=True, slots=True)
class Fault:
    """One injected fault.

    Parameters
    ----------
    robot : id of the faulty robot; for a link fault, the edge's receiving end (``to``).
    kind : one of :data:`KINDS`.
    target : ``x``/``y`` for sensor faults, ``omega``/``a`` for actuator faults,
        empty for process faults.
    magnitude : offset (m), drift rate (m/s), noise std (m), loss fraction (0-1)
        or actuator bias (rad/s or m/s^2), a link's extra delay (s), or a clock's offset
        (s, > 0 ahead), depending on ``kind``.
    start, end : active interval in simulation seconds (``end`` may be ``inf``).
    period, duty : on/off switching of an ``intermittent`` offset: on during the
        first ``duty`` fraction of every ``period`` seconds after ``start``.
    source : a link fault's sending end (``from``); empty for a robot's own fault.

    A link fault (:data:`LINK_KINDS`) is not a fault of either robot: ``link_down``
    delivers nothing its source sends from ``start`` to ``end``, ``link_delay`` holds
    every message back ``magnitude`` s longer than the link allows. Nor is a
    ``clock_skew``: the robot's process reads a wall clock ``magnitude`` s off the
    fleet's, so it ticks, stamps and judges its neighbours' messages that much off.
    """

    robot: str
    kind: str
    target: str = ""
    magnitude: float = 0.0
    start: float = 0.0
    end: float = math.inf
    period: float = 1.0
    duty: float = 0.5
    source: str = ""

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

    @property
    def is_link(self) -> bool:
        return self.kind in LINK_KINDS

    @property
    def is_clock(self) -> bool:
        return self.kind in CLOCK_KINDS

    @property
    def explains_alarms(self) -> bool:
        """Whether a residual of the robot (or downstream) may fire because of it: not for a link or a clock."""
        return not (self.is_link or self.is_clock)

    @property
    def edge(self) -> str:
        """``from->to`` of a link fault (the robot of any other)."""
        return f"{self.source}->{self.robot}" if self.is_link else self.robot

    def as_dict(self) -> dict[str, object]:
        """The fault as the keys of a scenario ``[[faults]]`` table."""
        out: dict[str, object]
        if self.is_link:
            out = {"kind": self.kind, "from": self.source, "to": self.robot}
        else:
            out = {"robot": self.robot, "kind": self.kind}
        if self.target:
            out["target"] = self.target
        if self.kind not in NO_MAGNITUDE:
            out["magnitude"] = self.magnitude
        out["start"] = self.start
        if math.isfinite(self.end):
            out["end"] = self.end
        if self.kind == "intermittent":
            out["period"] = self.period
            out["duty"] = self.duty
        return out
