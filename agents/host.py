"""A robot host: several robots of a fleet in one process, behind one Zenoh session (``fdi host``).

One process per robot costs a process's floor for each robot: a Zenoh client waking
at 100 Hz, and a step that runs cold after every sleep. A host steps its K robots
together (``fdi.agents.hostcore``, over arrays) and shares one session, so a robot
costs what its maths and its messages cost. Each robot keeps its identity: its own
liveliness token and key expressions (pose, steps, report, progress, commands), its
faults (``fdi inject ROBOT`` reaches it), its timing figures and its own ``late``,
``silent`` and ``lost``.

The timing model is the robot process's (``fdi.agents.process``, whose notes say
why): at step ``k`` a robot uses each in-neighbour's newest message of step
``<= k - 1`` that its link lets through; a realtime step waits for an in-neighbour
outside the host while it is still talking; a lockstep step waits for every such
neighbour's step ``k - 1``. A link between two robots of the host goes through the
same link model (delay, jitter and loss, drawn per link), so the physics of a
scenario does not depend on how many robots share a process; without impairment,
the follower reads its leader's step ``k - 1`` straight from the host's arrays.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import zenoh

from fdi.agents.commands import commanded_fault, fleet_offsets
from fdi.agents.host_edges import HostEdges, Published
from fdi.agents.hostcore import EdgeInputs, HostCore, HostStep, HostTiming
from fdi.agents.params import robot_params
from fdi.agents.process import LOCKSTEP_TIMEOUT_S
from fdi.agents.resume import recorded_so_far
from fdi.agents.timing import input_wait
from fdi.base.scenario import Scenario
from fdi.base.service import install_stop_handlers
from fdi.errors import EXIT_OK, EXIT_STUCK, ProtocolError, ScenarioError
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.meaning import FRESH_S, RunBounds, ahead_of_clock
from fdi.protocol.messages import (
    Command,
    Flush,
    HostSteps,
    Pose,
    Progress,
    Report,
    Start,
    robot_report,
    urgent_rows,
)
from fdi.protocol.receive import receive
from fdi.protocol.stats import FleetTicks
from fdi.protocol.transport import client_config, open_session

__all__ = ["Host", "main"]

log = logging.getLogger("fdi.host")


@dataclass(slots=True)
class _Robot:
    """One robot of the host: what it sent, its batch, its timing, whether it crashed."""

    id: str
    sent: dict[str, int] = field(default_factory=lambda: {"pose": 0, "steps": 0})
    residuals: int = 0
    crashed: bool = False
    reported: bool = False


class Host:
    """The shell around one :class:`~fdi.agents.hostcore.HostCore`: subscriptions, clock, publications."""

    def __init__(
        self,
        scenario: Scenario,
        name: str,
        robots: tuple[str, ...],
        session: zenoh.Session,
        fleet: str,
        clock: str,
        speed: float,
    ) -> None:
        unknown = [r for r in robots if r not in scenario.ids]
        if unknown or not robots:
            raise ScenarioError(f"unknown robots {unknown or '(none)'}; the fleet is {', '.join(scenario.ids)}")
        self.scenario, self.name, self.fleet, self.clock, self.speed = scenario, name, fleet, clock, speed
        self.session = session
        params = [p for p in robot_params(scenario) if p.id in robots]
        self.core = HostCore(params, scenario.seed, keep=scenario.recovery)
        self.ids = self.core.ids
        self.index = {r: i for i, r in enumerate(self.ids)}
        self.robots = [_Robot(r) for r in self.ids]
        #: Every robot's ticks: they start together, at the host's lag.
        self.ticks = FleetTicks(scenario.te / speed, len(self.ids))
        self.rejects = RejectCounter(logger=log)
        self.bounds = RunBounds(scenario.te, scenario.steps, FRESH_S)
        self.cond = threading.Condition()
        self.stop = threading.Event()
        self.started = threading.Event()
        self.t0 = 0.0
        self.commands: deque[Command] = deque()
        self._batch_size = scenario.deploy.batch
        #: Guards the robots' batches, their counts and ``_flush_upto`` (the main thread and a Flush's).
        self._batch_lock = threading.Lock()
        self._flush_upto = -1
        #: Whether the run's last step was stepped (each robot's report says so).
        self._ended = False
        self._sensed = params[0].coupling == "sensed"
        # How each in-edge reaches its follower (``fdi.agents.host_edges``), and what each robot last
        # published for the followers that read it from the host's arrays.
        self.edges = HostEdges(scenario, self.core)
        n = len(self.ids)
        self._held = Published.none(n)
        followed_outside = {nb for r in scenario.ids if r not in self.index for nb in scenario.in_neighbours(r)}
        # With recovery, a robot outside may be routed to any robot that has followers (a lost one's in-neighbour).
        followed = {nb for r in scenario.ids for nb in scenario.in_neighbours(r)} if scenario.recovery else set()
        self._publishes_pose = [r in followed_outside or r in followed for r in self.ids]
        cong = zenoh.CongestionControl.BLOCK
        self._pose_pubs = {
            i: session.declare_publisher(keys.pose(fleet, r), congestion_control=cong)
            for i, r in enumerate(self.ids)
            if self._publishes_pose[i]
        }
        self._needs_step = self._stepped_as_steps()
        #: The host's batch: each step's columns (:meth:`HostStep.columns`), sent as one HostSteps.
        self._batch: list[tuple[np.ndarray, np.ndarray]] = []
        self._steps_pub = session.declare_publisher(keys.steps(fleet, name), congestion_control=cong)
        self._progress_pub = session.declare_publisher(keys.progress(fleet))
        #: The pose subscription of each robot outside that its robots follow (a route may add one).
        self._poses = {src: session.declare_subscriber(keys.pose(fleet, src), self._on_neighbour)
                       for src in self.edges.from_outside}  # fmt: skip
        self._subs = [
            session.declare_subscriber(f"{keys.PREFIX}/{fleet}/cmd/*", self._on_command),
            session.declare_subscriber(keys.start(fleet), self._on_start),
            session.declare_subscriber(keys.flush(fleet), self._on_flush),
        ]
        # Each robot's token (the diagnoser's and the viewers' view of who is there), then the host's own,
        # last: once deploy sees it, every subscription above exists.
        self._tokens = [session.liveliness().declare_token(keys.liveliness(fleet, r)) for r in self.ids]
        self._tokens.append(session.liveliness().declare_token(keys.liveliness(fleet, name)))

    def _stepped_as_steps(self) -> set[int]:
        """The robots whose step is needed as a Step: those that publish a pose, or feed an impaired link inside."""
        return {i for i in range(len(self.ids)) if self._publishes_pose[i] or i in self.edges.to_inboxes}

    def _rewire(self) -> None:
        """After a route: the host's in-edges again (those it keeps keep their inboxes), and a subscription to the
        pose of each robot outside that it follows for the first time."""
        with self.cond:
            self.edges = HostEdges(self.scenario, self.core, before=self.edges)
            self._needs_step = self._stepped_as_steps()
        for src in self.edges.from_outside:
            if src not in self._poses:
                self._poses[src] = self.session.declare_subscriber(keys.pose(self.fleet, src), self._on_neighbour)

    @property
    def outside(self) -> list[str]:
        """The robots outside the host that its robots follow."""
        return list(self.edges.from_outside)

    # ------------------------------------------------------------ callbacks (Zenoh threads)

    def _on_neighbour(self, sample: zenoh.Sample) -> None:
        arrived = time.time()
        key = str(sample.key_expr)
        env = receive(key, sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is None or not isinstance(pose := env.msg, Pose):
            return
        if self.clock == "realtime" and self.started.is_set():
            why = ahead_of_clock(pose.k, arrived, self.t0, self.speed, self.scenario.te)
            if why is not None:
                self.rejects.reject(key, ProtocolError(why))
                return
        msg = pose.truth() if self._sensed else pose.state()
        with self.cond:
            for in_edge in self.edges.outside_in.get(msg.robot, ()):
                if (why := in_edge.arrive(msg, arrived, env.send_time)) is not None:
                    self.rejects.reject(key, ProtocolError(why))
                    return
            self.cond.notify_all()

    def _on_command(self, sample: zenoh.Sample) -> None:
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects)
        if env is None or not isinstance(msg := env.msg, Command) or msg.robot not in self.index:
            return  # a command to a robot of another host
        with self.cond:
            self.commands.append(msg)
            self.cond.notify_all()

    def _on_start(self, sample: zenoh.Sample) -> None:
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is None or not isinstance(msg := env.msg, Start) or self.started.is_set():
            return
        self.t0 = msg.t0
        self.started.set()

    def _on_flush(self, sample: zenoh.Sample) -> None:
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is None or not isinstance(msg := env.msg, Flush):
            return
        with self._batch_lock:
            self._flush_upto = max(self._flush_upto, msg.k)
            self._send_batch()

    # ------------------------------------------------------------ main thread

    def _apply_commands(self, k: int) -> None:
        with self.cond:
            commands = list(self.commands)
            self.commands.clear()
        for cmd in commands:
            i = self.index[cmd.robot]
            if cmd.action == "inject":
                refuse = functools.partial(self.rejects.refuse, keys.command(self.fleet, cmd.robot))
                f = commanded_fault(cmd, cmd.robot, k, self.scenario, refuse)
                if f is None:
                    continue
                if f.is_clock:
                    refuse(f"fault: clock_skew on {cmd.robot}, whose host's robots share one clock (give it a "
                           "process of its own: deploy.robots_per_process = 1)")  # fmt: skip
                    continue
                if not f.is_link:
                    self.core.inject(i, f)
                elif not self.edges.inject(i, f):
                    refuse(f"fault: {f.edge} has no inbox of its own in this host (put the fault in the "
                           "scenario's [[faults]] to give it one)")  # fmt: skip
                    continue
                report = Report(cmd.robot, {"injected": f.as_dict()})
                self._put_report(cmd.robot, encode(report, k, time.time()))
            elif cmd.action in ("accommodate", "restore", "route"):  # the diagnoser's recovery (fdi.diagnoser.recovery)
                try:
                    self.core.recover(i, cmd, k * self.scenario.te, fleet_offsets(self.scenario))
                except ValueError as e:
                    self.rejects.refuse(keys.command(self.fleet, cmd.robot), f"{cmd.action}: {e}")
                    continue
                if cmd.action == "route":
                    self._rewire()
                log.warning("%s: %s %s at t = %.2f s", cmd.robot, cmd.action, cmd.fault, k * self.scenario.te)
            elif cmd.action == "clear":
                log.info("%s: clearing faults at t = %.2f s", cmd.robot, k * self.scenario.te)
                self.core.clear_faults(i)
                self.edges.clear(i)
            # "stop" ends a robot process; a host serves several robots and ends with the run

    def _inputs(self, k: int) -> tuple[EdgeInputs, HostTiming] | None:
        """What every in-edge holds at step ``k``, and each robot's timing from it; None if the run must stop."""
        with self.cond:
            if self.clock == "lockstep":
                self._await_lockstep(k)
            else:
                self._await_talking(k)
            if self.stop.is_set():
                return None
            inputs, age, stale, sent = self.edges.gather(k, self._held)
        if self.clock == "realtime":
            heard = np.isfinite(sent) & (sent > 0)
            age_ms = np.where(heard, np.maximum(time.time() - np.where(heard, sent, 0.0), 0.0) * 1e3, 0.0)
        else:
            age_ms = age * self.scenario.te * 1e3
        return inputs, HostTiming(age, stale, age_ms)

    def _await_lockstep(self, k: int) -> None:
        """Lockstep: wait for every outside in-neighbour's step ``k - 1`` (lock held)."""
        deadline = time.monotonic() + LOCKSTEP_TIMEOUT_S
        outside = [in_edge for edges in self.edges.outside_in.values() for in_edge in edges]
        while not self.stop.is_set() and not all(e.inbox.newest_k >= k - 1 for e in outside):
            left = deadline - time.monotonic()
            if left <= 0:
                late = sorted(
                    {s for s, edges in self.edges.outside_in.items() if any(e.inbox.newest_k < k - 1 for e in edges)}
                )
                raise TimeoutError(f"lockstep step {k}: nothing from {', '.join(late)} for {LOCKSTEP_TIMEOUT_S:g} s")
            self.cond.wait(min(left, 0.5))

    def _await_talking(self, k: int) -> None:
        """Realtime: wait for each outside in-neighbour's step ``k - 1`` while it is still talking (lock held)."""
        began = time.time()
        for edges in self.edges.outside_in.values():
            e = edges[0]  # one neighbour's messages reach all its inboxes at once
            while e.inbox.newest_k < k - 1 and not e.quiet and not self.stop.is_set():
                left, began = input_wait(time.time(), began, e.last_arrival)
                if left is None:
                    for other in edges:
                        other.quiet = True
                    break
                self.cond.wait(left)

    def _wait_tick(self, k: int) -> float | None:
        """Sleep until step ``k`` is due (realtime); how late it starts (s), None on stop."""
        target = self.t0 + k * self.scenario.te / self.speed
        delay = target - time.time()
        if delay > 0.0 and self.stop.wait(delay):
            return None
        return max(0.0, time.time() - target)

    def _publish(self, step: HostStep, timing: HostTiming, lag: float) -> None:
        now = time.time()
        fresh = np.flatnonzero(step.stepped)
        needed = [i for i in fresh.tolist() if i in self._needs_step]
        rows = step.rows(needed) if needed else None
        self.ticks.add(fresh, lag, timing.stale)
        for i in needed:
            assert rows is not None
            robot = self.robots[i]
            s = rows.step(i, robot.id, timing.of(i, lag * 1e3))
            if (pub := self._pose_pubs.get(i)) is not None:
                pub.put(encode(s.pose(), s.k, now))
                robot.sent["pose"] += 1
            for e in self.edges.to_inboxes.get(i, ()):  # an inbox inside the host: no transport, only the link
                edge = self.edges.inboxes[e]
                edge.received += 1
                extra = edge.inbox.offer(s.truth() if self._sensed else s.state(), now)
                if extra is not None:
                    edge.latency.add(0.0, extra)
        ints, floats = step.columns(fresh, timing, lag * 1e3)
        urgent = bool(urgent_rows(ints, floats).any())
        with self._batch_lock:
            self._batch.append((ints, floats))
            if len(self._batch) >= self._batch_size or urgent or step.k <= self._flush_upto:
                self._send_batch()
        held = self._held
        held.k[fresh] = step.k
        held.x[fresh] = step.x[fresh] if self._sensed else step.x_hat[fresh]
        held.u[fresh] = step.u_applied[fresh] if self._sensed else step.u[fresh]
        held.wall[fresh] = now

    def _send_batch(self) -> None:
        """Every robot's steps not sent yet, as one batch of the host (``_batch_lock`` held)."""
        if not self._batch:
            return
        ints = np.concatenate([i for i, _ in self._batch])
        floats = np.concatenate([f for _, f in self._batch])
        batch = HostSteps(self.name, self.ids, ints, floats)
        self._steps_pub.put(encode(batch, int(ints[0, 1]), time.time()))
        counts = np.bincount(ints[:, 0], minlength=len(self.ids))
        for i in np.flatnonzero(counts).tolist():
            robot = self.robots[i]
            robot.sent["steps"] += 1
            robot.residuals += int(counts[i])
        self._batch.clear()

    def run(self, t0: float | None = None) -> int:
        """Wait for the start, step every robot to the end, report; the exit code."""
        te = self.scenario.te
        k0 = 0
        if t0 is not None:
            self.t0 = t0
            k0 = max(0, math.ceil((time.time() - t0) * self.speed / te))
            for i, robot in enumerate(self.robots):
                last, batches, steps = recorded_so_far(self.session, self.fleet, robot.id, self.scenario, self.rejects)
                robot.sent["steps"] += batches
                robot.residuals += steps
                if self._publishes_pose[i]:
                    robot.sent["pose"] += steps
                if last is not None:
                    self.core.resume(i, last.truth(), last.state(), k0)
            log.warning("%s: restarted at step %d (t = %.2f s)", self.name, k0, k0 * te)
        else:
            while not self.started.wait(0.2):
                if self.stop.is_set():
                    return EXIT_OK
        log.info("%s: start, %d robots (clock %s, speed %g)", self.name, len(self.ids), self.clock, self.speed)
        every = max(1, round(0.5 / te))
        for k in range(k0, self.scenario.steps):
            if self.stop.is_set():
                break
            lag = 0.0
            if self.clock == "realtime":
                waited = self._wait_tick(k)
                if waited is None:
                    break
                lag = waited
            self._apply_commands(k)
            got = self._inputs(k)
            if got is None:
                break
            step = self.core.step(k, got[0])
            self._publish(step, got[1], lag)
            self._report_crashes(k)
            if k % every == 0:
                for i, robot in enumerate(self.robots):
                    if not robot.crashed:
                        progress = Progress(robot.id, k * te, k, 0, int(self.ticks.late[i]))
                        self._progress_pub.put(encode(progress, k, time.time()))
        else:
            self._ended = True  # ran to the last step (stopped, or its inputs gone, it did not)
        for i in range(len(self.robots)):
            self._report(i)
        # Stay connected (and silent) until deploy says stop, so nothing in flight is cut off.
        self.stop.wait(60.0)
        return EXIT_OK

    def _report_crashes(self, k: int) -> None:
        """A robot whose crash fault fired reports at once (as its own process would, dying): nothing more comes."""
        t = k * self.scenario.te
        for i in self.core.faulty:  # those with a fault only: a step of 500 robots checks a few
            robot = self.robots[i]
            if not robot.crashed and any(f.kind == "crash" and f.start <= t for f in self.core.params[i].faults):
                robot.crashed = True
                log.warning("%s: simulated crash at t = %.2f s", robot.id, t)
                self._report(i)

    def _report(self, i: int) -> None:
        """Robot ``i``'s end-of-run report, once; the host's rejections go in its first robot's only."""
        robot = self.robots[i]
        if robot.reported:
            return
        robot.reported = True
        with self._batch_lock:
            self._send_batch()
        with self.cond:
            edges = self.edges.report(i)
        rejected = self.rejects.counts() if i == 0 else {}
        report = robot_report(
            robot.id, sent=robot.sent, residuals=robot.residuals, edges=edges, timing=self.ticks.of(i).summary(),
            rejected=rejected, crashed=robot.crashed, ended=self._ended, robot=robot.id, clock=self.clock,
            host=self.name,
        )  # fmt: skip
        self._put_report(robot.id, encode(report, 0, time.time()))

    def _put_report(self, robot: str, payload: bytes) -> None:
        """A robot's report, never dropped on a busy link (what a robot's own report publisher does)."""
        self.session.put(keys.report(self.fleet, robot), payload, congestion_control=zenoh.CongestionControl.BLOCK)

    def close(self) -> None:
        for token in self._tokens:
            token.undeclare()
        for sub in (*self._subs, *self._poses.values()):
            sub.undeclare()


def main(
    scenario: Scenario,
    name: str,
    robots: tuple[str, ...],
    endpoint: str,
    fleet: str,
    clock: str,
    speed: float,
    t0: float | None = None,
) -> int:
    """Entry point of ``fdi host``."""
    with open_session(client_config(endpoint)) as session:
        host = Host(scenario, name, robots, session, fleet, clock, speed)
        install_stop_handlers(host.stop)
        log.info("%s ready (pid %d): %d robots, in-neighbours outside it %s",
                 name, os.getpid(), len(robots), sorted(host.outside) or "none")  # fmt: skip
        try:
            return host.run(t0)
        except TimeoutError as e:
            log.error("%s", e)
            return EXIT_STUCK
        finally:
            host.close()
