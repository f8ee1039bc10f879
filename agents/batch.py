"""The fleet simulated for many runs at once: :class:`~fdi.agents.robot.RobotCore` written over arrays.

Run ``i`` of a :class:`Batch` is the scenario with seed ``seeds[i]``, and every
robot of it draws its noise from the same generator, in the same blocks, as the
scalar core (``default_rng([seed, index])``, ``NOISE_BLOCK`` steps at a time). So
a run of the batch follows the scalar simulator's trajectory to rounding
(``tests/test_experiments.py`` checks 1e-9). Each step, for each robot in fleet
order, every run is advanced at once: sensor, EKF (predict, closed-form 2x2
update in Joseph form), reference (path or consensus over the in-neighbours'
step ``k - 1``), controller, residuals and plant.

It models what the paper scenario needs; :func:`check_supported` names what it
does not (link impairments, relative sensing noise, faults other than sensor
offsets and drifts and actuator loss or bias). A run may also carry faults of its own (``run_faults``):
identification's calibration (``fdi.diagnoser.identify``) probes each robot and fault direction in
one batch of paired runs so. ``fdi mc`` (``fdi.experiments.mc``) judges batches, and calibration
(``fdi.diagnoser.calibration``) learns its bands from them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from fdi.agents.consensus import motion, wmsr
from fdi.agents.params import RobotParams, robot_params
from fdi.agents.robot import NOISE_BLOCK, robot_seed
from fdi.base.fault import ACTUATOR_TARGETS, SENSOR_TARGETS, Fault
from fdi.base.plants import Limits
from fdi.base.scenario import Scenario
from fdi.errors import ScenarioError
from fdi.plants.unicycle import commanded, delivered, speed_within

__all__ = [
    "BATCHED_FAULTS",
    "Array",
    "Batch",
    "check_supported",
    "control",
    "ekf_correct",
    "ekf_predict",
    "plant",
    "supported",
    "wrap",
]

Array = np.ndarray

#: Fault kinds the batch models (as ``fdi.agents.faults`` does): sensor offsets and drifts, actuator loss and bias.
BATCHED_FAULTS = ("offset", "drift", "actuator_loss", "actuator_bias")


def supported(scenario: Scenario) -> bool:
    """Whether :class:`Batch` models ``scenario``."""
    try:
        check_supported(scenario)
    except ScenarioError:
        return False
    return True


def check_supported(scenario: Scenario) -> None:
    """Raise ScenarioError naming what the batch simulator does not model."""
    if scenario.recovery:
        raise ScenarioError("fdi mc: recovery ([recovery] enabled) is not batched: no diagnoser steps with the batch "
                            "yet; use fdi sim --recover or fdi up --recover")  # fmt: skip
    if scenario.links:
        raise ScenarioError("fdi mc: link impairments ([[links]]) are not batched; use fdi sim or fdi sweep")
    if scenario.noise.relative > 0.0:
        raise ScenarioError("fdi mc: [noise] relative > 0 is not batched; use fdi sim")
    for f in scenario.faults:
        if f.kind not in BATCHED_FAULTS:
            raise ScenarioError(
                f"fdi mc: fault {f.kind} on {f.robot}.{f.target} is not batched"
                f" (only {', '.join(BATCHED_FAULTS)}); use fdi sim"
            )


@dataclass(slots=True)
class _Robot:
    """The state of one robot over every run of the batch."""

    p: RobotParams
    gens: list[np.random.Generator]
    x: Array  # (N, 4) true state
    xh: Array  # (N, 4) estimate
    P: Array  # (N, 4, 4)
    u: Array  # (N, 2) last command (the EKF's predict input)
    block: Array  # (N, NOISE_BLOCK, 6)
    used: int
    #: What the step published: true state (before the plant moved), applied input, estimate, command.
    out: tuple[Array, Array, Array, Array] | None = None


class Batch:
    """Every run of the batch, stepped together; ``trajectories=True`` keeps each step's true state.

    ``run_faults``: (run, fault) pairs, a fault that acts in that run only, beside the scenario's.
    """

    def __init__(
        self,
        scenario: Scenario,
        seeds: list[int],
        trajectories: bool = False,
        run_faults: tuple[tuple[int, Fault], ...] = (),
    ) -> None:
        check_supported(replace(scenario, faults=scenario.faults + tuple(f for _, f in run_faults)))
        self.scenario = scenario
        self.seeds = seeds
        self.n = len(seeds)
        self.params = robot_params(scenario)
        self.index = {p.id: i for i, p in enumerate(self.params)}
        self.robots = [self._robot(p) for p in self.params]
        #: Per robot, its runs' own sensor and actuator faults as columns (:class:`_OwnFaults`).
        self._own = [_OwnFaults.of([(i, f) for i, f in run_faults if f.robot == p.id]) for p in self.params]
        self._Q = [np.eye(4) * p.tuning.q for p in self.params]
        self.k = 0
        self.trajectories: list[Array] | None = [] if trajectories else None

    def _robot(self, p: RobotParams) -> _Robot:
        n = self.n
        x0 = np.tile(np.array(p.x0, dtype=float), (n, 1))
        gens = [np.random.default_rng(robot_seed(s, p.index)) for s in self.seeds]
        P0 = np.tile(np.eye(4) * p.tuning.p0, (n, 1, 1))
        return _Robot(p, gens, x0.copy(), x0.copy(), P0, np.zeros((n, 2)), np.empty((n, 0, 6)), 0)

    def _noise(self, r: _Robot) -> Array:
        if r.used >= r.block.shape[1]:
            r.block = np.stack([g.standard_normal((NOISE_BLOCK, 6)) for g in r.gens])
            r.used = 0
        row = r.block[:, r.used]
        r.used += 1
        return row

    def step(self) -> dict[str, tuple[Array, Array, Array]]:
        """Advance every run one step; return per robot ``(ref (N, 4), innov (N, 2), nis (N,))``."""
        k, sc = self.k, self.scenario
        te = sc.te
        t = k * te
        previous = [r.out for r in self.robots] if k else None  # every robot's step k - 1
        out = {}
        for r in self.robots:
            out[r.p.id] = self._step_robot(r, k, t, previous)
        if self.trajectories is not None:
            self.trajectories.append(np.stack([r.out[0] for r in self.robots if r.out is not None], axis=1))
        self.k += 1
        return out

    def _step_robot(self, r: _Robot, k: int, t: float, previous: list[Any] | None) -> tuple[Array, Array, Array]:
        p = r.p
        te = p.te
        noise = self._noise(r)
        z = r.x[:, :2] + p.measurement_std * noise[:, :2]
        for f in p.faults:
            if f.is_sensor and f.active(t):
                z[:, SENSOR_TARGETS[f.target]] += f.magnitude * ((t - f.start) if f.kind == "drift" else 1.0)
        own = self._own[p.index]
        if own is not None:
            own.sense(z, t)
        # EKF: predict with the last command (not at the very first step), then the position update.
        if k > 0:
            r.xh, r.P = ekf_predict(r.xh, r.P, r.u, te, self._Q[r.p.index])
        r.xh, r.P, y, nis = ekf_correct(r.xh, r.P, z, p.tuning.r)
        ref_p, ref_v, ref_a = self._reference(r, t, previous)
        g = p.gains
        u = commanded(control(r.xh, ref_p, ref_v, ref_a, g.kp, g.kd, g.v_min), r.xh[:, 3], p.limits, te)
        nominal = np.array(p.path.nominal_state(t, np.array(p.offset, dtype=float)))
        ref = r.xh - nominal
        ref[:, 2] = wrap(ref[:, 2])
        applied = _actuate(u, t, p.faults) if own is None else own.actuate(_actuate(u, t, p.faults), t)
        applied = delivered(applied, p.limits) if applied is not u else u
        r.out = (r.x, applied, r.xh, u)
        r.x = plant(r.x, applied, te, p.limits) + p.process_std * noise[:, 2:]
        r.u = u
        return ref, y, nis

    def _reference(self, r: _Robot, t: float, previous: list[Any] | None) -> tuple[Array, Array, Array]:
        p = r.p
        n = self.n
        if not p.neighbours:
            ref = p.path.at(t)
            return (np.tile(ref.p + np.array(p.offset), (n, 1)), np.tile(ref.pdot, (n, 1)), np.tile(ref.pddot, (n, 1)))
        if previous is None:  # nothing heard yet (step 0): hold course
            th, v = r.xh[:, 2], r.xh[:, 3]
            return r.xh[:, :2].copy(), v[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1), np.zeros((n, 2))
        own = np.array(p.offset, dtype=float)
        if p.consensus.rule == "wmsr":
            seen = [previous[self.index[nb]] for nb in p.neighbours]
            values = np.stack([motion(*((x_t, u_t) if p.coupling == "sensed" else (x_h, u_c)))
                               for x_t, u_t, x_h, u_c in seen], axis=1)  # fmt: skip
            values[..., :2] += own - np.array(p.neighbour_offsets, dtype=float)
            w = wmsr(values, motion(r.xh, r.u), p.consensus.f)
            return w[:, :2], w[:, 2:4], w[:, 4:]
        pos, vel, acc = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2))
        for nb, off in zip(p.neighbours, p.neighbour_offsets, strict=True):
            x_t, u_t, x_h, u_c = previous[self.index[nb]]
            x, u = (x_t, u_t) if p.coupling == "sensed" else (x_h, u_c)
            th, v = x[:, 2], x[:, 3]
            omega, a = u[:, 0], u[:, 1]
            c, s = np.cos(th), np.sin(th)
            pos += x[:, :2] - np.array(off, dtype=float) + own
            vel += np.stack([v * c, v * s], axis=1)
            acc += np.stack([a * c - v * omega * s, a * s + v * omega * c], axis=1)
        m = float(len(p.neighbours))
        return pos / m, vel / m, acc / m


@dataclass(frozen=True, slots=True)
class _OwnFaults:
    """One robot's faults that act in one run each, as columns: the run, the channel, the size, the interval."""

    run: Array
    channel: Array
    size: Array
    start: Array
    end: Array
    sensor: Array  # True: on the measurement; False: on the input
    ramp: Array  # a drift (sensor) or a loss (actuator)

    @classmethod
    def of(cls, faults: list[tuple[int, Fault]]) -> _OwnFaults | None:
        if any(f.kind == "intermittent" for _, f in faults):
            raise ScenarioError("a run's own fault cannot be intermittent")
        if not faults:
            return None
        targets = {**SENSOR_TARGETS, **ACTUATOR_TARGETS}
        col = [(i, targets[f.target], f.magnitude, f.start, f.end, f.is_sensor, f.kind in ("drift", "actuator_loss"))
               for i, f in faults]  # fmt: skip
        return cls(*(np.array(c) for c in zip(*col, strict=True)))

    def sense(self, z: Array, t: float) -> None:
        """Add the active sensor faults to the measurements ``z`` (N, 2) of their runs."""
        on = self.sensor & (self.start <= t) & (t < self.end)
        if on.any():
            rows, c, m, s = self.run[on], self.channel[on], self.size[on], self.start[on]
            z[rows, c] += m * np.where(self.ramp[on], t - s, 1.0)

    def actuate(self, u: Array, t: float) -> Array:
        """The inputs ``u`` (N, 2) after the active actuator faults of their runs (a copy if any acts)."""
        on = ~self.sensor & (self.start <= t) & (t < self.end)
        if not on.any():
            return u
        out = u.copy()
        rows, c, m = self.run[on], self.channel[on], self.size[on]
        out[rows, c] = np.where(self.ramp[on], out[rows, c] * (1.0 - m), out[rows, c] + m)
        return out


