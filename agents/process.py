"""The robot process: one :class:`~fdi.agents.robot.RobotCore` behind a Zenoh client session.

Every step it publishes a :class:`~fdi.protocol.messages.Pose` (if it has
followers) and every ``[deploy] batch`` steps a batch of
:class:`~fdi.protocol.messages.Steps` for the diagnoser and the recorder. It
subscribes only to its in-neighbours' poses (using their truth under sensed
coupling, their state under communicated) and to its command key, waits for the deployment's
start signal, then steps the core on one of two clocks. Both feed the core from
the same causal :class:`~fdi.agents.inbox.Inbox`: at step ``k`` a neighbour's newest
message of step ``<= k - 1`` that its link allows, never one from the robot's
own future.

``realtime``
    step ``k`` is due at wall time ``t0 + k Te / speed``. A robot that is behind
    its schedule (descheduled, stopped, starved) never skips a step, because its
    plant is simulated here and a skipped step would change its physics and lose
    messages: it runs the steps it owes back to back, each with the inputs that
    were causal for it, and measures how late each one started (``lag_ms``) and
    how stale its inputs were (``age``, ``stale``, ``age_ms``). A tick that starts
    more than one period late counts as a late tick (:class:`~fdi.protocol.stats.TickStats`).

    A step waits for an in-neighbour's message of step ``k - 1`` while that
    neighbour is still talking: up to :data:`~fdi.agents.timing.INPUT_WAIT` after the step began or
    after the neighbour's last message, whichever is later. A pause of a process
    shorter than that is treated as an artifact of the host, not as a network
    event: this machine's hypervisor stops the processes for 0.1-0.4 s every few
    seconds, mostly all together but not always (measured: wake-ups up to 70 ms
    apart), and the fleet then catches up with fresh inputs and computes exactly
    what the simulator computes. A neighbour that stays quiet longer has stopped:
    it costs one wait, then it is held (sample and hold) until it speaks again,
    and the staleness is counted in every residual.
``lockstep``
    step ``k`` runs once every in-neighbour's message of step ``k - 1`` has
    arrived; impairments are applied in whole steps exactly as in ``fdi sim``.

**Batches, and when they go early.** Quiet steps travel to the diagnoser and the
recorder in batches of ``[deploy] batch``. A step whose measurement is far off
its prediction (:func:`~fdi.protocol.messages.urgent_step`) goes at once, with the batch so far,
and so do the steps a :class:`~fdi.protocol.messages.Flush` asks for: the
diagnoser, which judges every robot's step ``k`` together, asks the whole fleet
for its steps up to ``k`` as soon as one robot's step ``k`` is urgent. An isolation
then leaves the diagnoser milliseconds after its step, not a batch later.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import zenoh

from fdi.agents.clock import WallClock
from fdi.agents.commands import commanded_fault, fleet_offsets
from fdi.agents.inbox import Held, Inbox, step_timing
from fdi.agents.params import robot_params
from fdi.agents.resume import recorded_so_far
from fdi.agents.robot import NeighbourMsg, RobotCore, StepOutput
from fdi.agents.sim import edge_inbox
from fdi.agents.timing import StepTiming, input_wait
from fdi.base.scenario import Scenario
from fdi.base.service import install_stop_handlers
from fdi.errors import EXIT_CRASHED, EXIT_OK, EXIT_STUCK, ProtocolError, ScenarioError
from fdi.plants.ros2.plant import ros2_plant
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.meaning import FRESH_S, RunBounds, ahead_of_clock
from fdi.protocol.messages import (
    Command,
    Flush,
    Pose,
    Progress,
    Report,
    Start,
    Step,
    Steps,
    robot_report,
    urgent_step,
)
from fdi.protocol.receive import receive
from fdi.protocol.stats import LatencyStats, TickStats
from fdi.protocol.transport import client_config, open_session

log = logging.getLogger("fdi.agent")

#: How long a lockstep step waits for a neighbour before the run is declared stuck.
LOCKSTEP_TIMEOUT_S = 20.0


@dataclass(slots=True)
class InEdge:
    """One in-edge: the inbox and what was measured on it."""

    inbox: Inbox
    latency: LatencyStats = field(default_factory=LatencyStats)
    received: int = 0
    last_arrival: float = 0.0
    quiet: bool = False  # a step gave up waiting for it; no more waits until it speaks again

    def arrive(self, msg: NeighbourMsg, arrived: float, send_time: float) -> str | None:
        """Take a neighbour's message that came at ``arrived`` (lock held); why it is refused, or None."""
        if msg.k <= self.inbox.newest_k:  # one link is in order: this one was replayed or forged
            return f"step {msg.k} again (newest {self.inbox.newest_k})"
        self.received += 1
        self.last_arrival = arrived
        self.quiet = False
        extra = self.inbox.offer(msg, send_time)
        if extra is not None:
            self.latency.add(arrived - send_time, extra)
        return None


