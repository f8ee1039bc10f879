"""Many robots of one run stepped together: :class:`~fdi.agents.robot.RobotCore` written over arrays of robots.

A robot host (``fdi.agents.host``) holds K robots of a fleet in one process; this is
their maths. Every robot keeps what its own core would have: its generator
(``default_rng([seed, index])``, drawn ``NOISE_BLOCK`` steps at a time), its filter,
its faults (injected at run time too) and its residuals, so a robot stepped here
follows its scalar core's trajectory to rounding (``tests/test_hosts.py`` checks 1e-9).
The arithmetic is ``fdi.agents.batch``'s, over robots instead of runs: sensor,
EKF (predict, closed-form 2 x 2 update in Joseph form), reference (the path, or the
consensus of the in-neighbours' messages the shell hands over), controller,
residuals, plant.

What only some robots do runs for those robots alone, in the scalar core's order:
sensor faults (a noise burst draws from the robot's generator, a stuck sensor
remembers its value, a dropout skips the correction), actuator faults, relative
sensing noise (drawn per in-neighbour), and crash and hang (a silenced robot does
not step, draws nothing, and publishes nothing).

The diagnoser's recovery acts here as on a robot's own core (:meth:`HostCore.recover`):
an accommodated robot runs its control filter (``fdi.agents.accommodation``, a scalar
filter beside the host's arrays, for that robot alone), and a routed one follows other
robots, so the host's in-edges change (:attr:`HostCore.edges` is rebuilt).

Inputs come per *edge*: every in-edge ``j -> i`` of the host's robots, in robot
order then in-neighbour order (:attr:`HostCore.edges`), holds the neighbour's state
and input as the follower uses them (its truth and applied input under sensed
coupling, its estimate and command under communicated), or nothing yet
(:class:`EdgeInputs`; :meth:`EdgeInputs.of` builds them from the messages an inbox holds).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from fdi.agents.accommodation import HISTORY_S, Accommodation, Accommodator, Kept
from fdi.agents.batch import Array, control, ekf_correct, ekf_predict, plant, wrap
from fdi.agents.commands import route_of
from fdi.agents.consensus import motion, wmsr
from fdi.agents.ekf import UnicycleEkf
from fdi.agents.faults import SensorFaultState, apply_actuator_faults, apply_sensor_faults, silenced
from fdi.agents.params import RobotParams
from fdi.agents.robot import NOISE_BLOCK, NeighbourMsg, StepOutput, robot_seed
from fdi.agents.timing import StepTiming
from fdi.base.fault import Fault
from fdi.plants.unicycle import commanded, delivered
from fdi.protocol.messages import Command, Residual, State, Step, Truth

__all__ = ["Edge", "EdgeInputs", "HostCore", "HostStep"]


@dataclass(frozen=True, slots=True)
class Edge:
    """An in-edge ``src -> dst`` of a host's robot: ``dst`` is the robot's place in the host."""

    src: str
    dst: int
    src_offset: tuple[float, float]


@dataclass(slots=True)
class EdgeInputs:
    """What every in-edge of the host's robots holds at one step: ``x`` (E, 4), ``u`` (E, 2), ``have`` (E,)."""

    x: Array
    u: Array
    have: Array

    @classmethod
    def empty(cls, edges: int) -> EdgeInputs:
        return cls(np.zeros((edges, 4)), np.zeros((edges, 2)), np.zeros(edges, dtype=bool))

    @classmethod
    def of(cls, msgs: Sequence[NeighbourMsg | None]) -> EdgeInputs:
        """From the message each edge's inbox holds (None: nothing yet)."""
        out = cls.empty(len(msgs))
        for e, m in enumerate(msgs):
            if m is not None:
                out.set(e, m)
        return out

    def set(self, e: int | NDArray[np.intp], m: NeighbourMsg) -> None:
        """Edge ``e`` (or each of edges ``e``) holds ``m`` (a Truth: sensed coupling; a State: communicated)."""
        self.x[e] = m.x if isinstance(m, Truth) else m.x_hat
        self.u[e] = m.u
        self.have[e] = True


