"""``fdi mc``: the fleet simulated for many runs at once, vectorised with numpy over the runs.

The batch is :class:`~fdi.agents.robot.RobotCore` written over arrays: run ``i``
of the batch is the scenario with seed ``seeds[i]``, and every robot of it draws
its noise from the same generator, in the same blocks, as the scalar core
(``default_rng([seed, index])``, ``NOISE_BLOCK`` steps at a time). So a run of the
batch follows the scalar simulator's trajectory to rounding
(``tests/test_experiments.py`` checks 1e-9). Each step, for each robot in fleet
order, every run is advanced at once: sensor, EKF (predict, closed-form 2x2
update in Joseph form), reference (path or consensus over the in-neighbours'
step ``k - 1``), controller, residuals and plant.

The scenario's detector (``cusum``, ``persistence`` or ``paper``) runs over the
batch online, on the same bands as the scalar diagnoser, and counts channel
alarm onsets after the warm-up, as the diagnoser's ``alarm`` events. Nothing
per step is kept, so a batch of thousands of runs fits in memory.

Limits (refused with a message, use ``fdi sim`` for them): link impairments,
relative sensing noise, and faults other than sensor offsets. Isolation is the
first episode's verdict: the signature of the channels that fired within
``decision_window`` of the first alarm, matched against the table.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from fdi.agents.params import RobotParams, robot_params
from fdi.agents.robot import NOISE_BLOCK, robot_seed
from fdi.base.scenario import DiagnoserSettings, Scenario
from fdi.diagnoser import chi2
from fdi.diagnoser.channels import CHANNELS, INNOVATION, NIS, REFERENCE
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.summary import AFTERMATH_S
from fdi.diagnoser.thresholds import Band, Thresholds
from fdi.errors import ScenarioError

__all__ = ["Batch", "BatchResult", "calibrate_batch", "check_supported", "run_batch", "run_variants", "scalar_speed"]

Array = np.ndarray


def check_supported(scenario: Scenario) -> None:
    """Raise ScenarioError naming what the batch simulator does not model."""
    if scenario.links:
        raise ScenarioError("fdi mc: link impairments ([[links]]) are not batched; use fdi sim or fdi sweep")
    if scenario.noise.relative > 0.0:
        raise ScenarioError("fdi mc: [noise] relative > 0 is not batched; use fdi sim")
    for f in scenario.faults:
        if f.kind != "offset" or f.target not in ("x", "y"):
            raise ScenarioError(
                f"fdi mc: fault {f.kind} on {f.robot}.{f.target} is not batched (only sensor offsets on x or y)"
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
    """Every run of the batch, stepped together; ``trajectories=True`` keeps each step's true state."""

    def __init__(self, scenario: Scenario, seeds: list[int], trajectories: bool = False) -> None:
        check_supported(scenario)
        self.scenario = scenario
        self.seeds = seeds
        self.n = len(seeds)
        self.params = robot_params(scenario)
        self.index = {p.id: i for i, p in enumerate(self.params)}
        self.robots = [self._robot(p) for p in self.params]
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
            if f.start <= t < f.end:
                z[:, 0 if f.target == "x" else 1] += f.magnitude
        # EKF: predict with the last command (not at the very first step), then the position update.
        if k > 0:
            th, v = r.xh[:, 2], r.xh[:, 3]
            s, c = np.sin(th), np.cos(th)
            # F P F^T + Q with F = I + E, E nonzero only at (0, 2), (0, 3), (1, 2), (1, 3): rows, then columns.
            e02, e03, e12, e13 = -te * v * s, te * c, te * v * c, te * s
            P = r.P.copy()
            P[:, 0, :] += e02[:, None] * P[:, 2, :] + e03[:, None] * P[:, 3, :]
            P[:, 1, :] += e12[:, None] * P[:, 2, :] + e13[:, None] * P[:, 3, :]
            P[:, :, 0] += e02[:, None] * P[:, :, 2] + e03[:, None] * P[:, :, 3]
            P[:, :, 1] += e12[:, None] * P[:, :, 2] + e13[:, None] * P[:, :, 3]
            P += self._Q[r.p.index]
            r.xh = _f(r.xh, r.u, te)
            r.P = P
        P = r.P
        R = p.tuning.r
        S00, S01, S10, S11 = P[:, 0, 0] + R, P[:, 0, 1], P[:, 1, 0], P[:, 1, 1] + R
        det = S00 * S11 - S01 * S10
        SI = np.empty((self.n, 2, 2))
        SI[:, 0, 0], SI[:, 0, 1], SI[:, 1, 0], SI[:, 1, 1] = S11 / det, -S01 / det, -S10 / det, S00 / det
        K = P[:, :, 0, None] * SI[:, None, 0, :] + P[:, :, 1, None] * SI[:, None, 1, :]  # P C^T S^-1, (N, 4, 2)
        y = z - r.xh[:, :2]
        r.xh = r.xh + K[:, :, 0] * y[:, 0, None] + K[:, :, 1] * y[:, 1, None]
        # Joseph form with C = [I 0]: A = I - K C, A P = P - K P[:2], (A P) A^T = A P - (A P)[:, :2] K^T, + K R K^T.
        AP = P - (K[:, :, 0, None] * P[:, None, 0, :] + K[:, :, 1, None] * P[:, None, 1, :])
        APA = AP - (AP[:, :, 0, None] * K[:, None, :, 0] + AP[:, :, 1, None] * K[:, None, :, 1])
        r.P = APA + R * (K[:, :, 0, None] * K[:, None, :, 0] + K[:, :, 1, None] * K[:, None, :, 1])
        nis = y[:, 0] * (SI[:, 0, 0] * y[:, 0] + SI[:, 0, 1] * y[:, 1]) + y[:, 1] * (
            SI[:, 1, 0] * y[:, 0] + SI[:, 1, 1] * y[:, 1]
        )
        ref_p, ref_v, ref_a = self._reference(r, t, previous)
        u = _control(r.xh, ref_p, ref_v, ref_a, p.gains.kp, p.gains.kd, p.gains.v_min)
        nominal = np.array(p.path.nominal_state(t, np.array(p.offset, dtype=float)))
        ref = r.xh - nominal
        ref[:, 2] = _wrap(ref[:, 2])
        r.out = (r.x, u, r.xh, u)  # no actuator faults in the batch: applied = commanded
        r.x = _f(r.x, u, te) + p.process_std * noise[:, 2:]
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