def _actuate(u: Array, t: float, faults: tuple[Fault, ...]) -> Array:
    """The input the plants receive: ``fdi.agents.faults.apply_actuator_faults`` over the batch."""
    active = [f for f in faults if f.is_actuator and f.active(t)]
    if not active:
        return u
    out = u.copy()
    for f in active:
        c = ACTUATOR_TARGETS[f.target]
        if f.kind == "actuator_loss":
            out[:, c] *= 1.0 - f.magnitude
        else:
            out[:, c] += f.magnitude
    return out


def ekf_predict(xh: Array, P: Array, u: Array, te: float, Q: Array) -> tuple[Array, Array]:
    """The EKF's prediction of every row: the estimate through the unicycle, ``F P F^T + Q`` (``fdi.agents.ekf``)."""
    th, v = xh[:, 2], xh[:, 3]
    s, c = np.sin(th), np.cos(th)
    # F P F^T + Q with F = I + E, E nonzero only at (0, 2), (0, 3), (1, 2), (1, 3): rows, then columns.
    e02, e03, e12, e13 = -te * v * s, te * c, te * v * c, te * s
    P = P.copy()
    P[:, 0, :] += e02[:, None] * P[:, 2, :] + e03[:, None] * P[:, 3, :]
    P[:, 1, :] += e12[:, None] * P[:, 2, :] + e13[:, None] * P[:, 3, :]
    P[:, :, 0] += e02[:, None] * P[:, :, 2] + e03[:, None] * P[:, :, 3]
    P[:, :, 1] += e12[:, None] * P[:, :, 2] + e13[:, None] * P[:, :, 3]
    P += Q
    return euler(xh, u, te), P