@dataclass(frozen=True, slots=True)
class HostTiming:
    """Each robot's timing of one host step (host order): :class:`StepTiming` over arrays, but the lag (the host's)."""

    age: Array  # (K,) int
    stale: Array  # (K,) int
    age_ms: Array  # (K,) float

    def of(self, i: int, lag_ms: float) -> StepTiming:
        return StepTiming(int(self.age[i]), int(self.stale[i]), float(self.age_ms[i]), lag_ms)


@dataclass(frozen=True, slots=True)
class HostStep:
    """What the host's robots computed at step ``k``, one row per robot (host order).

    ``stepped[i]`` is False for a robot a crash or hang silenced: its rows are not
    meaningful and nothing of it is published.
    """

    k: int
    t: float
    stepped: Array  # (K,) bool
    x: Array  # (K, 4) the true state the step started from
    u_applied: Array  # (K, 2) the input the plant received
    x_hat: Array  # (K, 4) the estimate after the correction
    u: Array  # (K, 2) the commanded input
    ref: Array  # (K, 4) the reference residual
    innov: Array  # (K, 2) the innovation (NaN without a measurement)
    nis: Array  # (K,)
    measured: Array  # (K,) bool
    truth_err: Array  # (K, 4) estimate minus truth (evaluation only)

    def output(self, i: int, robot: str, timing: StepTiming) -> StepOutput:
        """Robot ``i``'s step as its scalar core returns it (the messages of one robot)."""
        t, k = self.t, self.k
        ua, u = self.u_applied[i], self.u[i]
        truth = Truth(robot, k, t, _vec4(self.x[i]), (float(ua[0]), float(ua[1])))
        state = State(robot, k, t, _vec4(self.x_hat[i]), (float(u[0]), float(u[1])))
        residual = Residual(
            robot, k, t, _vec4(self.ref[i]), (float(self.innov[i, 0]), float(self.innov[i, 1])), float(self.nis[i]),
            bool(self.measured[i]), _vec4(self.truth_err[i]), timing.age, timing.stale, timing.age_ms, timing.lag_ms,
            state.u,
        )  # fmt: skip
        return StepOutput(truth, state, residual)

    def columns(self, rows: Array, timing: HostTiming, lag_ms: float) -> tuple[Array, Array]:
        """The ``rows`` robots' step as a host batch's columns (:class:`~fdi.protocol.messages.HostSteps`):
        ints ``(robot, k, age, stale, measured)`` and the floats of :data:`~fdi.protocol.messages.HOST_FLOATS`."""
        n = len(rows)
        ints = np.column_stack((rows, np.full(n, self.k), timing.age[rows], timing.stale[rows], self.measured[rows]))
        floats = np.column_stack((
            np.full(n, self.t), self.x[rows], self.u_applied[rows], self.x_hat[rows], self.u[rows], self.ref[rows],
            self.innov[rows], self.nis[rows], self.truth_err[rows], timing.age_ms[rows], np.full(n, lag_ms),
        ))  # fmt: skip
        return ints.astype(np.int64), floats

    def rows(self, only: Sequence[int] | None = None) -> HostRows:
        """The step's arrays as Python lists, converted once for all robots or ``only`` those (to build their
        :class:`Step`: a host that publishes one pose of 500 robots converts one row, not 500)."""
        at = slice(None) if only is None else list(only)
        index = None if only is None else {i: j for j, i in enumerate(only)}
        x, u_applied, x_hat, u, ref, innov, nis, measured, truth_err = (a[at].tolist() for a in (
            self.x, self.u_applied, self.x_hat, self.u, self.ref, self.innov, self.nis, self.measured, self.truth_err,
        ))  # fmt: skip
        return HostRows(self.k, self.t, x, u_applied, x_hat, u, ref, innov, nis, measured, truth_err, index)


