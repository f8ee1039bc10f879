"""Where a robot's body lives: simulated by its own process, or a robot on ROS 2 that fdi drives (docs/ros2.md)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from fdi.errors import ScenarioError

__all__ = ["PLANTS", "RosTopics", "check_hosted"]

#: Where a robot's body lives: simulated by its own process (``sim``), or a robot on ROS 2 (``ros2``).
PLANTS: Final = ("sim", "ros2")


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
