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
relative sensing noise, and faults other than sensor offsets and drifts and actuator
loss or bias. Isolation is the first episode's verdict, with the scenario's decision rule:
``table``, the signature of the channels that fired within ``decision_window`` of
the first alarm, matched against the table; ``local``, every robot whose
innovation alarmed within ``decision_window_max`` of it, with the robot that
explains the remaining reference alarms. A run counts as isolated when its verdict
is exactly the set of faulty robots. Every robot a verdict isolates is then identified
(``fdi.experiments.batch_identify``), when the thresholds carry the signatures.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from fdi.agents.batch import Batch, check_supported
from fdi.base.scenario import DiagnoserSettings, Scenario
from fdi.diagnoser.calibration import calibrate_batch
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import UserError
from fdi.experiments.batch_identify import count, identify_runs
from fdi.experiments.judge import BatchDetector, GlrOnce, judge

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
    "run_batches",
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
    #: Identification (``fdi.experiments.batch_identify``): each robot's fault label (``none``: no fault) ->
    #: what the robot was identified as -> robot-runs.
    identified: dict[str, dict[str, int]] = field(default_factory=dict)
    #: The relative magnitude error of each right identification with a size.
    magnitude_errors: list[float] = field(default_factory=list)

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
        } | self.identification_figures()

    def identification_figures(self) -> dict[str, Any]:
        """The confusion of the identifications, the share right of the faulty robots', the false ones, the
        median magnitude error."""
        faulty = {want: row for want, row in self.identified.items() if want != "none"}
        judged = sum(sum(row.values()) for row in faulty.values())
        right = sum(row.get(want, 0) for want, row in faulty.items())
        false = sum(n for got, n in self.identified.get("none", {}).items() if got != "unidentified")
        errors = self.magnitude_errors
        return {
            "identification": self.identified,
            "identified_right": round(right / judged, 4) if judged else None,
            "false_identifications": false,
            "magnitude_error_median": round(float(np.median(errors)), 4) if errors else None,
        }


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

    ``on_chunk(runs_done, runs, shards_done, shards)`` after each shard (progress).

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
    _check_batch(scenario, runs)
    scalar = scalar_speed(scenario) if scalar is None else scalar
    if cluster is not None:
        batch = (scenario, runs, first_seed)
        return run_batches([batch], thresholds, variants, scalar, cluster, on_runs=on_chunk, chunk=chunk)[0]
    work = shards(runs, first_seed, chunk or chunk_of(scenario))
    t0 = time.perf_counter()
    parts = []
    for seeds in work:
        parts.append(run_shard(scenario, thresholds, variants, seeds))
        if on_chunk is not None:
            on_chunk(sum(len(s) for s in work[: len(parts)]), runs, len(parts), len(work))
    results = [merge([part[v] for part in parts]) for v in range(len(variants))]
    wall = time.perf_counter() - t0
    for result in results:
        result.wall_s = wall
        result.scalar_robot_steps_per_s = scalar
    return results


def _check_batch(scenario: Scenario, runs: int) -> None:
    check_supported(scenario)
    if runs < 1:
        raise UserError(f"runs: expected a count >= 1, got {runs}")


#: One batch of :func:`run_batches`: its scenario, how many runs, the first seed.
BatchOf = tuple[Scenario, int, int]


def run_batches(
    batches: list[BatchOf],
    thresholds: Thresholds,
    variants: list[DiagnoserSettings],
    scalar: float,
    cluster: Cluster | None = None,
    on_batch: Any = None,
    on_runs: Any = None,
    chunk: int | None = None,
) -> list[list[BatchResult]]:
    """Several batches judged with the same ``variants``: :func:`run_variants` of each, in order.

    On ``cluster`` every shard of every batch is submitted at once, so the workers
    are kept busy across batches (shards of ``chunk`` runs, else
    :meth:`Cluster.shard_size`); ``on_batch(i)`` says when batch ``i`` is complete,
    ``on_runs(done, total, shards_done, shards)`` how many runs and shards of them all are.
    """
    if cluster is None:
        out = []
        for i, (scenario, runs, first) in enumerate(batches):
            out.append(run_variants(scenario, thresholds, runs, variants, first_seed=first, scalar=scalar))
            if on_batch is not None:
                on_batch(i)
        return out
    for scenario, runs, _ in batches:
        _check_batch(scenario, runs)
    work = [(b, (scenario, seeds)) for b, (scenario, runs, first) in enumerate(batches)
            for seeds in shards(runs, first, chunk or cluster.shard_size(runs, chunk_of(scenario)))]  # fmt: skip
    left = [sum(1 for b, _ in work if b == i) for i in range(len(batches))]
    total = sum(runs for _, runs, _ in batches)
    finished = [0, 0]  # runs, shards

    def done(j: int, part: list[BatchResult]) -> None:
        b = work[j][0]
        left[b] -= 1
        finished[0] += part[0].runs
        finished[1] += 1
        if left[b] == 0 and on_batch is not None:
            on_batch(b)
        if on_runs is not None:
            on_runs(finished[0], total, finished[1], len(work))

    t0 = time.perf_counter()
    parts = cluster.map(_shard_of, [item for _, item in work], (thresholds, variants), on_done=done, name="batch")
    wall = time.perf_counter() - t0
    out = []
    for i in range(len(batches)):
        mine = [p for (b, _), p in zip(work, parts, strict=True) if b == i]
        results = [merge([part[v] for part in mine]) for v in range(len(variants))]
        for result in results:
            result.wall_s, result.scalar_robot_steps_per_s = wall, scalar
        out.append(results)
    return out


