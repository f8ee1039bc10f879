"""Fleet messages as ROS 2 messages: the one conversion the live bridge and the rosbag2 export share.

:class:`FleetTopics` takes each fleet message as it comes (with its time: the
receive time live, the log time in an export) and returns what goes out on ROS 2,
as ``(topic, type, fields)`` (``fdi.plants.ros2.conventions``):

- a batch of steps: every step's ``/<r>/pose`` and ``/<r>/estimate``, stamped with
  the step's due time ``t0 + t`` once the start signal gave ``t0`` (before it, the
  batch's own time);
- a diagnosis event: its status on ``/fdi/events``;
- ``/diagnostics`` (every robot's status, ``fdi.ros2.health``) whenever a level changes,
  and at least every ``period_ns`` while messages come (:meth:`FleetTopics.due` for a
  clock that ticks without them).
"""

from __future__ import annotations

from collections.abc import Mapping

import fdi.plants.ros2.conventions as ros
from fdi.foxglove_bridge.channels import Band
from fdi.protocol.messages import Event, HostSteps, Message, Start, Steps, batches
from fdi.ros2.health import FleetHealth

__all__ = ["FleetTopics", "Out"]

#: One ROS 2 message to send: topic, type, fields.
Out = tuple[str, str, ros.Fields]


class FleetTopics:
    """The ROS 2 side of one fleet: its health board, its start time, when ``/diagnostics`` is next due."""

    def __init__(self, robots: tuple[str, ...], bands: Mapping[str, Mapping[str, Band]] | None, period_ns: int) -> None:
        self.health = FleetHealth(robots, bands)
        self.period_ns = period_ns
        self.t0_ns: int | None = None
        self._next_ns: int | None = None

    def advertised(self) -> list[tuple[str, str]]:
        """Every topic and its type: ``/diagnostics``, ``/fdi/events``, then each robot's two."""
        out = [(ros.DIAGNOSTICS, ros.DIAGNOSTIC_ARRAY), (ros.EVENTS, ros.DIAGNOSTIC_ARRAY)]
        for r in self.health.robots:
            out += [(ros.pose_topic(r), ros.POSE_STAMPED), (ros.estimate_topic(r), ros.ODOMETRY)]
        return out

    def convert(self, msg: Message, now_ns: int) -> list[Out]:
        """What ``msg``, received (or logged) at ``now_ns``, sends on ROS 2."""
        out: list[Out] = []
        changed = False
        if isinstance(msg, Start):
            self.t0_ns = int(msg.t0 * 1e9)
        elif isinstance(msg, Steps | HostSteps):
            for batch in batches(msg):
                r = batch.robot
                for s in batch.steps:
                    stamp = now_ns if self.t0_ns is None else self.t0_ns + round(s.t * 1e9)
                    out.append((ros.pose_topic(r), ros.POSE_STAMPED, ros.pose_stamped(s.x, stamp)))
                    out.append((ros.estimate_topic(r), ros.ODOMETRY, ros.odometry(r, s, stamp)))
                if batch.steps:
                    self.health.on_step(r, batch.steps[-1])
        elif isinstance(msg, Event):
            changed = self.health.on_event(msg)
            out.append((ros.EVENTS, ros.DIAGNOSTIC_ARRAY, ros.diagnostic_array([ros.event_status(msg)], now_ns)))
        if changed or self.due(now_ns):
            out.append(self.diagnostics(now_ns))
        return out

    def due(self, now_ns: int) -> bool:
        """Whether ``/diagnostics`` is due at ``now_ns`` (the first call always is)."""
        return self._next_ns is None or now_ns >= self._next_ns

    def diagnostics(self, now_ns: int) -> Out:
        """``/diagnostics`` now; the next is due a period later."""
        self._next_ns = now_ns + self.period_ns
        return ros.DIAGNOSTICS, ros.DIAGNOSTIC_ARRAY, ros.diagnostic_array(self.health.statuses(), now_ns)