def _f(x: Array, u: Array, te: float) -> Array:
    th, v = x[:, 2], x[:, 3]
    return np.stack([x[:, 0] + te * v * np.cos(th), x[:, 1] + te * v * np.sin(th), th + te * u[:, 0], v + te * u[:, 1]],
                    axis=1)  # fmt: skip


def _wrap(a: Array) -> Array:
    w = np.remainder(a + math.pi, 2.0 * math.pi) - math.pi
    return np.where(w == -math.pi, math.pi, w)


def _control(xh: Array, p: Array, pdot: Array, pddot: Array, kp: float, kd: float, v_min: float) -> Array:
    th, v = xh[:, 2], xh[:, 3]
    c, s = np.cos(th), np.sin(th)
    ax = pddot[:, 0] + kd * (pdot[:, 0] - v * c) + kp * (p[:, 0] - xh[:, 0])
    ay = pddot[:, 1] + kd * (pdot[:, 1] - v * s) + kp * (p[:, 1] - xh[:, 1])
    v_safe = np.where(np.abs(v) >= v_min, v, np.copysign(v_min, np.where(v == 0.0, 1.0, v)))
    return np.stack([(c * ay - s * ax) / v_safe, c * ax + s * ay], axis=1)


@dataclass(slots=True)
class BatchResult:
    """What ``fdi mc`` reports (``as_dict`` is its ``--json``)."""

    runs: int
    robots: int
    duration_s: float
    warmup_s: float
    false_alarms: int
    isolated: int
    with_faults: bool
    detection_delays: dict[str, list[float]]
    alarm_onsets: int
    wall_s: float
    scalar_robot_steps_per_s: float
    #: The robots a fault reaches (whose detection is expected).
    reached: tuple[str, ...] = ()

    @property
    def robot_hours(self) -> float:
        """Robot-hours judged by the detector (after the warm-up)."""
        return self.runs * self.robots * (self.duration_s - self.warmup_s) / 3600.0

    def as_dict(self) -> dict[str, Any]:
        steps = self.runs * self.robots * round(self.duration_s / 0.01)
        speed = steps / self.wall_s if self.wall_s > 0 else math.inf
        delays = {r: (round(float(np.median(v)), 4) if v else None) for r, v in self.detection_delays.items()}
        return {
            "runs": self.runs,
            "robot_hours": round(self.robot_hours, 3),
            "false_alarms": self.false_alarms,
            "false_alarms_per_robot_hour": round(self.false_alarms / self.robot_hours, 4) if self.robot_hours else None,
            "isolated_fraction": round(self.isolated / self.runs, 4) if self.with_faults and self.runs else None,
            "detection_delay_s_median": delays,
            "missed": {r: self.runs - len(self.detection_delays[r]) for r in self.reached},
            "alarm_onsets": self.alarm_onsets,
            "wall_s": round(self.wall_s, 3),
            "robot_steps_per_s": round(speed),
            "scalar_robot_steps_per_s": round(self.scalar_robot_steps_per_s),
            "speedup": round(speed / self.scalar_robot_steps_per_s, 1) if self.scalar_robot_steps_per_s else None,
        }


