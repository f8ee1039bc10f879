"""A robot on ROS 2 as a member of the fleet: its process measures and commands it instead of simulating it.

``[[robots]] plant = "ros2"`` gives a robot's process a :class:`RosPlant` (an
:class:`~fdi.agents.robot.ExternalPlant`): the EKF, the consensus, the controller
and the residuals run as for any robot, on a body fdi does not simulate. Topics
(:class:`~fdi.base.scenario.RosTopics`, defaults in brackets):

``measurement`` (``/<r>/measured_pose``), ``geometry_msgs/PoseStamped``
    the position sensor. A step due at wall time ``t0 + t`` waits (:data:`MEASURE_WAIT`,
    while the robot is talking) for a message of its tick, then takes the newest
    stamped no later than that (and not taken before): a step that runs late, or
    catches up after a pause of its process, still measures where the robot was at
    its own time. Its age (due time minus stamp) goes to the filter, which compares it
    with where the estimate was then (``UnicycleEkf.update_past``): a late measurement
    is no evidence of a fault. One older than ``MEASUREMENT_MAX_AGE`` is not used, and
    counts in the step's ``stale`` (a timing condition). A step with no message runs on
    its prediction alone (``measured`` false), as under a dropout. The stamps must be
    on fdi's clock (the same machine, or clocks kept together by NTP or PTP).
``cmd_vel`` (``/<r>/cmd_vel``), ``geometry_msgs/Twist``
    sent once per step. The model's input is ``u = [omega, a]`` (turn rate, forward
    acceleration) held over ``Te``; a robot takes a speed, so ``linear.x`` is the
    speed the model reaches at the end of the step, ``v_hat + Te a``, and
    ``angular.z`` is ``omega``. The robot holds the command until the next one.
``truth`` (none), ``nav_msgs/Odometry``
    the body's true pose and speed, where one is known (a simulator's ground truth).
    It is the robot's truth in its steps, which its followers sense under ``sensed``
    coupling; without it the truth is the robot's estimate.

Timing: fdi steps the robot at ``t0 + k Te`` on the wall clock (realtime clock,
speed 1 only), and assumes it measures at ``1 / Te`` or faster: a measurement a step
older than its step's time shifts the position by ``v Te`` (5 mm at 0.5 m/s and
10 ms, against a 20 mm sensor). A command computed late is applied late: the
robot's steps must keep their time (a late step is counted in the robot's timing,
and the diagnoser holds a robot whose steps run too late as ``late``). Messages
that are not finite are refused and counted.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from typing import Any

import numpy as np

import fdi.plants.ros2.conventions as ros
from fdi.agents.timing import INPUT_WAIT, input_wait
from fdi.base.path import Array
from fdi.base.plants import RosTopics
from fdi.base.scenario import Scenario
from fdi.errors import ScenarioError, UserError
from fdi.plants.ros2.node import RosNode

__all__ = ["MEASURE_WAIT", "RECENT", "STAMP_SLACK", "RosPlant", "ros2_plant"]

log = logging.getLogger("fdi.ros2")

#: Measurements kept for the steps that run late (a second at 100 Hz).
RECENT = 100
#: A measurement stamped up to this much after a step's due time still counts as that step's (s).
STAMP_SLACK = 0.002
#: How long a step waits for its measurement (one stamped within a tick of its due time) while the robot is
#: talking (s): the wait for a neighbour's message (``fdi.agents.timing.input_wait``), so a robot gone quiet
#: costs one wait, then none until it speaks again.
MEASURE_WAIT = INPUT_WAIT


class RosPlant:
    """The body of ``robot``, on ROS 2: newest measurement and truth in, one ``cmd_vel`` per step out.

    Parameters
    ----------
    robot : the robot's id (its node is ``fdi_<robot>``).
    topics : its topics.
    wait : seconds to wait for its first measurement (the robot must be up before the run starts).

    Raises
    ------
    UserError
        rclpy is missing, or no measurement came within ``wait`` (the message says where it listened).
    """

    def __init__(self, robot: str, topics: RosTopics, wait: float, te: float = 0.01) -> None:
        self.robot = robot
        self.topics = topics
        self.te = te
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)  # a measurement came
        self._heard = -math.inf  # when the newest measurement arrived (wall clock)
        self._quiet = False  # a step gave up waiting for it (fdi.agents.timing.input_wait); until the next one
        self._first = threading.Event()  # a measurement came
        self._first_truth = threading.Event()
        #: Recent measurements, oldest first: (stamp on the wall clock, [x, y]).
        self._recent: deque[tuple[float, Array]] = deque(maxlen=RECENT)
        self._taken = -math.inf  # the stamp of the last measurement a step took
        self.t0: float | None = None
        self._truth: Array | None = None
        self.counts = {"measurements": 0, "truths": 0, "commands": 0, "rejected": 0, "steps_unmeasured": 0,
                       "steps_waited_out": 0, "ages_over_a_step": 0}  # fmt: skip
        self.node = RosNode(f"fdi_{robot}", f'robot {robot} (plant = "ros2")')
        try:
            self.node.subscribe(topics.measurement, ros.POSE_STAMPED, self._on_measurement)
            if topics.truth:
                self.node.subscribe(topics.truth, ros.ODOMETRY, self._on_truth)
            self._cmd = self.node.publisher(topics.cmd_vel, ros.TWIST)
            if not self._first.wait(wait):
                raise UserError(
                    f'robot {robot} (plant = "ros2"): no measurement on {topics.measurement} in {wait:g} s; '
                    "start the robot's node first, in the same ROS_DOMAIN_ID (docs/ros2.md)"
                )
            if topics.truth and not self._first_truth.wait(wait):
                raise UserError(f"robot {robot}: nothing on its truth topic {topics.truth} in {wait:g} s")
        except BaseException:
            self.node.close()
            raise
        log.info("%s: ROS 2 robot on %s (measurements), %s (commands)%s", robot, topics.measurement,
                 topics.cmd_vel, f", {topics.truth} (truth)" if topics.truth else "")  # fmt: skip

    # ------------------------------------------------------------ ROS callbacks (the node's thread)

    def _on_measurement(self, msg: Any) -> None:
        z = np.array([msg.pose.position.x, msg.pose.position.y], dtype=float)
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if not np.isfinite(z).all() or not math.isfinite(stamp):
            self.counts["rejected"] += 1
            return
        with self._lock:
            if self._recent and stamp <= self._recent[-1][0]:  # out of order, or stamped with no clock
                stamp = time.time()
            self._recent.append((stamp, z))
            self._heard, self._quiet = time.time(), False
            self.counts["measurements"] += 1
            self._arrived.notify_all()
        self._first.set()

    def _on_truth(self, msg: Any) -> None:
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        x = np.array([p.x, p.y, ros.yaw(q.z, q.w), msg.twist.twist.linear.x], dtype=float)
        if not np.isfinite(x).all():
            self.counts["rejected"] += 1
            return
        with self._lock:
            self._truth = x
            self.counts["truths"] += 1
        self._first_truth.set()

    # ------------------------------------------------------------ ExternalPlant (the robot's main thread)

    def start(self, t0: float) -> None:
        """The run's start on the wall clock: a step at simulation time ``t`` is due at ``t0 + t``."""
        self.t0 = t0

    def measure(self, t: float) -> tuple[Array, float] | None:
        """The newest measurement stamped by the step's due time and not taken before, and its age (s).

        The step waits for it (:data:`MEASURE_WAIT`) while the robot is talking: a measurement
        of this step's tick that was held up on the way (the robot's process, or this one,
        starved) is still taken at its own time, not an older one in its place.
        """
        due = (self.t0 + t if self.t0 is not None else time.time()) + STAMP_SLACK
        z, stamp_taken = None, 0.0
        with self._lock:
            began = time.time()
            while not self._quiet and (not self._recent or self._recent[-1][0] < due - STAMP_SLACK - self.te):
                left, began = input_wait(time.time(), began, self._heard)  # the wait for a neighbour's message
                if left is None:  # gone quiet: one wait, then none until it speaks again
                    self._quiet = True
                    self.counts["steps_waited_out"] += 1
                    break
                self._arrived.wait(left)
            for stamp, value in reversed(self._recent):
                if stamp <= due:
                    if stamp > self._taken:
                        z, self._taken, stamp_taken = value, stamp, stamp
                    break
        if z is None:
            self.counts["steps_unmeasured"] += 1
            return None
        age = max(0.0, due - STAMP_SLACK - stamp_taken)
        self.counts["ages_over_a_step"] += int(age > self.te)
        return z, age

    def truth(self) -> Array | None:
        with self._lock:
            return None if self._truth is None else self._truth.copy()

    def command(self, x_hat: Array, u: Array, te: float) -> None:
        omega, a = float(u[0]), float(u[1])
        v = float(x_hat[3]) + te * a
        if math.isfinite(v) and math.isfinite(omega):
            self._cmd.put(ros.twist(v, omega))
            self.counts["commands"] += 1

    def close(self) -> None:
        self._cmd.put(ros.twist(0.0, 0.0))  # stop the robot
        self.node.close()


def ros2_plant(scenario: Scenario, robot: str, clock: str, speed: float) -> RosPlant | None:
    """The ROS 2 body of a robot with ``plant = "ros2"`` (None: simulated here); refuses a pace it cannot keep."""
    spec = scenario.robots[scenario.ids.index(robot)]
    if spec.plant != "ros2" or spec.ros2 is None:
        return None
    if clock != "realtime" or speed != 1.0:
        raise ScenarioError(
            f'robot {robot} is a ROS 2 robot (plant = "ros2"): it runs on the wall clock at speed 1, '
            f"not --clock {clock} --speed {speed:g}"
        )
    # It must be there before the run: wait for its first measurement, within deploy's readiness timeout.
    return RosPlant(robot, spec.ros2, wait=0.75 * scenario.deploy.ready_timeout, te=scenario.te)
