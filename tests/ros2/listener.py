"""A plain rclpy subscriber, as a ROS 2 user's own node would be: it prints what it hears as JSON lines.

Not fdi code (it imports nothing of fdi): the tests run it beside ``fdi up --ros2`` to
see what a ROS 2 tool sees. Usage: ``python listener.py ROBOT [ROBOT ...]``; it prints
``{"ready": true}`` once its subscriptions exist, then one line per message received:
``/diagnostics`` statuses and ``/fdi/events`` in full, and for each robot's pose topics
the stamp and position. It ends on SIGTERM or SIGINT. Its subscriptions keep the last 100 (a robot's
steps come in bursts of a batch).
"""

from __future__ import annotations

import json
import signal
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

DEPTH = 100


def emit(line: dict) -> None:
    line["recv"] = time.time()
    sys.stdout.write(json.dumps(line) + "\n")
    sys.stdout.flush()


def statuses(topic: str):
    def on(msg: DiagnosticArray) -> None:
        emit(
            {
                "topic": topic,
                "status": [
                    {
                        "level": msg_level(s.level),
                        "name": s.name,
                        "message": s.message,
                        "hardware_id": s.hardware_id,
                        "values": {kv.key: kv.value for kv in s.values},
                    }
                    for s in msg.status
                ],
            }
        )

    return on


def msg_level(level: bytes | int) -> int:
    return level[0] if isinstance(level, bytes) else int(level)


def pose(topic: str):
    def on(msg: PoseStamped | Odometry) -> None:
        p = msg.pose.pose if isinstance(msg, Odometry) else msg.pose
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        emit({"topic": topic, "stamp": stamp, "frame": msg.header.frame_id, "x": p.position.x, "y": p.position.y})

    return on


def main() -> None:
    context = Context()
    rclpy.init(args=[], context=context)
    node = rclpy.create_node("test_listener", context=context)
    node.create_subscription(DiagnosticArray, "/diagnostics", statuses("/diagnostics"), DEPTH)
    node.create_subscription(DiagnosticArray, "/fdi/events", statuses("/fdi/events"), DEPTH)
    for r in sys.argv[1:]:
        node.create_subscription(PoseStamped, f"/{r}/pose", pose(f"/{r}/pose"), DEPTH)
        node.create_subscription(Odometry, f"/{r}/estimate", pose(f"/{r}/estimate"), DEPTH)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    emit({"ready": True})
    while not stop:
        executor.spin_once(timeout_sec=0.1)
    rclpy.shutdown(context=context)


if __name__ == "__main__":
    main()