class _Detector:
    """The scenario's detector for every robot over the batch, fed step by step (``fdi.diagnoser.detectors``).

    ``cusum``: the CUSUM of each reference channel and the windowed chi-square of the
    NIS (channels ``ref_x, ref_y, ref_theta, ref_v, nis``). ``paper`` and
    ``persistence``: the band rule on the reference and innovation channels
    (``ref_*, innov_x, innov_y``), in alarm after 1 or ``persistence`` samples beyond it.
    Every measurement is present in the batch, so the dropout channel never fires.
    """

    def __init__(self, scenario: Scenario, settings: DiagnoserSettings, thresholds: Thresholds, n: int) -> None:
        s = settings
        self.settings = s
        self.kind = s.detector
        ids = scenario.ids
        self.channels = (*REFERENCE, NIS) if self.kind == "cusum" else (*REFERENCE, *INNOVATION)
        judged = REFERENCE if self.kind == "cusum" else (*REFERENCE, *INNOVATION)
        self.mean = np.array([[thresholds.band(r, c).mean for c in judged] for r in ids])  # (R, C)
        self.std = np.array([[thresholds.band(r, c).std for c in judged] for r in ids])
        self.g = np.zeros((n, len(ids), len(judged)))
        self.runs = np.zeros((n, len(ids), len(judged)), dtype=np.int64)
        self.alarm = np.zeros((n, len(ids), len(self.channels)), dtype=bool)
        self.window = np.zeros((n, len(ids), s.nis_window))
        self.filled = 0
        self.limit = chi2.quantile(1.0 - s.nis_alpha, 2 * s.nis_window)
        self.need = 1 if self.kind == "paper" else s.persistence

    def update(self, ref: Array, innov: Array, nis: Array) -> Array:
        """``ref`` (N, R, 4), ``innov`` (N, R, 2), ``nis`` (N, R); return this step's alarm onsets (N, R, C)."""
        s = self.settings
        if self.kind == "cusum":
            z = np.abs(ref - self.mean) / self.std
            g = np.clip(self.g + z - s.cusum_nu, 0.0, 2.0 * s.cusum_h)
            self.g = g
            ref_alarm = (g >= s.cusum_h) | (self.alarm[:, :, :4] & (g > 0.0))
            self.window[:, :, self.filled % s.nis_window] = nis
            self.filled += 1
            nis_alarm = (self.window.sum(axis=2) > self.limit) & (self.filled >= s.nis_window)
            now = np.concatenate([ref_alarm, nis_alarm[:, :, None]], axis=2)
        else:
            v = np.concatenate([ref, innov], axis=2)
            beyond = np.abs(v - self.mean) > s.sigma * self.std
            self.runs = np.where(beyond, self.runs + 1, 0)
            now = self.runs >= self.need
        onsets = now & ~self.alarm
        self.alarm = now
        return onsets

    def family(self, channel: int) -> int:
        """0 for a reference channel of :attr:`channels`, 1 for an innovation (or NIS) one."""
        return 0 if channel < len(REFERENCE) else 1


