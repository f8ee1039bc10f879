"""Where a robot's body lives: simulated by its own process, or a robot on ROS 2 that fdi drives (docs/ros2.md); and
what a body can do (``[plant]``: its limits)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from fdi.errors import ScenarioError

__all__ = ["PLANTS", "Limits", "RosTopics", "check_hosted"]

#: Where a robot's body lives: simulated by its own process (``sim``), or a robot on ROS 2 (``ros2``).
PLANTS: Final = ("sim", "ros2")


@dataclass(frozen=True, slots=True)
class Limits:
    """What the body can do (``[plant]``): its speed, and the acceleration and turn rate its actuators deliver.

    The defaults fit a small wheeled robot (a Jackal-sized one: 2 m/s) and lie above everything the shipped
    scenarios command (at most 1.7 m/s, 1.9 m/s^2 and 5.9 rad/s, in the start transient): their runs are
    unchanged. A command beyond them is cut by the controller, an applied input by the plant.
    """

    max_speed: float = 2.0  # m/s
    max_accel: float = 3.0  # m/s^2
    max_turn_rate: float = 8.0  # rad/s


@dataclass(frozen=True, slots=True)
class RosTopics:
    """The ROS 2 topics of a robot fdi does not simulate (``plant = "ros2"``; docs/ros2.md).

    ``measurement``: ``geometry_msgs/PoseStamped``, the measured position (x and y are used);
    ``cmd_vel``: ``geometry_msgs/Twist``, the command fdi sends every step; ``truth``:
    ``nav_msgs/Odometry``, the body's true state where one is known (a simulator's ground
    truth), else empty: the robot's truth is then its estimate.
    """

    measurement: str
    cmd_vel: str
    truth: str = ""

    @classmethod
    def default(cls, robot: str) -> RosTopics:
        """``/<r>/measured_pose`` and ``/<r>/cmd_vel``, no truth."""
        return cls(f"/{robot}/measured_pose", f"/{robot}/cmd_vel")


def check_hosted(ros2_robots: tuple[str, ...], k: int) -> None:
    """Refuse robot hosts (``k > 1``) in a fleet with robots on ROS 2: each of those runs a process of its own."""
    if k > 1 and ros2_robots:
        raise ScenarioError(
            f'deploy.robots_per_process: {ros2_robots[0]!r} is a ROS 2 robot (plant = "ros2"), which runs in a '
            f"process of its own; robot hosts (robots_per_process = {k}) simulate their robots: use 1"
        )
