"""A unicycle robot on ROS 2, as a ROS 2 user's own node: the robot ``plant = "ros2"`` drives.

Plain rclpy, nothing of fdi. It holds a unicycle ``[x, y, theta, v]`` that stands at
its initial pose until its first ``cmd_vel`` (``geometry_msgs/Twist``), then moves in
ticks of ``--te`` seconds with the newest command held (zero-order hold):

    x += te v cos(theta);  y += te v sin(theta);  theta += te angular.z;  v = linear.x

plus a Gaussian disturbance of ``--process-std`` on each state. Its time is the wall
clock's, as a body's is: a timer callback that comes late runs the ticks it missed, so
a busy machine delays what it says, never where it is. After each tick it publishes
its measured position (``geometry_msgs/PoseStamped``, x and y with ``--measurement-std``
noise, stamped with the tick's time) and its ground truth (``nav_msgs/Odometry``). ``--fault-at T --offset M`` adds
``M`` metres to the x measurement from ``T`` seconds after its first command (a
biased sensor). It prints ``{"ready": true}`` once it publishes, and ends on SIGTERM
or SIGINT. Example (docs/ros2.md)::

    python examples/ros2_unicycle.py --robot s1 --initial -0.3 0 0 0.5 --fault-at 15 --offset 0.5
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped, Twist
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--robot", required=True, help="its namespace: /<robot>/cmd_vel, /<robot>/measured_pose, ...")
    p.add_argument("--initial", type=float, nargs=4, default=[0.0, 0.0, 0.0, 0.5], metavar=("X", "Y", "THETA", "V"))
    p.add_argument("--te", type=float, default=0.01, help="tick (s), default 0.01")
    p.add_argument("--measurement-std", type=float, default=0.02, help="position sensor noise (m), default 0.02")
    p.add_argument("--process-std", type=float, default=1e-3, help="disturbance per tick on each state, default 1e-3")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fault-at", type=float, help="seconds after the first command when the x sensor gets biased")
    p.add_argument("--offset", type=float, default=0.5, help="the bias on x (m), default 0.5")
    return p.parse_args()


class Unicycle:
    def __init__(self, args: argparse.Namespace, node: rclpy.node.Node) -> None:
        self.args = args
        self.x = np.array(args.initial, dtype=float)
        self.cmd: tuple[float, float] | None = None
        self.started: float | None = None  # wall time of the first command: tick 0
        self.ticks = 0
        self.rng = np.random.default_rng(args.seed)
        r = args.robot
        self.measured = node.create_publisher(PoseStamped, f"/{r}/measured_pose", 10)
        self.truth = node.create_publisher(Odometry, f"/{r}/ground_truth", 10)
        node.create_subscription(Twist, f"/{r}/cmd_vel", self.on_cmd, 10)
        node.create_timer(args.te, self.tick)

    def on_cmd(self, msg: Twist) -> None:
        if math.isfinite(msg.linear.x) and math.isfinite(msg.angular.z):
            self.cmd = (msg.linear.x, msg.angular.z)
            if self.started is None:
                self.started = time.time()

    def tick(self) -> None:
        a = self.args
        if self.cmd is None or self.started is None:  # standing still until the first command
            self.publish(time.time())
            return
        due = int((time.time() - self.started) / a.te)  # the ticks the wall clock has reached
        while self.ticks < due:
            v_cmd, omega = self.cmd
            x, te = self.x, a.te
            moved = np.array([x[0] + te * x[3] * math.cos(x[2]), x[1] + te * x[3] * math.sin(x[2]),
                              x[2] + te * omega, v_cmd])  # fmt: skip
            self.x = moved + a.process_std * self.rng.standard_normal(4)
            self.ticks += 1
        self.publish(self.started + self.ticks * a.te)

    def publish(self, at: float) -> None:
        a, x = self.args, self.x
        z = x[:2] + a.measurement_std * self.rng.standard_normal(2)
        if a.fault_at is not None and self.started is not None and at - self.started >= a.fault_at:
            z[0] += a.offset
        sec, nanosec = divmod(round(at * 1e9), 1_000_000_000)
        stamp = Time(sec=sec, nanosec=nanosec)
        m = PoseStamped()
        m.header.stamp, m.header.frame_id = stamp, "map"
        m.pose.position.x, m.pose.position.y = float(z[0]), float(z[1])
        m.pose.orientation.w = 1.0
        self.measured.publish(m)
        o = Odometry()
        o.header.stamp, o.header.frame_id, o.child_frame_id = stamp, "map", f"{a.robot}/base_link"
        o.pose.pose.position.x, o.pose.pose.position.y = float(x[0]), float(x[1])
        o.pose.pose.orientation.z, o.pose.pose.orientation.w = math.sin(x[2] / 2), math.cos(x[2] / 2)
        o.twist.twist.linear.x = float(x[3])
        self.truth.publish(o)


def main() -> None:
    args = parse()
    context = Context()
    rclpy.init(args=[], context=context)
    node = rclpy.create_node(f"unicycle_{args.robot}", context=context)
    Unicycle(args, node)
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    sys.stdout.write(json.dumps({"ready": True}) + "\n")
    sys.stdout.flush()
    while not stop:
        executor.spin_once(timeout_sec=0.1)
    rclpy.shutdown(context=context)


if __name__ == "__main__":
    main()