def ekf_correct(xh: Array, P: Array, z: Array, R: float) -> tuple[Array, Array, Array, Array]:
    """The EKF's correction of every row with its position ``z`` (``R I2`` noise); ``(xh, P, innovation, NIS)``.

    Notes
    -----
    The 2 x 2 innovation covariance inverted in closed form, and the covariance in
    Joseph form, as ``fdi.agents.ekf`` does for one robot.
    """
    n = len(xh)
    S00, S01, S10, S11 = P[:, 0, 0] + R, P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] + R
    det = S00 * S11 - S01 * S10
    SI = np.empty((n, 2, 2))
    SI[:, 0, 0], SI[:, 0, 1], SI[:, 1, 0], SI[:, 1, 1] = S11 / det, -S01 / det, -S10 / det, S00 / det
    K = P[:, :, 0, None] * SI[:, None, 0, :] + P[:, :, 1, None] * SI[:, None, 1, :]  # P C^T S^-1, (N, 4, 2)
    y = z - xh[:, :2]
    xh = xh + K[:, :, 0] * y[:, 0, None] + K[:, :, 1] * y[:, 1, None]
    # Joseph form with C = [I 0]: A = I - K C, A P = P - K P[:2], (A P) A^T = A P - (A P)[:, :2] K^T, + K R K^T.
    AP = P - (K[:, :, 0, None] * P[:, None, 0, :] + K[:, :, 1, None] * P[:, None, 1, :])
    APA = AP - (AP[:, :, 0, None] * K[:, None, :, 0] + AP[:, :, 1, None] * K[:, None, :, 1])
    P = APA + R * (K[:, :, 0, None] * K[:, None, :, 0] + K[:, :, 1, None] * K[:, None, :, 1])
    nis = y[:, 0] * (SI[:, 0, 0] * y[:, 0] + SI[:, 0, 1] * y[:, 1]) + y[:, 1] * (
        SI[:, 1, 0] * y[:, 0] + SI[:, 1, 1] * y[:, 1]
    )
    return xh, P, y, nis