@dataclass(frozen=True, slots=True)
class HostRows:
    """:class:`HostStep` as lists: :meth:`step` is :meth:`HostStep.output` as one :class:`Step`, at a fraction
    of the cost (one ``tolist`` per array, not a ``float`` per element)."""

    k: int
    t: float
    x: list[list[float]]
    u_applied: list[list[float]]
    x_hat: list[list[float]]
    u: list[list[float]]
    ref: list[list[float]]
    innov: list[list[float]]
    nis: list[float]
    measured: list[bool]
    truth_err: list[list[float]]
    #: Robot ``i``'s row in the lists (None: row ``i``, every robot converted).
    index: dict[int, int] | None = None

    def step(self, i: int, robot: str, timing: StepTiming) -> Step:
        i = i if self.index is None else self.index[i]
        return Step(
            robot, self.k, self.t, tuple(self.x[i]), tuple(self.u_applied[i]), tuple(self.x_hat[i]),  # type: ignore[arg-type]
            tuple(self.u[i]), tuple(self.ref[i]), tuple(self.innov[i]), self.nis[i], self.measured[i],  # type: ignore[arg-type]
            tuple(self.truth_err[i]), timing.age, timing.stale, timing.age_ms, timing.lag_ms,  # type: ignore[arg-type]
        )  # fmt: skip


def _vec4(a: Array) -> tuple[float, float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]), float(a[3]))


class _KeptRing:
    """The host's robots' last :data:`~fdi.agents.accommodation.HISTORY_S` of steps, as each core keeps them
    (:class:`~fdi.agents.accommodation.Kept`): one slot per step, over arrays."""

    def __init__(self, n: int, steps: int) -> None:
        self.k = np.full((steps, n), -1)
        self.z = np.full((steps, n, 2), math.nan)
        self.u = np.zeros((steps, n, 2))
        self.x = np.zeros((steps, n, 4))
        self.P = np.zeros((steps, n, 4, 4))

    def add(self, k: int, stepped: Array, z: Array, u: Array, x: Array, P: Array) -> None:
        """Step ``k`` of the robots that ``stepped`` (``z``: NaN without a measurement)."""
        slot = k % len(self.k)
        self.k[slot] = np.where(stepped, k, -1)
        self.z[slot], self.u[slot], self.x[slot], self.P[slot] = z, u, x, P

    def of(self, i: int) -> list[Kept]:
        """Robot ``i``'s kept steps, oldest first."""
        slots = sorted(np.flatnonzero(self.k[:, i] >= 0).tolist(), key=lambda s: self.k[s, i])
        z = [None if math.isnan(self.z[s, i, 0]) else self.z[s, i].copy() for s in slots]
        return [
            Kept(int(self.k[s, i]), zs, self.u[s, i].copy(), self.x[s, i].copy(), self.P[s, i].copy())
            for s, zs in zip(slots, z, strict=True)
        ]


