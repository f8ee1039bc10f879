"""What fdi says on ROS 2, as plain values: topics, frames, levels, QoS, and each message's fields.

A message here is a plain dict of its fields (nested dicts for nested messages, lists
for sequences), complete for its type, so the same conversion feeds rclpy live
(``fdi.plants.ros2.node.build``) and rosbags in an export (``fdi.ros2.rosbag``); neither
is imported here.

Topics (REP 105 frames: every pose is in ``map``; a robot's body is ``<r>/base_link``):

=====================  =================================  ==============================================
topic                  type                               what
=====================  =================================  ==============================================
``/diagnostics``       ``diagnostic_msgs/DiagnosticArray`` one status per robot, ``hardware_id`` = the
                                                          robot (``fdi.ros2.health``)
``/fdi/events``        ``diagnostic_msgs/DiagnosticArray`` one status per diagnosis event, as it happens
``/<r>/pose``          ``geometry_msgs/PoseStamped``       the robot's true pose, every step
``/<r>/estimate``      ``nav_msgs/Odometry``               its EKF estimate (pose and speed), every step
=====================  =================================  ==============================================

A step's header stamp is its due time on the wall clock, ``t0 + t`` (the run's start
signal gives ``t0``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, Final

from fdi.protocol.messages import Event, Step, Vec4

__all__ = [
    "DIAGNOSTICS",
    "DIAGNOSTIC_ARRAY",
    "ERROR",
    "EVENTS",
    "MAP",
    "ODOMETRY",
    "OK",
    "POSE_STAMPED",
    "QOS_DEPTH",
    "STALE",
    "TWIST",
    "WARN",
    "Fields",
    "base_link",
    "diagnostic_array",
    "estimate_topic",
    "event_level",
    "event_status",
    "header",
    "odometry",
    "pose_stamped",
    "pose_topic",
    "stamp",
    "status",
    "twist",
    "yaw",
]

Fields = dict[str, Any]

#: ROS's fixed world frame (REP 105).
MAP: Final = "map"
#: ``diagnostic_msgs/DiagnosticStatus`` levels.
OK: Final = 0
WARN: Final = 1
ERROR: Final = 2
STALE: Final = 3

DIAGNOSTICS: Final = "/diagnostics"
EVENTS: Final = "/fdi/events"

DIAGNOSTIC_ARRAY: Final = "diagnostic_msgs/msg/DiagnosticArray"
POSE_STAMPED: Final = "geometry_msgs/msg/PoseStamped"
ODOMETRY: Final = "nav_msgs/msg/Odometry"
TWIST: Final = "geometry_msgs/msg/Twist"

#: Every topic is reliable and volatile, keeping the last 100: a second of a robot's steps, which may come
#: in one burst (a batch, or a robot catching up); ROS's default of 10 would lose some of them.
QOS_DEPTH: Final = 100

#: The level an event gives the robots it names.
_EVENT_LEVELS: Final = {
    "isolated": ERROR,
    "identified": ERROR,
    "unidentified": ERROR,
    "recovered": ERROR,  # the fault is still there: the robot accommodates it
    "ambiguous": WARN,
    "explained": WARN,  # its fault reaches another diagnoser shard's robots (their alarms are its)
    "detected": WARN,
    "alarm": WARN,
    "silent": STALE,
    "late": STALE,
    "link": STALE,
    "clock": STALE,
    "lost": STALE,
    "overload": STALE,
}


def pose_topic(robot: str) -> str:
    """``/<r>/pose``: the robot's true pose."""
    return f"/{robot}/pose"


def estimate_topic(robot: str) -> str:
    """``/<r>/estimate``: the robot's EKF estimate."""
    return f"/{robot}/estimate"


def base_link(robot: str) -> str:
    """The robot's body frame, ``<r>/base_link``."""
    return f"{robot}/base_link"


def yaw(qz: float, qw: float) -> float:
    """The heading of a rotation about z given as a quaternion's z and w."""
    return 2.0 * math.atan2(qz, qw)


def stamp(time_ns: int) -> Fields:
    """``builtin_interfaces/Time`` from nanoseconds since the epoch."""
    sec, nanosec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nanosec": nanosec}


def header(time_ns: int, frame: str) -> Fields:
    """``std_msgs/Header``."""
    return {"stamp": stamp(time_ns), "frame_id": frame}


def _vector(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Fields:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _pose(x: Vec4) -> Fields:
    """``geometry_msgs/Pose`` of the planar state ``[x, y, theta, v]``."""
    half = x[2] / 2.0
    return {
        "position": _vector(x[0], x[1]),
        "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
    }


def pose_stamped(x: Vec4, time_ns: int) -> Fields:
    """``geometry_msgs/PoseStamped`` of a planar state, in ``map``."""
    return {"header": header(time_ns, MAP), "pose": _pose(x)}


def twist(v: float, omega: float) -> Fields:
    """``geometry_msgs/Twist``: forward speed ``v`` (m/s) and turn rate ``omega`` (rad/s) in the body frame."""
    return {"linear": _vector(v), "angular": _vector(z=omega)}


#: An unknown covariance (every entry 0, as nav_msgs documents).
_NO_COVARIANCE: Final = [0.0] * 36


def odometry(robot: str, step: Step, time_ns: int) -> Fields:
    """``nav_msgs/Odometry`` of a step's estimate: pose in ``map``, speed and turn rate of ``<r>/base_link``."""
    return {
        "header": header(time_ns, MAP),
        "child_frame_id": base_link(robot),
        "pose": {"pose": _pose(step.x_hat), "covariance": list(_NO_COVARIANCE)},
        "twist": {"twist": twist(step.x_hat[3], step.u[0]), "covariance": list(_NO_COVARIANCE)},
    }


def status(level: int, robot: str, message: str, values: Mapping[str, str], name: str | None = None) -> Fields:
    """``diagnostic_msgs/DiagnosticStatus`` of ``robot``: ``name`` defaults to ``fdi: <robot>``."""
    return {
        "level": level,
        "name": name if name is not None else f"fdi: {robot}",
        "message": message,
        "hardware_id": robot,
        "values": [{"key": k, "value": v} for k, v in values.items()],
    }


def diagnostic_array(statuses: list[Fields], time_ns: int) -> Fields:
    """``diagnostic_msgs/DiagnosticArray``."""
    return {"header": header(time_ns, ""), "status": statuses}


def event_level(kind: str) -> int:
    """The level an event of ``kind`` gives the robots it names (``resumed`` and ``cleared``: OK)."""
    return _EVENT_LEVELS.get(kind, OK)


def event_status(e: Event) -> Fields:
    """A diagnosis event as one ``DiagnosticStatus`` (``/fdi/events``): every field as a key-value."""
    values = {
        "kind": e.kind,
        "t": f"{e.t:.3f}",
        "robot": e.robot or "",
        "candidates": ",".join(e.candidates),
        "signature": "".join(str(s) for s in e.signature),
        "channel": e.channel or "",
    }
    return status(event_level(e.kind), e.robot or "", e.text(), values, name=f"fdi: {e.kind}")
