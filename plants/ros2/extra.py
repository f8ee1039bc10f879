"""The ros2 extra: what to install for the ROS 2 parts, and the check that says so when it is missing."""

from __future__ import annotations

from typing import Final

from fdi.errors import UserError

__all__ = ["INSTALL", "require", "require_rosbags"]

#: What to install for the live ROS 2 parts (the extra's packages).
INSTALL: Final = (
    "pip install 'fdi-fleet[ros2]' (rclpy and the message packages of ROS 2 Jazzy from the package index), "
    "or source a ROS 2 install first (source /opt/ros/jazzy/setup.bash); docs/ros2.md"
)


def require(what: str) -> None:
    """Import rclpy and the message packages, or raise a UserError: ``what`` needs them, and how to get them."""
    try:
        import diagnostic_msgs.msg  # noqa: F401
        import geometry_msgs.msg  # noqa: F401
        import nav_msgs.msg  # noqa: F401
        import rclpy  # noqa: F401
    except ImportError as e:
        raise UserError(f"{what} needs ROS 2's rclpy, which is not installed ({e}): {INSTALL}") from None


def require_rosbags(what: str) -> None:
    """Import rosbags (pure Python, no ROS needed), or raise a :class:`UserError` that says how to install it."""
    try:
        import rosbags.rosbag2  # noqa: F401
    except ImportError as e:
        raise UserError(f"{what} needs rosbags, which is not installed ({e}): pip install 'fdi-fleet[ros2]'") from None