def euler(x: Array, u: Array, te: float) -> Array:
    """One Euler step of every row's unicycle (``fdi.plants.unicycle.f``): the filter's model."""
    th, v = x[:, 2], x[:, 3]
    return np.stack([x[:, 0] + te * v * np.cos(th), x[:, 1] + te * v * np.sin(th), th + te * u[:, 0], v + te * u[:, 1]],
                    axis=1)  # fmt: skip


def plant(x: Array, u: Array, te: float, limits: Limits) -> Array:
    """Every row's body a step on: :func:`euler`, its speed within ``limits`` (``fdi.plants.unicycle.speed_within``)."""
    return speed_within(euler(x, u, te), limits)


def wrap(a: Array) -> Array:
    """Every angle wrapped to ``(-pi, pi]``."""
    w = np.remainder(a + math.pi, 2.0 * math.pi) - math.pi
    return np.where(w == -math.pi, math.pi, w)


def control(xh: Array, p: Array, pdot: Array, pddot: Array, kp: float, kd: float, v_min: float) -> Array:
    """Every row's feedback-linearising input ``[omega, a]`` towards its reference (``fdi.agents.controller``)."""
    th, v = xh[:, 2], xh[:, 3]
    c, s = np.cos(th), np.sin(th)
    ax = pddot[:, 0] + kd * (pdot[:, 0] - v * c) + kp * (p[:, 0] - xh[:, 0])
    ay = pddot[:, 1] + kd * (pdot[:, 1] - v * s) + kp * (p[:, 1] - xh[:, 1])
    v_safe = np.where(np.abs(v) >= v_min, v, np.copysign(v_min, np.where(v == 0.0, 1.0, v)))
    return np.stack([(c * ay - s * ax) / v_safe, c * ax + s * ay], axis=1)
