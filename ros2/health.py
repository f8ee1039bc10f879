"""Each robot's health as ``/diagnostics`` says it: one ``DiagnosticStatus`` per robot, from the diagnosis.

:class:`FleetHealth` follows the diagnoser's events and each robot's newest step, and
says, per robot:

- its **diagnosis**: OK; WARN after an ``alarm`` or a ``detected`` on it, or when an
  ``ambiguous`` isolation names it among its candidates; ERROR once it is
  ``isolated``; back to OK when the diagnoser ``cleared`` it;
- its **timing**: STALE while the diagnoser holds it ``late``, ``silent`` or ``lost``
  (or among the robots of an ``overload``), until it has ``resumed``.

The level is ERROR if isolated, else STALE if its timing is in trouble, else the
diagnosis. The message says why (the event behind the level, with its time); the
key-values hold the newest step's residuals against their calibrated bands and the
latest event that named the robot.

Pure: no ROS import, no clock. The live bridge and the rosbag2 export drive it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from fdi.diagnoser.channels import values as channel_values
from fdi.foxglove_bridge.channels import Band
from fdi.plants.ros2.conventions import ERROR, OK, STALE, WARN, Fields, status
from fdi.protocol.messages import Event, Step

__all__ = ["FleetHealth", "RobotHealth"]

_TIMING = ("late", "silent", "lost")


@dataclass(slots=True)
class RobotHealth:
    """What is known of one robot's health."""

    level: int = OK
    why: str = "no fault detected"
    #: The timing trouble the diagnoser holds it in (``late``, ``silent``, ``lost``, ``overload``, ``link``,
    #: ``clock``), and why.
    timing: str | None = None
    timing_why: str = ""
    last_event: str = ""
    step: Step | None = None
    #: Its fault as last identified (``fdi.diagnoser.identify``): key-values of its status.
    fault: dict[str, str] = field(default_factory=dict)

    def shown(self) -> tuple[int, str]:
        """The level and message of its status now."""
        if self.level == ERROR or self.timing is None:
            return self.level, self.why
        return STALE, self.timing_why


def identified_values(e: Event) -> dict[str, str]:
    """The key-values an ``identified`` (or ``unidentified``) event gives its robot's status: the fault's kind,
    target, onset, and magnitude with its 95 % interval."""
    if e.kind == "unidentified":
        return {"fault kind": "unidentified", "fault channel": e.channel or ""}
    kind, _, target = (e.channel or "").partition(":")
    out = {"fault kind": kind, "fault target": target or "-"}
    if e.onset is not None:
        out["fault onset"] = f"{e.onset:.2f} s"
    if len(e.size) == 3:
        out["fault magnitude"] = f"{e.size[0]:.4g} (95 %: {e.size[1]:.4g} to {e.size[2]:.4g})"
    return out


class FleetHealth:
    """The fleet's ``/diagnostics``: fed events and steps, it gives one status per robot.

    Parameters
    ----------
    robots : the fleet, in the order of its statuses.
    bands : per robot and channel, the calibrated band (``fdi.foxglove_bridge.channels.bands_of``); None: values only.
    """

    def __init__(self, robots: tuple[str, ...], bands: Mapping[str, Mapping[str, Band]] | None = None) -> None:
        self.robots = robots
        self.bands = bands
        self.health = {r: RobotHealth() for r in robots}

    def levels(self) -> dict[str, int]:
        """Each robot's level now."""
        return {r: h.shown()[0] for r, h in self.health.items()}

    def on_step(self, robot: str, step: Step) -> None:
        """The robot's newest step (its key-values show it)."""
        h = self.health.get(robot)
        if h is not None:
            h.step = step

    def on_event(self, e: Event) -> bool:
        """Take a diagnosis event; whether any robot's level changed."""
        before = self.levels()
        named = [e.robot] if e.robot is not None else list(e.candidates)
        if e.kind == "resumed" and e.robot is None:  # the end of an overload: every robot it held
            named = [r for r, h in self.health.items() if h.timing == "overload"]
        for robot in named:
            h = self.health.get(robot)
            if h is not None:
                self._apply(h, e)
        return self.levels() != before

    def _apply(self, h: RobotHealth, e: Event) -> None:
        at = f"at t = {e.t:.2f} s"
        h.last_event = e.text()
        on = f" on {e.channel}" if e.channel else ""
        if e.kind == "isolated":
            by = f"signature {''.join(map(str, e.signature))}" if e.signature else f"its own {e.channel}"
            h.level, h.why = ERROR, f"isolated as the faulty robot {at} ({by})"
        elif e.kind in ("identified", "unidentified"):
            h.fault = identified_values(e)
        elif e.kind == "recovered":  # the recovery's action, beside the fault it acts on
            follows = f", follows {f}" if (f := e.follows()) is not None else ""
            h.fault = {**h.fault, "recovery": f"{e.channel}{follows} {at}"}
        elif e.kind == "cleared":
            h.level, h.why, h.fault = OK, f"cleared {at}", {}
        elif h.level == ERROR:
            pass  # an isolation stands until it is cleared
        elif e.kind == "ambiguous":
            h.level, h.why = WARN, f"one of the candidates {{{', '.join(e.candidates)}}} {at}"
        elif e.kind == "detected":
            h.level, h.why = WARN, f"fault detected{on} {at}"
        elif e.kind == "alarm":
            h.level, h.why = WARN, f"alarm{on} {at}"
        if e.kind in _TIMING or e.kind == "overload":
            reason = f" ({e.channel})" if e.channel and e.kind == "late" else ""
            h.timing, h.timing_why = e.kind, f"{e.kind}{reason} {at}: its residuals are not current"
        elif e.kind == "link":  # the late it comes with made it STALE; this says why
            h.timing, h.timing_why = "link", f"its input from {', '.join(e.candidates)} is stale {at}: a link fault"
        elif e.kind == "clock":  # not a fault of the robot: its clock, which its neighbours or it go by
            h.timing, h.timing_why = "clock", f"its clock is {e.channel} of the fleet's {at}: no robot fault"
        elif e.kind == "resumed":
            h.timing, h.timing_why = None, ""

    def statuses(self) -> list[Fields]:
        """One ``DiagnosticStatus`` per robot, in fleet order."""
        return [self._status(r, h) for r, h in self.health.items()]

    def _status(self, robot: str, h: RobotHealth) -> Fields:
        level, why = h.shown()
        values: dict[str, str] = {"diagnosis": h.why, "timing": h.timing or "ok"}
        if h.step is not None:
            s = h.step
            values |= {"t": f"{s.t:.3f}", "step": str(s.k), "measured": str(s.measured).lower()}
            bands = self.bands.get(robot, {}) if self.bands is not None else {}
            for c, v in channel_values(s.residual()).items():
                text = f"{v:+.4g}" if math.isfinite(v) else "none"
                if (b := bands.get(c)) is not None:
                    inside = "in" if not math.isfinite(v) or b.lo <= v <= b.hi else "OUT of"
                    text += f" ({inside} [{b.lo:+.4g}, {b.hi:+.4g}])"
                values[c] = text
        values |= h.fault
        values["last event"] = h.last_event or "none"
        return status(level, robot, why, values)
