"""The ROS 2 bridge service: the fleet's diagnosis on ``/diagnostics`` and its poses, live, for ROS 2 tools.

``fdi up --ros2`` starts it as a service of its own (``fdi ros2``): a Zenoh client
that subscribes to what the recorder records and publishes, through one rclpy node
(``fdi_bridge``), the topics of ``fdi.plants.ros2.conventions``: ``/diagnostics`` at
:data:`DIAGNOSTICS_HZ` and at once on every change of a robot's level, the diagnosis
events on ``/fdi/events``, and each robot's true pose and estimate every step.

Like the Foxglove bridge it is read-only and never slows the fleet down: it
publishes nothing on Zenoh but its liveliness token (``alive/ros2``; its own ACL
user in secure mode), a Zenoh callback only appends to a bounded inbox (the oldest
is dropped when full, and counted), one thread converts and publishes every
:data:`BATCH_S` (the same :class:`~fdi.protocol.tap.FleetTap`), and it runs at a
lower CPU priority than the fleet.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping
from typing import Final

import zenoh

from fdi.base.service import install_stop_handlers
from fdi.foxglove_bridge.channels import Band
from fdi.plants.ros2.node import RosNode
from fdi.protocol.tap import FleetTap
from fdi.protocol.transport import client_config, open_session
from fdi.ros2.topics import FleetTopics, Out

__all__ = ["BATCH_S", "DIAGNOSTICS_HZ", "DISCOVERY_S", "NICE", "NODE", "SERVICE", "RosBridge", "main"]

log = logging.getLogger("fdi.ros2")

#: The service's name (its Zenoh user and liveliness token).
SERVICE: Final = "ros2"
#: The bridge's node name on ROS 2.
NODE: Final = "fdi_bridge"
#: ``/diagnostics`` this often at least (ROS's diagnostic_updater publishes at 1 Hz).
DIAGNOSTICS_HZ: Final = 2.0
#: How long the bridge gives ROS 2 discovery to match the subscribers already running (see RosBridge).
DISCOVERY_S: Final = 3.0
#: Seconds between two conversions.
BATCH_S: Final = 0.02
#: How much lower the bridge's CPU priority is than the fleet's.
NICE: Final = 10


class RosBridge:
    """Subscriptions on the fleet; one thread publishes what arrives on ROS 2."""

    def __init__(self, session: zenoh.Session, fleet: str, topics: FleetTopics, node: RosNode) -> None:
        self.topics = topics
        self.node = node
        # Every topic from the start (a ROS 2 tool sees them before the run, and discovery has time to match).
        self._publishers = {topic: node.publisher(topic, msgtype) for topic, msgtype in topics.advertised()}
        self.discovery_s = self._await_discovery()
        self.tap = FleetTap(session, fleet, SERVICE, log)

    def _await_discovery(self) -> float:
        """Give ROS 2 discovery up to :data:`DISCOVERY_S` to match the subscribers already running; seconds taken.

        A message published before its subscriber is matched is lost to it (volatile
        topics), so the bridge is ready only once every topic has a subscriber, or
        discovery has had its time (no one is listening yet: nothing to lose).
        """
        started = time.monotonic()
        while time.monotonic() - started < DISCOVERY_S:
            if all(p.subscribers() > 0 for p in self._publishers.values()):
                break
            time.sleep(0.02)
        return time.monotonic() - started

    def _send(self, out: Out) -> None:
        topic, msgtype, fields = out
        pub = self._publishers.get(topic)
        if pub is None:
            pub = self._publishers[topic] = self.node.publisher(topic, msgtype)
        pub.put(fields)

    def drain(self) -> int:
        """Publish everything waiting, and ``/diagnostics`` if it is due; return how many payloads were taken."""
        items = self.tap.inbox.take()
        for _, msg, recv_ns in self.tap.messages(items):
            for out in self.topics.convert(msg, recv_ns):
                self._send(out)
        now = time.time_ns()
        if self.topics.due(now):
            self._send(self.topics.diagnostics(now))
        return len(items)

    def run(self) -> None:
        self.tap.run(self.drain, BATCH_S)

    def sent(self) -> dict[str, int]:
        return {topic: pub.sent for topic, pub in self._publishers.items()}

    def close(self) -> None:
        self.tap.close()


def main(
    endpoint: str, fleet: str, robots: tuple[str, ...], bands: Mapping[str, Mapping[str, Band]] | None = None
) -> int:
    """Entry point of ``fdi ros2``: publish the fleet on ROS 2 until SIGINT or SIGTERM."""
    os.nice(NICE)
    node = RosNode(NODE, "fdi ros2")
    try:
        topics = FleetTopics(robots, bands, round(1e9 / DIAGNOSTICS_HZ))
        with open_session(client_config(endpoint)) as session:
            bridge = RosBridge(session, fleet, topics, node)
            install_stop_handlers(bridge.tap.stop)
            domain = os.environ.get("ROS_DOMAIN_ID", "0")
            log.info("ros2 bridge ready: node %s, domain %s, discovery %.2f s (fleet %s)",
                     NODE, domain, bridge.discovery_s, fleet)  # fmt: skip
            try:
                bridge.run()
            finally:
                bridge.close()
        sent = bridge.sent()
        log.info(
            "ros2 bridge: %d messages published on %d topics, %d dropped (queue full), %d rejected",
            sum(sent.values()), len(sent), bridge.tap.inbox.dropped, bridge.tap.rejects.total,
        )  # fmt: skip
    finally:
        node.close()
    return 0
