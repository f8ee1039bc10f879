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
relative sensing noise, and faults other than sensor offsets and actuator loss or
bias. Isolation is the first episode's verdict, with the scenario's decision rule:
``table``, the signature of the channels that fired within ``decision_window`` of
the first alarm, matched against the table; ``local``, every robot whose
innovation alarmed within ``decision_window_max`` of it, with the robot that
explains the remaining reference alarms. A run counts as isolated when its verdict
is exactly the set of faulty robots.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from fdi.agents.batch import Array, Batch, check_supported
from fdi.base.scenario import DiagnoserSettings, Scenario
from fdi.diagnoser import chi2
from fdi.diagnoser.calibration import calibrate_batch
from fdi.diagnoser.channels import INNOVATION, ISUM, NIS, REFERENCE, WindowSums
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.summary import AFTERMATH_S
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import UserError

if TYPE_CHECKING:
    from fdi.experiments.cluster import Cluster

__all__ = [
    "Batch",
    "BatchResult",
    "calibrate_batch",
    "check_supported",
    "chunk_of",
    "format_mc",
    "mc_summary",
    "merge",
    "run_batch",
    "run_shard",
    "run_variants",
    "scalar_speed",
    "shards",
]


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
    #: Steps of one run (``scenario.steps``).
    steps_per_run: int = 0

    @property
    def robot_hours(self) -> float:
        """Robot-hours judged by the detector (after the warm-up)."""
        return self.runs * self.robots * (self.duration_s - self.warmup_s) / 3600.0

    def as_dict(self) -> dict[str, Any]:
        steps = self.runs * self.robots * self.steps_per_run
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
    NIS (channels ``ref_x, ref_y, ref_theta, ref_v, nis``). ``isum``: those, and the two
    one-sided CUSUMs on each innovation component's window sum (``isum_x, isum_y``),
    with :class:`~fdi.diagnoser.channels.WindowSums` doing the scalar's sums
    operation for operation. ``paper`` and
    ``persistence``: the band rule on the reference and innovation channels
    (``ref_*, innov_x, innov_y``), in alarm after 1 or ``persistence`` samples beyond it.
    Every measurement is present in the batch, so the dropout channel never fires.
    """

    def __init__(self, scenario: Scenario, settings: DiagnoserSettings, thresholds: Thresholds, n: int) -> None:
        s = settings
        self.settings = s
        self.kind = s.detector
        ids = scenario.ids
        cusum = self.kind in ("cusum", "isum")
        summed = ISUM if self.kind == "isum" else ()
        self.channels = (*REFERENCE, NIS, *summed) if cusum else (*REFERENCE, *INNOVATION)
        judged = REFERENCE if cusum else (*REFERENCE, *INNOVATION)
        self.mean = np.array([[thresholds.band(r, c).mean for c in judged] for r in ids])  # (R, C)
        self.std = np.array([[thresholds.band(r, c).std for c in judged] for r in ids])
        self.g = np.zeros((n, len(ids), len(judged)))
        self.runs = np.zeros((n, len(ids), len(judged)), dtype=np.int64)
        self.alarm = np.zeros((n, len(ids), len(self.channels)), dtype=bool)
        self.window = np.zeros((n, len(ids), s.nis_window))
        self.filled = 0
        self.limit = chi2.quantile(1.0 - s.nis_alpha, 2 * s.nis_window)
        self.need = 1 if self.kind == "paper" else s.persistence
        if summed:
            thresholds.check_isum(s.isum_window)
        self.sum_mean = np.array([[thresholds.band(r, c).mean for c in summed] for r in ids])  # (R, 2)
        self.sum_std = np.array([[thresholds.band(r, c).std for c in summed] for r in ids])
        self.sums = WindowSums((n, len(ids), len(summed)), s.isum_window)
        self.settled = np.zeros((n, len(ids)), dtype=bool)
        self.quiet = np.zeros((n, len(ids)), dtype=np.int64)
        self.up = np.zeros((n, len(ids), len(summed)))
        self.down = np.zeros((n, len(ids), len(summed)))

    def update(self, ref: Array, innov: Array, nis: Array) -> Array:
        """``ref`` (N, R, 4), ``innov`` (N, R, 2), ``nis`` (N, R); return this step's alarm onsets (N, R, C)."""
        s = self.settings
        if self.kind in ("cusum", "isum"):
            z = np.abs(ref - self.mean) / self.std
            g = np.clip(self.g + z - s.cusum_nu, 0.0, 2.0 * s.cusum_h)
            if self.kind == "isum":  # the reference CUSUMs start once the robot has settled (scalar: _settled)
                self.quiet = np.where(z.max(axis=2) < s.cusum_nu, self.quiet + 1, 0)
                self.settled |= self.quiet >= s.isum_window
                g = np.where(self.settled[:, :, None], g, 0.0)
            self.g = g
            ref_alarm = (g >= s.cusum_h) | (self.alarm[:, :, :4] & (g > 0.0))
            self.window[:, :, self.filled % s.nis_window] = nis
            self.filled += 1
            nis_alarm = (self.window.sum(axis=2) > self.limit) & (self.filled >= s.nis_window)
            parts = [ref_alarm, nis_alarm[:, :, None]]
            if self.kind == "isum":
                parts.append(self._sum_alarms(innov))
            now = np.concatenate(parts, axis=2)
        else:
            v = np.concatenate([ref, innov], axis=2)
            beyond = np.abs(v - self.mean) > s.sigma * self.std
            self.runs = np.where(beyond, self.runs + 1, 0)
            now = self.runs >= self.need
        onsets: Array = now & ~self.alarm
        self.alarm = now
        return onsets

    def _sum_alarms(self, innov: Array) -> Array:
        """``fdi.diagnoser.detectors.RobotDetector._sum_test`` over the batch: (N, R, 2) alarms."""
        s = self.settings
        total = self.sums.push(innov)
        if not self.sums.full:
            return np.zeros(total.shape, dtype=bool)
        z = (total - self.sum_mean) / self.sum_std
        self.up = np.maximum(0.0, np.minimum(self.up + z - s.isum_nu, 2.0 * s.isum_h))
        self.down = np.maximum(0.0, np.minimum(self.down - z - s.isum_nu, 2.0 * s.isum_h))
        crossed = (self.up >= s.isum_h) | (self.down >= s.isum_h)
        held = self.alarm[:, :, len(REFERENCE) + 1 :] & ((self.up > 0.0) | (self.down > 0.0))
        alarm: Array = crossed | held
        return alarm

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
    scalar: float | None = None,
    cluster: Cluster | None = None,
) -> BatchResult:
    """Simulate and judge ``runs`` runs (seeds ``first_seed`` ...) with the scenario's detector."""
    variants = [scenario.diagnoser]
    return run_variants(scenario, thresholds, runs, variants, first_seed, chunk, on_chunk, scalar, cluster)[0]