class Agent:
    """The shell around one robot core: subscriptions, clock, publications."""

    def __init__(
        self, scenario: Scenario, robot: str, session: zenoh.Session, fleet: str, clock: str, speed: float
    ) -> None:
        if robot not in scenario.ids:
            raise ScenarioError(f"unknown robot {robot!r}; the fleet is {', '.join(scenario.ids)}")
        self.scenario = scenario
        self.robot = robot
        self.fleet = fleet
        self.clock = clock
        self.speed = speed
        self.session = session
        #: This process's wall clock: the fleet's, unless a ``clock_skew`` puts it off (``fdi.agents.clock``).
        self.wall = WallClock(f for f in scenario.faults if f.robot == robot)
        params = next(p for p in robot_params(scenario) if p.id == robot)
        self.plant = ros2_plant(scenario, robot, clock, speed)
        self.core = RobotCore(params, scenario.seed, self.plant, keep=scenario.recovery)
        self.rejects = RejectCounter(logger=log)
        self.bounds = RunBounds(scenario.te, scenario.steps, FRESH_S)  # what a neighbour's message can be
        self.cond = threading.Condition()
        self.stop = threading.Event()
        self.started = threading.Event()
        self.t0 = 0.0
        self.commands: deque[Command] = deque()
        self.sent = {"pose": 0, "steps": 0}
        self.residuals = 0
        self._batch: list[Step] = []
        self._batch_size = scenario.deploy.batch
        #: Guards ``_batch``, ``_flush_upto`` and the counts a flush changes (the main thread and a Flush's).
        self._batch_lock = threading.Lock()
        #: The newest step a :class:`Flush` asked for; steps up to it go at once.
        self._flush_upto = -1
        self.ticks = TickStats(scenario.te / speed)
        self.edges: dict[str, InEdge] = {}
        self._sensed = params.coupling == "sensed"
        cong = zenoh.CongestionControl.BLOCK
        # Poses only from a robot that has followers: nobody else would read them.
        followed = any(robot in scenario.in_neighbours(r) for r in scenario.ids)
        self._pose_pub = (
            session.declare_publisher(keys.pose(fleet, robot), congestion_control=cong) if followed else None
        )
        self._steps_pub = session.declare_publisher(keys.steps(fleet, robot), congestion_control=cong)
        self._report_pub = session.declare_publisher(keys.report(fleet, robot), congestion_control=cong)
        self._subs = []
        self._follow(params.neighbours)
        self._subs.append(session.declare_subscriber(keys.command(fleet, robot), self._on_command))
        self._subs.append(session.declare_subscriber(keys.start(fleet), self._on_start))
        self._subs.append(session.declare_subscriber(keys.flush(fleet), self._on_flush))
        # Declared last: once deploy sees this token, every subscription above exists.
        self._token = session.liveliness().declare_token(keys.liveliness(fleet, robot))

    def _follow(self, robots: tuple[str, ...]) -> None:
        """Subscribe to the poses of the robots it does not hear yet (its in-neighbours; a route's new ones)."""
        for nb in robots:
            if nb not in self.edges:  # the edge first: its first message may come before declare returns
                self.edges[nb] = InEdge(edge_inbox(self.scenario, nb, self.robot, self.scenario.seed))
                self._subs.append(self.session.declare_subscriber(keys.pose(self.fleet, nb), self._on_neighbour))

    @property
    def followed(self) -> list[InEdge]:
        """The edges of the robots it follows now (a lost robot's followers are re-routed: ``fdi.agents.commands``)."""
        return [self.edges[nb] for nb in self.core.inputs]

    # ------------------------------------------------------------ callbacks (Zenoh threads)

    def _on_neighbour(self, sample: zenoh.Sample) -> None:
        arrived = self.wall()
        # Subscribed to in-neighbours' keys only, and receive() checks the robot matches its key.
        key = str(sample.key_expr)
        env = receive(key, sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is None or not isinstance(pose := env.msg, Pose):
            return
        if self.clock == "realtime" and self.started.is_set():
            why = ahead_of_clock(pose.k, arrived, self.t0, self.speed, self.scenario.te)
            if why is not None:
                self.rejects.reject(key, ProtocolError(why))
                return
        # What a follower uses of its neighbour: the sensed body (Truth) or the published estimate (State).
        msg = pose.truth() if self._sensed else pose.state()
        edge = self.edges[msg.robot]
        with self.cond:
            if (why := edge.arrive(msg, arrived, env.send_time)) is not None:
                self.rejects.reject(key, ProtocolError(why))
                return
            self.cond.notify_all()

    def _on_command(self, sample: zenoh.Sample) -> None:
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects)
        if env is None or not isinstance(msg := env.msg, Command):
            return
        with self.cond:
            self.commands.append(msg)
            self.cond.notify_all()
        if msg.action == "stop":
            self.stop.set()

    def _on_flush(self, sample: zenoh.Sample) -> None:
        """The diagnoser wants every robot's steps up to ``k`` now: send what this robot has of them."""
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is None or not isinstance(msg := env.msg, Flush):
            return
        with self._batch_lock:
            self._flush_upto = max(self._flush_upto, msg.k)
            if self._batch:  # a step still to come goes as soon as it is computed (_publish)
                self._send_batch()

    def _on_start(self, sample: zenoh.Sample) -> None:
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is None or not isinstance(msg := env.msg, Start) or self.started.is_set():
            return
        self.t0 = msg.t0
        if self.plant is not None:
            self.plant.start(msg.t0)
        self.started.set()

    # ------------------------------------------------------------ main thread

    def _refuse(self, why: str) -> None:
        """A command this robot will not carry out: counted on its command key, with the payloads it rejected."""
        self.rejects.refuse(keys.command(self.fleet, self.robot), why)

    def _apply_commands(self, k: int, commands: list[Command]) -> None:
        for cmd in commands:
            if cmd.action == "inject":
                f = commanded_fault(cmd, self.robot, k, self.scenario, self._refuse)
                if f is None:
                    continue
                if f.is_link:
                    self.edges[f.source].inbox.faults.add(f)
                elif f.is_clock and self.clock != "realtime":
                    self._refuse("fault: clock_skew needs the realtime clock")
                    continue
                elif f.is_clock:
                    self.wall.add(f)
                else:
                    self.core.inject(f)
                # Tell the diagnoser: a fault injected at run time is ground truth too.
                self._report_pub.put(encode(Report(self.robot, {"injected": f.as_dict()}), k, self.wall()))
            elif cmd.action in ("accommodate", "restore", "route"):  # the diagnoser's recovery (fdi.diagnoser.recovery)
                try:
                    self.core.recover(cmd, k * self.scenario.te, fleet_offsets(self.scenario))
                except ValueError as e:
                    self._refuse(f"{cmd.action}: {e}")
                    continue
                self._follow(self.core.inputs)
                log.warning("%s %s at t = %.2f s", cmd.action, cmd.fault, k * self.scenario.te)
            elif cmd.action == "clear":
                log.info("clearing faults at t = %.2f s", k * self.scenario.te)
                self.core.clear_faults()
                for edge in self.edges.values():
                    edge.inbox.faults.clear()
                self.wall.clear()

    def _publish(self, out: StepOutput) -> None:
        step = Step.of(out.truth, out.state, out.residual)
        if self._pose_pub is not None:
            self._pose_pub.put(encode(step.pose(), step.k, self.wall()))
            self.sent["pose"] += 1
        urgent = urgent_step(step)
        with self._batch_lock:
            self._batch.append(step)
            if len(self._batch) >= self._batch_size or urgent or step.k <= self._flush_upto:
                self._send_batch()

    def _flush(self) -> None:
        """Send the steps not sent yet as one batch."""
        with self._batch_lock:
            if self._batch:
                self._send_batch()

    def _send_batch(self) -> None:
        """The steps not sent yet, as one batch (``_batch_lock`` held)."""
        batch = Steps(self.robot, tuple(self._batch))
        self._steps_pub.put(encode(batch, batch.steps[0].k, self.wall()))
        self.sent["steps"] += 1
        self.residuals += len(batch.steps)
        self._batch.clear()

    def _inputs(self, k: int) -> list[Held] | None:
        """Neighbour messages for step ``k`` (lockstep waits for them); None if the run must stop."""
        with self.cond:
            if self.clock == "lockstep":
                deadline = time.monotonic() + LOCKSTEP_TIMEOUT_S
                while not self.stop.is_set():
                    if all(e.inbox.newest_k >= k - 1 for e in self.followed):
                        break
                    left = deadline - time.monotonic()
                    if left <= 0:
                        late = [nb for nb in self.core.inputs if self.edges[nb].inbox.newest_k < k - 1]
                        raise TimeoutError(
                            f"lockstep step {k}: nothing from {', '.join(late)} for {LOCKSTEP_TIMEOUT_S:g} s"
                        )
                    self.cond.wait(min(left, 0.5))
                if self.stop.is_set():
                    return None
            else:
                self._await_talking(k)
            return [h for e in self.followed if (h := e.inbox.at(k)) is not None]

    def _await_talking(self, k: int) -> None:
        """Realtime: wait for each in-neighbour's step ``k - 1`` while it is still talking (lock held)."""
        began = self.wall()
        for e in self.followed:
            while e.inbox.newest_k < k - 1 and not e.quiet and not self.stop.is_set():
                left, began = input_wait(self.wall(), began, e.last_arrival)
                if left is None:
                    e.quiet = True
                    break
                self.cond.wait(left)

    def _wait_tick(self, k: int) -> float | None:
        """Sleep until step ``k`` is due (realtime); return how late it starts (s), None on stop."""
        target = self.t0 + k * self.scenario.te / self.speed
        delay = target - self.wall()
        if delay > 0.0 and self.stop.wait(delay):
            return None
        return max(0.0, self.wall() - target)

    def _timing(self, k: int, held: list[Held], lag: float) -> StepTiming:
        """The step's timing: on the step clock in lockstep, on the wall clock in realtime."""
        on_steps = step_timing(k, held, self.scenario.te)
        if self.clock == "lockstep":
            return on_steps
        now = self.wall()
        # A message stamped after it arrived was stamped by a clock ahead of this one (fdi.agents.clock): age 0.
        age_ms = max((max(0.0, now - h.sent) * 1e3 for h in held), default=0.0)
        return StepTiming(on_steps.age, on_steps.stale, age_ms, lag * 1e3)

    def run(self, t0: float | None = None) -> int:
        """Wait for the start signal, step to the end, report; return the exit code.

        With ``t0`` (a restarted realtime robot) it joins the running clock at once,
        at the step the wall clock has reached, from its last published state if the
        recorder has it (:meth:`_resume`), else from its initial state.
        """
        progress = self.session.declare_publisher(keys.progress(self.fleet))
        te = self.scenario.te
        k0 = 0
        if t0 is not None:
            self.t0 = t0
            if self.plant is not None:
                self.plant.start(t0)
            last = self._last_published()
            k0 = max(0, math.ceil((self.wall() - t0) * self.speed / te))
            if last is not None:
                self.core.resume(last.truth(), last.state(), k0)
                log.warning("%s: restarted, resuming from its step %d at step %d (t = %.2f s)",
                            self.robot, last.k, k0, k0 * te)  # fmt: skip
            else:
                log.warning("%s: restarted from its initial state at step %d (t = %.2f s)", self.robot, k0, k0 * te)
        else:
            while not self.started.wait(0.2):
                if self.stop.is_set():
                    return 0
        log.info("%s: start (clock %s, speed %g)", self.robot, self.clock, self.speed)
        every = max(1, round(0.5 / te))
        crashed = ended = False
        for k in range(k0, self.scenario.steps):
            if self.stop.is_set():
                break
            lag = 0.0
            if self.clock == "realtime":
                self.wall.at(k * te)
                waited = self._wait_tick(k)
                if waited is None:
                    break
                lag = waited
            with self.cond:
                commands = list(self.commands)
                self.commands.clear()
            self._apply_commands(k, commands)
            held = self._inputs(k)
            if held is None:
                break
            if self.core.is_silenced(k):
                if any(f.kind == "crash" for f in self.core.faults if f.start <= k * te):
                    crashed = True
                    log.warning("%s: simulated crash at t = %.2f s", self.robot, k * te)
                    break
                continue
            timing = self._timing(k, held, lag)
            self.ticks.add(lag, timing.stale)
            out = self.core.step(k, {h.msg.robot: h.msg for h in held}, timing)
            if out is not None:
                self._publish(out)
            if k % every == 0:
                progress.put(encode(Progress(self.robot, k * te, k, 0, self.ticks.late), k, self.wall()))
        else:
            ended = True  # ran to the last step (stopped, or its inputs gone, it did not)
        self._report(crashed, ended)
        # Stay connected (and silent) until deploy says stop, so nothing in flight is cut off.
        self.stop.wait(60.0)
        return EXIT_CRASHED if crashed else EXIT_OK

    def _last_published(self) -> Step | None:
        """Ask the recorder for this robot's newest recorded step, and take over its counts (``recorded_so_far``)."""
        last, steps, residuals = recorded_so_far(self.session, self.fleet, self.robot, self.scenario, self.rejects)
        self.sent["steps"] += steps
        self.residuals += residuals
        if self._pose_pub is not None:  # one pose per step, as the batches hold
            self.sent["pose"] += residuals
        return last

    def _report(self, crashed: bool, ended: bool) -> None:
        self._flush()
        with self.cond:
            edges = {
                f"{nb}->{self.robot}": e.latency.summary() | {"received": e.received, "lost": e.inbox.lost}
                for nb, e in self.edges.items()
            }
        timing = self.ticks.summary()
        report = robot_report(
            self.robot,
            sent=self.sent,
            residuals=self.residuals,
            edges=edges,
            timing=timing,
            rejected=self.rejects.counts(),
            crashed=crashed,
            ended=ended,
            robot=self.robot,
            clock=self.clock,
            **(
                {"plant": dict(self.plant.counts) | {"nonfinite": self.core.nonfinite}}
                if self.plant is not None
                else {}
            ),
        )
        self._report_pub.put(encode(report, 0, self.wall()))
        log.info("%s: done, sent %s, timing %s", self.robot, self.sent, timing)

    def close(self) -> None:
        self._token.undeclare()
        for sub in self._subs:
            sub.undeclare()
        if self.plant is not None:
            self.plant.close()


def main(
    scenario: Scenario, robot: str, endpoint: str, fleet: str, clock: str, speed: float, t0: float | None = None
) -> int:
    """Entry point of ``fdi agent``."""
    with open_session(client_config(endpoint)) as session:
        agent = Agent(scenario, robot, session, fleet, clock, speed)
        install_stop_handlers(agent.stop)
        log.info("%s ready (pid %d), in-neighbours %s", robot, os.getpid(), list(agent.edges) or "none")
        try:
            return agent.run(t0)
        except TimeoutError as e:
            log.error("%s", e)
            return EXIT_STUCK
        finally:
            agent.close()