class HostCore:
    """The deterministic state machine of a host's robots.

    Parameters
    ----------
    params : the host's robots (each its :class:`RobotParams`), in fleet order.
    seed : the scenario's seed; robot ``p.index`` draws from ``default_rng([seed, index])``.
    keep : keep each robot's recent past, which accommodating a stuck sensor replays (a fleet that may recover).
    """

    def __init__(self, params: Sequence[RobotParams], seed: int, keep: bool = False) -> None:
        if not params:
            raise ValueError("a host needs at least one robot")
        self.params = list(params)
        self.ids = tuple(p.id for p in params)
        n = len(params)
        first = params[0]
        for p in params:  # one scenario: every robot shares the tuning, gains, path and noise
            if (p.te, p.tuning, p.gains, p.path, p.coupling) != (first.te, first.tuning, first.gains, first.path,
                                                                  first.coupling):  # fmt: skip
                raise ValueError(f"{p.id}: a host's robots come from one scenario (its tuning, gains and path)")
        self._p = first
        self._gens = [np.random.default_rng(robot_seed(seed, p.index)) for p in params]
        self._block = np.empty((n, NOISE_BLOCK, 6))
        self._used = np.full(n, NOISE_BLOCK)  # every robot draws its first block at its first step
        self._x = np.array([p.x0 for p in params], dtype=float)
        self._xh = self._x.copy()
        self._P = np.tile(np.eye(4) * first.tuning.p0, (n, 1, 1))
        self._Q = np.eye(4) * first.tuning.q
        self._u_prev = np.zeros((n, 2))  # the controllers' last inputs
        self._u_sent = np.zeros((n, 2))  # what went to the actuators for them (another while compensating)
        self._acc: dict[int, Accommodator] = {}
        self._kept = _KeptRing(n, round(HISTORY_S / first.te)) if keep else None
        self._started = np.zeros(n, dtype=bool)  # a filter's first step only corrects
        self._offset = np.array([p.offset for p in params], dtype=float)
        self._memory = [SensorFaultState(stuck={}) for _ in params]
        self._faulty = [i for i, p in enumerate(params) if p.faults]  # robots with faults, in host order
        #: What each robot follows (its in-neighbours until a route) and their formation offsets.
        self.inputs = [p.neighbours for p in params]
        self._nb_offsets = [dict(zip(p.neighbours, p.neighbour_offsets, strict=True)) for p in params]
        self._wire()

    def _wire(self) -> None:
        """The in-edges of what each robot follows: :attr:`edges`, robot order then input order."""
        self.edges = tuple(
            Edge(nb, i, (float(self._nb_offsets[i][nb][0]), float(self._nb_offsets[i][nb][1])))
            for i in range(len(self.params))
            for nb in self.inputs[i]
        )
        self._edge_dst = np.array([e.dst for e in self.edges], dtype=int)
        self._edge_off = np.array([e.src_offset for e in self.edges], dtype=float).reshape(-1, 2)
        self._edge_slot = np.array([j for inputs in self.inputs for j in range(len(inputs))], dtype=int)
        self._most_inputs = max(len(inputs) for inputs in self.inputs)  # W-MSR lays a robot's inputs side by side
        self._leaders = np.array([not inputs for inputs in self.inputs])
        self._relative = [
            i for i, p in enumerate(self.params) if self.inputs[i] and p.relative_std > 0.0 and p.coupling == "sensed"
        ]

    # ------------------------------------------------------------------ faults

    @property
    def faults(self) -> list[tuple[Fault, ...]]:
        return [p.faults for p in self.params]

    @property
    def faulty(self) -> tuple[int, ...]:
        """The robots with a fault (injected too), in host order."""
        return tuple(self._faulty)

    def inject(self, i: int, fault: Fault) -> None:
        """Add a fault to robot ``i`` at run time."""
        self.params[i] = replace(self.params[i], faults=(*self.params[i].faults, fault))
        self._faulty = sorted({*self._faulty, i})

    def clear_faults(self, i: int) -> None:
        """Remove every fault of robot ``i`` from now on."""
        self.params[i] = replace(self.params[i], faults=())
        self._faulty = [j for j in self._faulty if j != i]

    def resume(self, i: int, truth: Truth, state: State, k: int) -> None:
        """Robot ``i`` goes on at step ``k`` from a step it published before its host restarted.

        As :meth:`fdi.agents.robot.RobotCore.resume`: the body and the estimate coast
        from ``truth.k`` with the inputs they last had (no process noise), the filter
        restarts from that estimate with its initial covariance.
        """
        p = self.params[i]
        x, x_hat = np.array(truth.x, dtype=float), np.array(state.x_hat, dtype=float)
        u_applied, u = np.array(truth.u, dtype=float), np.array(state.u, dtype=float)
        for _ in range(truth.k, k):
            x = plant(x[None], u_applied[None], p.te, p.limits)[0]
            x_hat = plant(x_hat[None], u[None], p.te, p.limits)[0]
        self._x[i], self._xh[i], self._u_prev[i], self._u_sent[i] = x, x_hat, u, u
        self._P[i] = np.eye(4) * p.tuning.p0
        self._started[i] = False
        self._acc.pop(i, None)

    # ------------------------------------------------------------------ recovery

    def recover(self, i: int, cmd: Command, t: float, offsets: Mapping[str, Sequence[float]]) -> None:
        """Robot ``i`` carries out the diagnoser's ``accommodate``, ``restore`` or ``route`` from the next step (as
        :meth:`fdi.agents.robot.RobotCore.recover`); ValueError if it is not one the robot can do."""
        if cmd.action == "accommodate":
            action = Accommodation.of(cmd.fault)
            p = self.params[i]
            diagnostic = UnicycleEkf.resumed(self._xh[i], self._P[i], p.tuning, p.te, bool(self._started[i]))
            self._acc[i] = Accommodator(action, diagnostic, t, self._kept.of(i) if self._kept is not None else ())
        elif cmd.action == "restore":
            self._acc.pop(i, None)
        elif cmd.action == "route":
            inputs = route_of(cmd, self.ids[i], offsets)
            self._nb_offsets[i].update({nb: (float(offsets[nb][0]), float(offsets[nb][1])) for nb in inputs})
            self.inputs[i] = inputs
            self._wire()

    def is_silenced(self, i: int, k: int) -> bool:
        p = self.params[i]
        return silenced(k * p.te, p.faults)

    # ------------------------------------------------------------------ the step

    def step(self, k: int, inputs: EdgeInputs) -> HostStep:
        """Step every robot not silenced at ``k``, with what each in-edge holds (:attr:`edges` order)."""
        p0 = self._p
        te = p0.te
        t = k * te
        n = len(self.params)
        stepped = np.ones(n, dtype=bool)
        for i in self._faulty:
            stepped[i] = not silenced(t, self.params[i].faults)
        rows = np.flatnonzero(stepped)
        noise = self._noise(rows)
        x_true = self._x.copy()
        z = x_true[:, :2] + p0.measurement_std * noise[:, :2]
        measured = stepped.copy()
        for i in self._faulty:
            if stepped[i]:
                faulty = apply_sensor_faults(z[i], t, self.params[i].faults, self._memory[i], self._gens[i])
                if faulty is None:
                    measured[i] = False
                else:
                    z[i] = faulty
        # The filter: predict (but at a robot's first step), then correct where there is a measurement.
        xh, P = self._xh.copy(), self._P.copy()
        predict = rows[self._started[rows]]
        if len(predict):
            xh[predict], P[predict] = ekf_predict(xh[predict], P[predict], self._u_sent[predict], te, self._Q)
        self._started[rows] = True
        innov = np.full((n, 2), math.nan)
        nis = np.full(n, math.nan)
        correct = np.flatnonzero(measured)
        if len(correct):
            xh[correct], P[correct], innov[correct], nis[correct] = ekf_correct(
                xh[correct], P[correct], z[correct], p0.tuning.r
            )
        if self._kept is not None:
            self._kept.add(k, stepped, np.where(measured[:, None], z, math.nan), self._u_sent, xh, P)
        xc = self._steered(t, xh, z, measured, stepped)
        ref_p, ref_v, ref_a = self._reference(t, xc, inputs, stepped)
        g = p0.gains
        u = commanded(control(xc, ref_p, ref_v, ref_a, g.kp, g.kd, g.v_min), xc[:, 3], p0.limits, te)
        sent = u.copy()
        for i, acc in self._acc.items():
            sent[i] = acc.action.command(u[i], p0.limits)
        applied = sent.copy()
        for i in self._faulty:
            if stepped[i]:
                applied[i] = delivered(apply_actuator_faults(sent[i], t, self.params[i].faults), p0.limits)
        nominal = np.array(p0.path.nominal_state(t, np.zeros(2)))
        nominal_all = np.tile(nominal, (n, 1))
        nominal_all[:, :2] += self._offset
        ref = xc - nominal_all
        ref[:, 2] = wrap(ref[:, 2])
        err = xc - x_true
        err[:, 2] = wrap(err[:, 2])
        out = HostStep(k, t, stepped, x_true, applied, xc, u, ref, innov, nis, measured, err)
        # What moves: only the robots that stepped.
        moved = plant(x_true, applied, te, p0.limits) + p0.process_std * noise[:, 2:]
        self._x[rows] = moved[rows]
        self._xh[rows], self._P[rows], self._u_prev[rows], self._u_sent[rows] = xh[rows], P[rows], u[rows], sent[rows]
        return out

    def _steered(self, t: float, xh: Array, z: Array, measured: Array, stepped: Array) -> Array:
        """The estimates the robots steer by: the diagnostic filters' (``xh``), but an accommodated robot's
        control filter's, stepped on its raw measurement (``fdi.agents.accommodation``)."""
        if not self._acc:
            return xh
        xc = xh.copy()
        for i, acc in self._acc.items():
            if stepped[i]:
                xc[i] = acc.step(z[i] if measured[i] else None, self._u_prev[i], t, 0.0).x_post
        return xc

    def _noise(self, rows: Array) -> Array:
        """Six N(0, 1) draws per stepping robot from its own generator (its core's blocks); zeros elsewhere."""
        out = np.zeros((len(self.params), 6))
        for i in rows[self._used[rows] >= NOISE_BLOCK]:
            self._block[i] = self._gens[i].standard_normal((NOISE_BLOCK, 6))
            self._used[i] = 0
        out[rows] = self._block[rows, self._used[rows]]
        self._used[rows] += 1
        return out

    def _reference(self, t: float, xh: Array, inputs: EdgeInputs, stepped: Array) -> tuple[Array, Array, Array]:
        """Each robot's reference: the path for a leader, else its in-neighbours' consensus (``fdi.agents.consensus``).

        Relative sensing noise is drawn for the robots that step (a silenced robot draws nothing).
        """
        n = len(self.params)
        p, pdot, pddot = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2))
        count = np.zeros(n)
        mean = self._p.consensus.rule != "wmsr"
        if self.edges:
            idx = np.flatnonzero(inputs.have)
            if len(idx):
                x, u = inputs.x[idx], inputs.u[idx]
                dst = self._edge_dst[idx]
                for i in (i for i in self._relative if stepped[i]):  # per in-neighbour, in the core's order
                    for j in np.flatnonzero(dst == i):
                        x[j, :2] += self._gens[i].normal(0.0, self.params[i].relative_std, 2)
                np.add.at(count, dst, 1.0)
                if mean:
                    th, v, omega, a = x[:, 2], x[:, 3], u[:, 0], u[:, 1]
                    c, s = np.cos(th), np.sin(th)
                    np.add.at(p, dst, x[:, :2] - self._edge_off[idx] + self._offset[dst])
                    np.add.at(pdot, dst, np.stack([v * c, v * s], axis=1))
                    np.add.at(pddot, dst, np.stack([a * c - v * omega * s, a * s + v * omega * c], axis=1))
                else:
                    p, pdot, pddot = self._wmsr(xh, x, u, idx)
        heard = count > 0
        if mean:
            p[heard] /= count[heard, None]
            pdot[heard] /= count[heard, None]
            pddot[heard] /= count[heard, None]
        # A follower that has heard nobody yet (step 0) holds its course, without correction.
        alone = ~heard & ~self._leaders
        if alone.any():
            th, v = xh[alone, 2], xh[alone, 3]
            p[alone] = xh[alone, :2]
            pdot[alone] = v[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
            pddot[alone] = 0.0
        if self._leaders.any():
            ref = self._p.path.at(t)
            p[self._leaders] = ref.p + self._offset[self._leaders]
            pdot[self._leaders] = ref.pdot
            pddot[self._leaders] = ref.pddot
        return p, pdot, pddot

    def _wmsr(self, xh: Array, x: Array, u: Array, idx: Array) -> tuple[Array, Array, Array]:
        """W-MSR's reference of every robot (``fdi.agents.consensus.wmsr``) from what its heard edges ``idx`` hold
        (``x``, ``u``): each robot's in-neighbours side by side, NaN where not heard, against its own motion."""
        n, dst = len(self.params), self._edge_dst[idx]
        values = np.full((n, self._most_inputs, 6), math.nan)
        mine = motion(x, u)
        mine[:, :2] += self._offset[dst] - self._edge_off[idx]
        values[dst, self._edge_slot[idx]] = mine
        m = wmsr(values, motion(xh, self._u_prev), self._p.consensus.f)
        return m[:, :2].copy(), m[:, 2:4].copy(), m[:, 4:].copy()