def _shard_of(
    thresholds: Thresholds, variants: list[DiagnoserSettings], item: tuple[Scenario, tuple[int, ...]]
) -> list[BatchResult]:
    """:func:`run_shard` of a shard that carries its own scenario (one batch among several)."""
    scenario, seeds = item
    return run_shard(scenario, thresholds, variants, seeds)


def merge(parts: list[BatchResult]) -> BatchResult:
    """The shards' results of one detector setting as one, in the order given (seed order)."""
    first = parts[0]
    delays: dict[str, list[float]] = {r: [] for r in first.detection_delays}
    identified: dict[str, dict[str, int]] = {}
    for part in parts:
        for r, found in part.detection_delays.items():
            delays[r] += found
        for want, row in part.identified.items():
            mine = identified.setdefault(want, {})
            for got, n in row.items():
                mine[got] = mine.get(got, 0) + n
    return BatchResult(
        sum(p.runs for p in parts), first.robots, first.duration_s, first.warmup_s,
        sum(p.false_alarms for p in parts), sum(p.isolated for p in parts), first.with_faults, delays,
        sum(p.alarm_onsets for p in parts), 0.0, 0.0, first.reached, first.steps_per_run, identified,
        [e for p in parts for e in p.magnitude_errors],
    )  # fmt: skip


def run_shard(
    scenario: Scenario, thresholds: Thresholds, variants: list[DiagnoserSettings], seeds: tuple[int, ...]
) -> list[BatchResult]:
    """The runs of ``seeds``, simulated at once and judged with each setting of ``variants``: one result each.

    A pure function of its arguments (every run draws from its own seed), so it may
    run in any process: a cluster's worker runs the same shard to the same bits.
    """
    table = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    ids = scenario.ids
    reach = [[bool(bit) for bit in row] for row in table.reference]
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
    shared: dict[tuple[int, float, int], GlrOnce] = {}
    dets = [BatchDetector(scenario, settings, thresholds, n, shared) for settings in variants]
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
    verdicts = [[judge(result, run_events, faults, ids, reach, table, settings) for run_events in found]
                for result, found, settings in zip(results, events, variants, strict=True)]  # fmt: skip
    # Each isolated robot identified once per run and episode start, for every variant that asks the same.
    te = scenario.te
    asks = {(run, robot, round(found[run][0][0] / te))
            for found, verdict in zip(events, verdicts, strict=True) for run, isolated in enumerate(verdict)
            for robot in isolated}  # fmt: skip
    answers = identify_runs(scenario, thresholds, seeds, asks)
    if thresholds.signatures:
        for result, found, verdict in zip(results, events, verdicts, strict=True):
            for run, isolated in enumerate(verdict):
                k_alarm = round(found[run][0][0] / te) if found[run] else -1
                count(result, faults, {robot: answers.get((run, robot, k_alarm)) for robot in isolated})
    return results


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
    if out["identification"]:
        lines.append(_format_identification(out))
    lines.append(
        f"speed: {out['robot_steps_per_s']:,} robot-steps/s, {out['speedup']}x the scalar simulator "
        f"({out['scalar_robot_steps_per_s']:,}/s, measured now); {out['wall_s']:.1f} s"
    )
    return "\n".join(lines)


def _format_identification(out: dict[str, Any]) -> str:
    """``identified (robot-runs): offset:x -> offset:x 97, unidentified 3; right 97.0 %, ...``"""
    rows = "; ".join(f"{want} -> " + ", ".join(f"{got} {n}" for got, n in sorted(row.items(), key=lambda i: -i[1]))
                     for want, row in out["identification"].items())  # fmt: skip
    parts = [f"identified (robot-runs): {rows}"]
    if out["identified_right"] is not None:
        parts.append(f"right: {out['identified_right']:.1%} of the faulty robots")
    if out["magnitude_error_median"] is not None:
        parts.append(f"magnitude error {out['magnitude_error_median']:.1%} (median)")
    parts.append(f"false identifications: {out['false_identifications']}")
    return "; ".join(parts)
