"""One robot's whole step: sense, estimate, decide, act, and report residuals.

:class:`RobotCore` is the single place where a robot's maths runs. The in-process
reference simulator (``fdi.agents.sim``) and the Zenoh agent process (``fdi.agents.process``)
both feed it neighbour messages and carry away what it returns, so the two cannot
drift apart. It holds no clock and does no I/O: time is the step index ``k``.

Its body is simulated here (plant and sensor noise from the robot's own generator),
unless it is given an :class:`ExternalPlant`: a robot fdi does not simulate (a ROS 2
robot, ``fdi.plants.ros2.plant``), which hands over its newest measurement each step and
takes the command. The estimate, the control and the residuals are the same.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from fdi.agents.accommodation import HISTORY_S, Accommodation, Accommodator, Kept
from fdi.agents.commands import route_of
from fdi.agents.consensus import NeighbourView, consensus_reference, motion
from fdi.agents.controller import control
from fdi.agents.ekf import UnicycleEkf
from fdi.agents.faults import SensorFaultState, apply_actuator_faults, apply_sensor_faults, silenced
from fdi.agents.params import RobotParams
from fdi.agents.residuals import residual, vec4
from fdi.agents.timing import NO_TIMING, StepTiming
from fdi.base.fault import Fault
from fdi.base.path import Array, Reference
from fdi.plants import unicycle
from fdi.protocol.messages import Command, Residual, State, Truth

__all__ = ["MEASUREMENT_MAX_AGE", "NOISE_BLOCK", "ExternalPlant", "NeighbourMsg", "RobotCore", "StepOutput"]

#: Steps of sensor and plant noise drawn at once from a robot's generator.
NOISE_BLOCK = 1000
#: The oldest measurement (s before its step's time) a robot's filter takes, brought to its own time
#: (``UnicycleEkf.update_past``); an older one is a stale measurement, counted in the step's ``stale``.
MEASUREMENT_MAX_AGE = 0.5


@dataclass(frozen=True, slots=True)
class StepOutput:
    """The three messages a robot publishes for one step."""

    truth: Truth
    state: State
    residual: Residual


NeighbourMsg = Truth | State


class ExternalPlant(Protocol):
    """A body the robot measures and commands but does not simulate."""

    def measure(self, t: float) -> tuple[Array, float] | None:
        """The position measurement ``[x, y]`` for the step at simulation time ``t``, and how long before that time
        it was taken (s, >= 0, from its stamp); None if none came for it."""

    def truth(self) -> Array | None:
        """The body's true state ``[x, y, theta, v]`` where it is known (a simulator's ground truth), else None."""

    def command(self, x_hat: Array, u: Array, te: float) -> None:
        """Drive the body with ``u = [omega, a]`` over the next ``te`` seconds, from the estimate ``x_hat``."""


def robot_seed(seed: int, index: int) -> list[int]:
    """Seed material of robot ``index``'s generator, identical in every shell."""
    return [seed, index]