def scalar_speed(scenario: Scenario) -> float:
    """Robot-steps per second of the scalar simulator on this scenario (one run, measured now)."""
    from fdi.agents.sim import simulate

    t0 = time.perf_counter()
    simulate(scenario.with_seed(scenario.seed))
    return len(scenario.ids) * scenario.steps / (time.perf_counter() - t0)


def run_batch(
    scenario: Scenario,
    thresholds: Thresholds,
    runs: int,
    first_seed: int = 10_000,
    chunk: int | None = None,
    on_chunk: Any = None,
) -> BatchResult:
    """Simulate and judge ``runs`` runs (seeds ``first_seed`` ...) with the scenario's detector."""
    return run_variants(scenario, thresholds, runs, [scenario.diagnoser], first_seed, chunk, on_chunk)[0]


def run_variants(
    scenario: Scenario,
    thresholds: Thresholds,
    runs: int,
    variants: list[DiagnoserSettings],
    first_seed: int = 10_000,
    chunk: int | None = None,
    on_chunk: Any = None,
) -> list[BatchResult]:
    """Simulate ``runs`` runs once and judge them with every detector setting of ``variants``.

    Every variant sees the same residual streams. Runs go ``chunk`` at a time: the
    default keeps about 2,400 robot-runs in memory at once (800 runs of 3 robots:
    their noise blocks take 115 MB); measured on the paper scenario, 800 runs at a
    time step 1.5 times faster than 200.
    """
    check_supported(scenario)
    chunk = chunk or max(16, 2400 // len(scenario.ids))
    table = SignatureTable.from_adjacency(scenario.ids, scenario.adjacency)
    ids = scenario.ids
    reach = [[bool(table.reference[j][i]) for i in range(len(ids))] for j in range(len(ids))]
    faults = scenario.faults
    warmup = scenario.diagnoser.warmup
    index = {r: j for j, r in enumerate(ids)}
    reached = tuple(r for j, r in enumerate(ids) if any(reach[index[f.robot]][j] for f in faults))
    scalar = scalar_speed(scenario)
    results = [
        BatchResult(runs, len(ids), scenario.duration, warmup, 0, 0, bool(faults), {r: [] for r in ids}, 0, 0.0,
                    scalar, reached)
        for _ in variants
    ]  # fmt: skip
    t0 = time.perf_counter()
    done = 0
    while done < runs:
        seeds = list(range(first_seed + done, first_seed + min(runs, done + chunk)))
        n = len(seeds)
        batch = Batch(scenario, seeds)
        dets = [_Detector(scenario, settings, thresholds, n) for settings in variants]
        events: list[list[list[tuple[float, int, int]]]] = [[[] for _ in range(n)] for _ in variants]
        for k in range(scenario.steps):
            out = batch.step()
            t = k * scenario.te
            if t < warmup:
                continue
            ref = np.stack([out[r][0] for r in ids], axis=1)
            innov = np.stack([out[r][1] for r in ids], axis=1)
            nis = np.stack([out[r][2] for r in ids], axis=1)
            for det, found in zip(dets, events, strict=True):
                onsets = det.update(ref, innov, nis)
                if onsets.any():
                    for run, robot, channel in zip(*np.nonzero(onsets), strict=True):
                        found[run].append((t, int(robot), det.family(int(channel))))
        for result, found, settings in zip(results, events, variants, strict=True):
            for run_events in found:
                _judge(result, run_events, faults, ids, reach, table, settings.decision_window)
        done += n
        if on_chunk is not None:
            on_chunk(done, runs)
    wall = time.perf_counter() - t0
    for result in results:
        result.wall_s = wall
    return results


def _judge(
    result: BatchResult,
    events: list[tuple[float, int, int]],  # (t, robot, family: 0 reference, 1 innovation)
    faults: tuple[Any, ...],
    ids: tuple[str, ...],
    reach: list[list[bool]],
    table: SignatureTable,
    window: float,
) -> None:
    """One run's alarm onsets: false alarms, detection delays, and the first episode's verdict."""
    result.alarm_onsets += len(events)
    index = {r: j for j, r in enumerate(ids)}

    def explained(t: float, robot: int) -> bool:
        return any(
            reach[index[f.robot]][robot] and f.start <= t <= (f.end + AFTERMATH_S if math.isfinite(f.end) else math.inf)
            for f in faults
        )

    result.false_alarms += sum(1 for t, robot, _ in events if not explained(t, robot))
    for j, r in enumerate(ids):
        starts = [f.start for f in faults if reach[index[f.robot]][j]]
        if starts:
            hits = [t for t, robot, _ in events if robot == j and t >= min(starts)]
            if hits:
                result.detection_delays[r].append(round(min(hits) - min(starts), 6))
    if not faults or not events:
        return
    first = events[0][0]
    ref_bits, innov_bits = [0] * len(ids), [0] * len(ids)
    for t, robot, channel in events:
        if t > first + window:
            break
        if channel == 0:  # the reference family
            ref_bits[robot] = 1
        else:
            innov_bits[robot] = 1
    verdict = table.match(tuple(ref_bits), tuple(innov_bits), frozenset()).isolated
    if verdict is not None and verdict in {f.robot for f in faults}:
        result.isolated += 1


def calibrate_batch(scenario: Scenario, seeds: tuple[int, ...]) -> Thresholds:
    """Thresholds from fault-free batch runs: ``calibrate``'s mean and std of every channel, in one pass.

    The same seeds give the same bands as :func:`fdi.diagnoser.calibration.calibrate_scenario`
    to rounding (the batch follows the scalar runs; the moments are accumulated
    about the first sample, so no precision is lost to large means).
    """
    clean = scenario.without_faults()
    check_supported(clean)
    ids = clean.ids
    batch = Batch(clean, list(seeds))
    n_ch = len(CHANNELS)
    shift: Array | None = None
    total = np.zeros((len(ids), n_ch))
    squares = np.zeros((len(ids), n_ch))
    count = 0
    for k in range(clean.steps):
        out = batch.step()
        if k * clean.te < clean.diagnoser.warmup:
            continue
        # (N, R, 7): ref_x, ref_y, ref_theta, ref_v, innov_x, innov_y, nis
        v = np.stack([np.concatenate([out[r][0], out[r][1], out[r][2][:, None]], axis=1) for r in ids], axis=1)
        if shift is None:
            shift = v[0].copy()
        d = v - shift
        total += d.sum(axis=0)
        squares += (d * d).sum(axis=0)
        count += v.shape[0]
    if shift is None or count < 2:
        raise ScenarioError("fdi mc: no fault-free samples after the warm-up to calibrate on")
    mean_d = total / count
    var = np.maximum(squares / count - mean_d**2, 0.0)
    bands = {
        r: {c: Band(float(shift[i, j] + mean_d[i, j]), max(float(np.sqrt(var[i, j])), 1e-12))
            for j, c in enumerate(CHANNELS)}
        for i, r in enumerate(ids)
    }  # fmt: skip
    return Thresholds(clean.name, ids, bands, clean.diagnoser.warmup, len(seeds), tuple(seeds))
