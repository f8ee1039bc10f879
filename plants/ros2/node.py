"""The small rclpy layer fdi's live ROS 2 parts share: one node in a context of its own, spun in a thread.

:class:`RosNode` starts rclpy in its own ``Context`` (so a process may hold a node
without touching rclpy's global one), makes one node and spins it with a
single-threaded executor in a daemon thread: subscription callbacks run there,
publishing is done from any thread. :meth:`RosNode.publisher` takes plain fields
(``fdi.plants.ros2.conventions``) and builds the message (:func:`build`).

The domain is ROS's own: ``ROS_DOMAIN_ID`` (default 0), and discovery follows
``ROS_AUTOMATIC_DISCOVERY_RANGE`` (the tests set ``LOCALHOST``). Every topic is
reliable and volatile, keeping the last :data:`~fdi.plants.ros2.conventions.QOS_DEPTH`.
"""

from __future__ import annotations

import importlib
import logging
import threading
from collections.abc import Callable, Mapping
from typing import Any

import fdi.plants.ros2.conventions as ros
from fdi.errors import UserError
from fdi.plants.ros2.extra import require

__all__ = ["RosNode", "RosPublisher", "build", "message_class"]

log = logging.getLogger("fdi.ros2")


def message_class(msgtype: str) -> Any:
    """The rclpy class of ``pkg/msg/Name`` (or ``pkg/Name``, as rclpy's field types spell nested ones)."""
    parts = msgtype.split("/")
    pkg, name = parts[0], parts[-1]
    return getattr(importlib.import_module(f"{pkg}.msg"), name)


def build(cls: Any, fields: Mapping[str, Any]) -> Any:
    """An rclpy message of class ``cls`` from plain fields, nested messages and sequences included."""
    msg = cls()
    for name, kind in cls.get_fields_and_field_types().items():
        value = fields[name]
        if kind == "octet":  # rclpy holds a byte as bytes (DiagnosticStatus.level)
            value = bytes([value])
        elif kind.startswith("sequence<") and "/" in kind:
            inner = message_class(kind[len("sequence<") : -1])
            value = [build(inner, v) for v in value]
        elif "/" in kind:
            value = build(message_class(kind), value)
        setattr(msg, name, value)
    return msg


class RosPublisher:
    """One topic: :meth:`put` takes plain fields."""

    def __init__(self, publisher: Any, cls: Any) -> None:
        self._publisher = publisher
        self._cls = cls
        self.sent = 0

    def put(self, fields: Mapping[str, Any]) -> None:
        self._publisher.publish(build(self._cls, fields))
        self.sent += 1

    def subscribers(self) -> int:
        """How many subscriptions are matched to it now."""
        return int(self._publisher.get_subscription_count())


class RosNode:
    """One rclpy node in a context of its own, spinning in a daemon thread until :meth:`close`."""

    def __init__(self, name: str, what: str) -> None:
        require(what)
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.context = Context()
        try:
            rclpy.init(args=[], context=self.context)
            self.node: Any = rclpy.create_node(name, context=self.context)  # Any: rclpy is typed only in part
        except Exception as e:  # rclpy raises its own RCLError kinds, and OSError on a missing shared library
            raise UserError(
                f"{what}: ROS 2 did not start ({type(e).__name__}: {e}); with the pip packages, "
                "LD_LIBRARY_PATH may need the environment's lib/ folder (docs/ros2.md)"
            ) from None
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self._spin, name=f"ros2-{name}", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            while self.context.ok():
                self.executor.spin_once(timeout_sec=0.1)
        except ExternalShutdownException:
            pass

    def publisher(self, topic: str, msgtype: str) -> RosPublisher:
        cls = message_class(msgtype)
        return RosPublisher(self.node.create_publisher(cls, topic, ros.QOS_DEPTH), cls)

    def subscribe(self, topic: str, msgtype: str, callback: Callable[[Any], None]) -> None:
        """Call ``callback(msg)`` (in the spinning thread) for every message on ``topic``."""
        self.node.create_subscription(message_class(msgtype), topic, callback, ros.QOS_DEPTH)

    def close(self) -> None:
        """Stop spinning, then take the node down."""
        import rclpy

        if self.context.ok():
            rclpy.shutdown(context=self.context)
        self._thread.join(2.0)
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