def chunk_of(scenario: Scenario) -> int:
    """Runs simulated at once: about 2,400 robot-runs in memory (800 runs of 3 robots: 115 MB of noise blocks)."""
    return max(16, 2400 // len(scenario.ids))


def shards(runs: int, first_seed: int, size: int) -> list[tuple[int, ...]]:
    """The seeds of ``runs`` runs from ``first_seed``, ``size`` at a time: the unit of work, here or on a cluster."""
    return [tuple(range(first_seed + i, first_seed + min(runs, i + size))) for i in range(0, runs, size)]


def run_variants(
    scenario: Scenario,
    thresholds: Thresholds,
    runs: int,
    variants: list[DiagnoserSettings],
    first_seed: int = 10_000,
    chunk: int | None = None,
    on_chunk: Any = None,
    scalar: float | None = None,
    cluster: Cluster | None = None,
) -> list[BatchResult]:
    """Simulate ``runs`` runs once and judge them with every detector setting of ``variants``.

    ``scalar`` is the scalar simulator's robot-steps per second to compare with;
    measured here (one scalar run) when not given.

    Every variant sees the same residual streams. Runs go ``chunk`` at a time
    (:func:`chunk_of`; measured on the paper scenario, 800 runs at a time step 1.5
    times faster than 200), each chunk a shard (:func:`run_shard`): here one after the
    other, or on ``cluster`` side by side (smaller, so that every worker has some:
    :meth:`Cluster.shard_size`). A run's numbers do not depend on the runs beside it
    (``tests/test_cluster.py`` checks it to the bit), and the shards' results are
    merged in seed order, so the figures are the same to the bit either way.
    """
    check_supported(scenario)
    if runs < 1:
        raise UserError(f"runs: expected a count >= 1, got {runs}")
    scalar = scalar_speed(scenario) if scalar is None else scalar
    size = chunk or chunk_of(scenario)
    if cluster is not None and chunk is None:
        size = cluster.shard_size(runs, size)
    work = shards(runs, first_seed, size)
    t0 = time.perf_counter()
    if cluster is None:
        parts = []
        for seeds in work:
            parts.append(run_shard(scenario, thresholds, variants, seeds))
            if on_chunk is not None:
                on_chunk(sum(len(s) for s in work[: len(parts)]), runs)
    else:
        finished = [0]

        def done(_: int, part: list[BatchResult]) -> None:
            finished[0] += part[0].runs
            if on_chunk is not None:
                on_chunk(finished[0], runs)

        parts = cluster.map(run_shard, work, (scenario, thresholds, variants), on_done=done, name="mc")
    results = [merge([part[v] for part in parts]) for v in range(len(variants))]
    wall = time.perf_counter() - t0
    for result in results:
        result.wall_s = wall
        result.scalar_robot_steps_per_s = scalar
    return results


def merge(parts: list[BatchResult]) -> BatchResult:
    """The shards' results of one detector setting as one, in the order given (seed order)."""
    first = parts[0]
    delays: dict[str, list[float]] = {r: [] for r in first.detection_delays}
    for part in parts:
        for r, found in part.detection_delays.items():
            delays[r] += found
    return BatchResult(
        sum(p.runs for p in parts), first.robots, first.duration_s, first.warmup_s,
        sum(p.false_alarms for p in parts), sum(p.isolated for p in parts), first.with_faults, delays,
        sum(p.alarm_onsets for p in parts), 0.0, 0.0, first.reached, first.steps_per_run,
    )  # fmt: skip


def run_shard(
    scenario: Scenario, thresholds: Thresholds, variants: list[DiagnoserSettings], seeds: tuple[int, ...]
) -> list[BatchResult]:
    """The runs of ``seeds``, simulated at once and judged with each setting of ``variants``: one result each.

    A pure function of its arguments (every run draws from its own seed), so it may
    run in any process: a cluster's worker runs the same shard to the same bits.
    """
    table = SignatureTable.from_adjacency(scenario.ids, scenario.adjacency)
    ids = scenario.ids
    reach = [[bool(table.reference[j][i]) for i in range(len(ids))] for j in range(len(ids))]
    faults = scenario.faults
    warmup = scenario.diagnoser.warmup
    index = {r: j for j, r in enumerate(ids)}
    reached = tuple(r for j, r in enumerate(ids) if any(reach[index[f.robot]][j] for f in faults))
    n = len(seeds)
    results = [
        BatchResult(n, len(ids), scenario.duration, warmup, 0, 0, bool(faults), {r: [] for r in ids}, 0, 0.0,
                    0.0, reached, scenario.steps)
        for _ in variants
    ]  # fmt: skip
    batch = Batch(scenario, list(seeds))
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
            _judge(result, run_events, faults, ids, reach, table, settings)
    return results


def _judge(
    result: BatchResult,
    events: list[tuple[float, int, int]],  # (t, robot, family: 0 reference, 1 innovation)
    faults: tuple[Any, ...],
    ids: tuple[str, ...],
    reach: list[list[bool]],
    table: SignatureTable,
    settings: DiagnoserSettings,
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
    if settings.decision == "local":
        verdict = _local_verdict(events, ids, table, settings)
    else:
        verdict = _table_verdict(events, ids, table, settings.decision_window)
    if verdict and verdict == {f.robot for f in faults}:
        result.isolated += 1


def _table_verdict(
    events: list[tuple[float, int, int]], ids: tuple[str, ...], table: SignatureTable, window: float
) -> set[str]:
    """``decision = "table"``: the exact match of the first ``window`` seconds' pattern."""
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
    return {verdict} if verdict is not None else set()


def _local_verdict(
    events: list[tuple[float, int, int]], ids: tuple[str, ...], table: SignatureTable, settings: DiagnoserSettings
) -> set[str]:
    """``decision = "local"`` (``fdi.diagnoser.decision``) on the first episode, taken as its first
    ``decision_window_max`` seconds: every robot with an innovation alarm, and the robot that
    explains the reference alarms none of them explains (:meth:`SignatureTable.cover`, as the
    diagnoser decides it)."""
    first = events[0][0]
    end = first + settings.decision_window_max
    in_episode = [e for e in events if e[0] <= end]
    local = {ids[robot] for _, robot, family in in_episode if family == 1}

    def decide(upto: float, force: bool) -> set[str] | None:
        seen = [e for e in in_episode if e[0] <= upto]
        isolated = [ids[robot] for _, robot, family in seen if family == 1]
        reference = [ids[robot] for _, robot, family in seen if family == 0]
        cover = table.cover(reference, isolated, (ids[robot] for _, robot, _ in seen))
        if not cover.unexplained:
            return set()
        if not force and cover.upstream_silent:
            return None  # waiting for an upstream robot
        return {cover.source} if cover.source is not None else set()

    checks = sorted({first + settings.decision_window, *(t for t, _, _ in in_episode
                     if first + settings.decision_window < t < end)})  # fmt: skip
    decided: set[str] | None = None
    for t in checks:
        decided = decide(t, force=False)
        if decided is not None:
            break
    if decided is None:
        decided = decide(end, force=True) or set()
    return local | decided


def mc_summary(scenario: Scenario, result: BatchResult, first_seed: int) -> dict[str, Any]:
    """``fdi mc --json``: the batch's figures with the scenario, detector, faults and first seed they are for."""
    return result.as_dict() | {
        "scenario": scenario.name,
        "robots": len(scenario.ids),
        "duration_s": scenario.duration,
        "detector": scenario.diagnoser.detector,
        "faults": [f.as_dict() for f in scenario.faults],
        "first_seed": first_seed,
    }


def format_mc(out: dict[str, Any]) -> str:
    """What ``fdi mc`` prints of :func:`mc_summary`."""
    last = out["first_seed"] + out["runs"] - 1
    lines = [
        f"{out['runs']} runs of {out['scenario']} ({out['duration_s']:g} s, {out['robots']} robots), "
        f"seeds {out['first_seed']}-{last}: {out['robot_hours']:.2f} robot-hours judged",
        f"false alarms: {out['false_alarms']} ({out['false_alarms_per_robot_hour']:g} per robot-hour)",
    ]
    if out["faults"]:
        lines.append(f"isolated at the faulty robot: {out['isolated_fraction']:.1%} of runs (first episode)")
        delays = ", ".join(
            f"{r} {d:.2f} s" if d is not None else f"{r} -" for r, d in out["detection_delay_s_median"].items()
        )
        lines.append(f"detection delay (median): {delays}; missed: {out['missed']}")
    lines.append(
        f"speed: {out['robot_steps_per_s']:,} robot-steps/s, {out['speedup']}x the scalar simulator "
        f"({out['scalar_robot_steps_per_s']:,}/s, measured now); {out['wall_s']:.1f} s"
    )
    return "\n".join(lines)