class RobotCore:
    """The deterministic state machine of one robot.

    Parameters
    ----------
    params : the robot's fixed description.
    seed : scenario seed; the robot draws from ``default_rng([seed, index])``.
    plant : a body it does not simulate; None: its plant and sensor are simulated here.
    keep : keep the last :data:`~fdi.agents.accommodation.HISTORY_S` of its steps, which accommodating a
        stuck sensor replays (a fleet that may recover).
    """

    def __init__(self, params: RobotParams, seed: int, plant: ExternalPlant | None = None, keep: bool = False) -> None:
        self.params = params
        self._plant = plant
        self._noise: Array = np.zeros(6)
        self._rng = np.random.default_rng(robot_seed(seed, params.index))
        self._x = np.array(params.x0, dtype=float)
        self._u_prev = np.zeros(2)  # the controller's last input
        self._u_sent = self._u_prev  # what it sent the actuators for it (another while it compensates a fault)
        self._ekf = UnicycleEkf(self._x, params.tuning, params.te)
        self._accommodating: Accommodator | None = None
        #: Measurements refused as non-finite (a body fdi does not simulate may send one): each is a step without
        #: a measurement, so a sensor that sends nothing else is a ``dropout`` of this robot.
        self.nonfinite = 0
        #: The past a stuck sensor's accommodation replays (``keep``: the fleet may be told to recover).
        self._kept: deque[Kept] | None = deque(maxlen=round(HISTORY_S / params.te)) if keep else None
        self._sensor_memory = SensorFaultState(stuck={})
        self._block: Array = np.empty((0, 6))
        self._block_used = 0
        self._offset = np.array(params.offset, dtype=float)
        self._nb_offsets = {
            nb: np.array(o, dtype=float) for nb, o in zip(params.neighbours, params.neighbour_offsets, strict=True)
        }
        #: The robots it follows: its in-neighbours, until the diagnoser re-routes it (none: the path).
        self.inputs: tuple[str, ...] = params.neighbours

    @property
    def faults(self) -> tuple[Fault, ...]:
        return self.params.faults

    def consumes(self, out: StepOutput) -> NeighbourMsg:
        """The message of a neighbour's step this robot uses: Truth (sensed) or State."""
        return out.truth if self.params.coupling == "sensed" else out.state

    def inject(self, fault: Fault) -> None:
        """Add a fault at run time (the command key of a deployment)."""
        self.params = replace(self.params, faults=(*self.params.faults, fault))

    def resume(self, truth: Truth, state: State, k: int) -> None:
        """Go on at step ``k`` from a step this robot published before its process restarted.

        The body has coasted since ``truth.k`` with the input it last applied (no
        process noise: nobody simulated it meanwhile), and so has the estimate with
        the last command; the filter restarts from that estimate with its initial
        covariance. Faults and the noise generator start afresh.
        """
        p = self.params
        x, x_hat = np.array(truth.x, dtype=float), np.array(state.x_hat, dtype=float)
        u_applied, u = np.array(truth.u, dtype=float), np.array(state.u, dtype=float)
        for j in range(truth.k, k):
            x = unicycle.speed_within(unicycle.f(j * p.te, x, u_applied, p.te), p.limits)
            x_hat = unicycle.speed_within(unicycle.f(j * p.te, x_hat, u, p.te), p.limits)
        self._x = x
        self._u_prev = self._u_sent = u
        self._ekf = UnicycleEkf(x_hat, p.tuning, p.te)
        self._accommodating = None

    def accommodate(self, action: Accommodation, t: float) -> None:
        """From the next step, accommodate an identified fault (``fdi.agents.accommodation``); one at a time."""
        self._accommodating = Accommodator(action, self._ekf, t, self._kept or ())

    def restore(self) -> None:
        """Stop accommodating: the diagnostic filter steers again."""
        self._accommodating = None

    def route(self, inputs: Sequence[str], offsets: Mapping[str, Sequence[float]]) -> None:
        """From the next step, follow ``inputs`` (their formation ``offsets``) instead of the robots it follows now;
        none: the path, as a leader does (``fdi.diagnoser.recovery``: a lost robot's followers are re-routed)."""
        self._nb_offsets.update({nb: np.array(offsets[nb], dtype=float) for nb in inputs})
        self.inputs = tuple(inputs)

    def recover(self, cmd: Command, t: float, offsets: Mapping[str, Sequence[float]] | None = None) -> None:
        """Carry out the diagnoser's ``accommodate``, ``restore`` or ``route`` (at ``t``, the last step's time;
        ``offsets``: every robot's formation offset, for a route); ValueError if it is not one this robot can do."""
        if cmd.action == "accommodate":
            self.accommodate(Accommodation.of(cmd.fault), t)
        elif cmd.action == "restore":
            self.restore()
        elif cmd.action == "route":
            inputs = route_of(cmd, self.params.id, offsets or {})
            self.route(inputs, offsets or {})

    @property
    def accommodating(self) -> Accommodation | None:
        return self._accommodating.action if self._accommodating is not None else None

    def clear_faults(self) -> None:
        """Remove every fault from now on."""
        self.params = replace(self.params, faults=())

    def is_silenced(self, k: int) -> bool:
        """Whether a crash or hang keeps this robot from stepping at ``k``."""
        return silenced(k * self.params.te, self.params.faults)

    def step(self, k: int, inputs: Mapping[str, NeighbourMsg], timing: StepTiming = NO_TIMING) -> StepOutput | None:
        """Run step ``k`` with the latest message held from each in-neighbour.

        ``timing`` (measured by the shell) only travels into the Residual; it
        never changes the maths. Returns None while a process fault silences the
        robot (nothing moves).
        """
        p = self.params
        t = k * p.te
        if silenced(t, p.faults):
            return None
        x_true, z, age = self._sense(t)
        if z is not None and not (math.isfinite(z[0]) and math.isfinite(z[1])):
            z, self.nonfinite = None, self.nonfinite + 1  # never into the filter: a step without a measurement
        if age > MEASUREMENT_MAX_AGE:  # too old to tell anything of now: a timing condition, never NIS evidence
            z, timing = None, replace(timing, stale=max(timing.stale, math.ceil(age / p.te)))
        z_faulty = (
            apply_sensor_faults(z, t, p.faults, self._sensor_memory, self._rng) if p.faults and z is not None else z
        )
        est = self._ekf.step(z_faulty, self._u_sent, age)  # the diagnostic filter: the residuals' innovations
        if self._kept is not None:
            self._kept.append(Kept(k, z_faulty, self._u_sent, est.x_post, est.P_post))
        acc = self._accommodating
        x_hat = est.x_post if acc is None else acc.step(z_faulty, self._u_prev, t, age).x_post
        if x_true is None:  # a body nobody simulates and that tells no truth: its truth is its estimate
            x_true = x_hat
        ref = self._reference(t, x_hat, inputs)
        u = unicycle.commanded(control(x_hat, ref, p.gains), x_hat[3], p.limits, p.te)
        u_sent = u if acc is None else acc.action.command(u, p.limits)
        u_applied = unicycle.delivered(apply_actuator_faults(u_sent, t, p.faults), p.limits) if p.faults else u_sent
        nominal = p.path.nominal_state(t, self._offset)
        command = (float(u[0]), float(u[1]))
        out = StepOutput(
            truth=Truth(p.id, k, t, vec4(x_true), (float(u_applied[0]), float(u_applied[1]))),
            state=State(p.id, k, t, vec4(x_hat), command),
            residual=residual(p.id, k, t, est, nominal, x_true, timing, x_hat, command),
        )
        self._act(t, u_applied, x_hat)
        self._u_prev, self._u_sent = u, u_sent
        return out

    def _sense(self, t: float) -> tuple[Array | None, Array | None, float]:
        """The body's true state (None: unknown), its position measurement (None: none this step) and how long before
        ``t`` that was taken (0 for a simulated body)."""
        if self._plant is not None:
            measured = self._plant.measure(t)
            if measured is None:
                return self._plant.truth(), None, 0.0
            return self._plant.truth(), measured[0], measured[1]
        self._noise = self._standard_normals()
        return self._x, unicycle.h(self._x) + self.params.measurement_std * self._noise[:2], 0.0

    def _act(self, t: float, u_applied: Array, x_hat: Array) -> None:
        """Apply the input: command the external body, or move the simulated one a step (with its disturbance)."""
        p = self.params
        if self._plant is not None:
            self._plant.command(x_hat, u_applied, p.te)
            return
        self._x = (
            unicycle.speed_within(unicycle.f(t, self._x, u_applied, p.te), p.limits) + p.process_std * self._noise[2:]
        )

    def _standard_normals(self) -> Array:
        """Six N(0, 1) draws for one step (2 sensor, 4 plant), drawn in blocks for speed."""
        if self._block_used >= len(self._block):
            self._block = self._rng.standard_normal((NOISE_BLOCK, 6))
            self._block_used = 0
        row: Array = self._block[self._block_used]
        self._block_used += 1
        return row

    def _reference(self, t: float, x_hat: Array, inputs: Mapping[str, NeighbourMsg]) -> Reference:
        p = self.params
        if not self.inputs:
            ref = p.path.at(t)
            return Reference(ref.p + self._offset, ref.pdot, ref.pddot)
        views = []
        for nb in self.inputs:
            msg = inputs.get(nb)
            if msg is None:
                continue
            x_nb = np.array(msg.x if isinstance(msg, Truth) else msg.x_hat, dtype=float)
            if p.coupling == "sensed" and p.relative_std > 0.0:
                x_nb[:2] += self._rng.normal(0.0, p.relative_std, 2)
            views.append(NeighbourView(x=x_nb, u=np.array(msg.u, dtype=float), offset=self._nb_offsets[nb]))
        if not views:
            # Nothing heard yet (step 0): hold course, no correction.
            v = x_hat[3]
            heading = np.array([np.cos(x_hat[2]), np.sin(x_hat[2])])
            return Reference(x_hat[:2].copy(), v * heading, np.zeros(2))
        if p.consensus.rule == "mean":
            return consensus_reference(views, self._offset)
        own = motion(x_hat, self._u_prev)
        return consensus_reference(views, self._offset, p.consensus, own)
