"""How ``fdi mc`` judges a batch: the scenario's detector over every run at once, and each run's verdict.

:class:`BatchDetector` is the diagnoser's detector (``fdi.diagnoser.detectors``) over
arrays of runs, fed step by step; :func:`judge` takes one run's alarm onsets and counts
its false alarms, detection delays and the first episode's verdict into a
:class:`~fdi.experiments.mc.BatchResult`. ``fdi.experiments.mc`` runs the batches.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from fdi.agents.batch import Array
from fdi.base.scenario import DiagnoserSettings, Scenario
from fdi.diagnoser import chi2
from fdi.diagnoser.channels import GLR, INNOVATION, ISUM, NIS, REFERENCE, WindowSums
from fdi.diagnoser.detectors import SUMMED
from fdi.diagnoser.glr import GlrState
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.summary import AFTERMATH_S
from fdi.diagnoser.thresholds import Thresholds

if TYPE_CHECKING:
    from fdi.experiments.mc import BatchResult

__all__ = ["BatchDetector", "GlrOnce", "judge"]


class BatchDetector:
    """The scenario's detector for every robot over the batch, fed step by step (``fdi.diagnoser.detectors``).

    ``cusum``: the CUSUM of each reference channel and the windowed chi-square of the
    NIS (channels ``ref_x, ref_y, ref_theta, ref_v, nis``). ``isum``: those, and the two
    one-sided CUSUMs on each innovation component's window sum (``isum_x, isum_y``),
    with :class:`~fdi.diagnoser.channels.WindowSums` doing the scalar's sums
    operation for operation. ``glr``: ``isum``'s, and the ``glr`` test (``fdi.diagnoser.glr``)
    over every run and robot at once. ``paper`` and
    ``persistence``: the band rule on the reference and innovation channels
    (``ref_*, innov_x, innov_y``), in alarm after 1 or ``persistence`` samples beyond it.
    Every measurement is present in the batch, so the dropout channel never fires.
    """

    def __init__(
        self,
        scenario: Scenario,
        settings: DiagnoserSettings,
        thresholds: Thresholds,
        n: int,
        shared: dict[tuple[int, float, int], GlrOnce] | None = None,
    ) -> None:
        s = settings
        self.settings = s
        self.kind = s.detector
        ids = scenario.ids
        cusum = self.kind in ("cusum", *SUMMED)
        summed = ISUM if self.kind in SUMMED else ()
        tested = (GLR,) if self.kind == "glr" else ()
        self.channels = (*REFERENCE, NIS, *summed, *tested) if cusum else (*REFERENCE, *INNOVATION)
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
        self.glr: GlrOnce | None = None
        if tested:  # the variants of a shard that differ in glr_h only share the statistic
            shared = {} if shared is None else shared
            key = (s.glr_window, s.cusum_nu, s.isum_window)  # the window, and when a robot has settled
            if key not in shared:
                shared[key] = GlrOnce(GlrState([thresholds.glr_model(r, s.glr_window) for r in ids], n))
            self.glr = shared[key]
        self.steps = 0

    def update(self, ref: Array, innov: Array, nis: Array) -> Array:
        """``ref`` (N, R, 4), ``innov`` (N, R, 2), ``nis`` (N, R); return this step's alarm onsets (N, R, C)."""
        s = self.settings
        self.steps += 1
        if self.kind in ("cusum", *SUMMED):
            z = np.abs(ref - self.mean) / self.std
            g = np.clip(self.g + z - s.cusum_nu, 0.0, 2.0 * s.cusum_h)
            if self.kind in SUMMED:  # the reference CUSUMs start once the robot has settled (scalar: _settled)
                self.quiet = np.where(z.max(axis=2) < s.cusum_nu, self.quiet + 1, 0)
                settling = ~self.settled & (self.quiet >= s.isum_window)
                self.settled |= settling
                g = np.where(self.settled[:, :, None], g, 0.0)
            self.g = g
            ref_alarm = (g >= s.cusum_h) | (self.alarm[:, :, :4] & (g > 0.0))
            self.window[:, :, self.filled % s.nis_window] = nis
            self.filled += 1
            nis_alarm = (self.window.sum(axis=2) > self.limit) & (self.filled >= s.nis_window)
            parts = [ref_alarm, nis_alarm[:, :, None]]
            if self.kind in SUMMED:
                parts.append(self._sum_alarms(innov))
            if self.glr is not None:  # raised at glr_h, held while above half of it (scalar: _glr_test)
                stat = np.where(self.settled, self.glr.stat(self.steps, innov, settling), 0.0)
                held = self.alarm[:, :, -1] & (stat >= s.glr_h / 2)
                parts.append(((stat >= s.glr_h) | held)[:, :, None])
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
        held = self.alarm[:, :, len(REFERENCE) + 1 : len(REFERENCE) + 1 + len(ISUM)] & (
            (self.up > 0.0) | (self.down > 0.0)
        )
        alarm: Array = crossed | held
        return alarm

    def family(self, channel: int) -> int:
        """0 for a reference channel of :attr:`channels`, 1 for an innovation (or NIS) one."""
        return 0 if channel < len(REFERENCE) else 1


class GlrOnce:
    """One :class:`~fdi.diagnoser.glr.GlrState` for the detectors of a shard that test with the same window:
    each step's statistic is computed once, by the first to ask for it."""

    def __init__(self, state: GlrState) -> None:
        self.state = state
        self._step = -1
        self._stat: Array = np.zeros(0)

    def stat(self, step: int, innov: Array, settling: Array) -> Array:
        """The statistic of step ``step`` (counted from 1), whose innovations are ``innov`` (N, R, 2); the
        (run, robot) pairs ``settling`` at this step start afresh before it (scalar: the restart on settling)."""
        if step != self._step:
            if settling.any():
                self.state.restart(settling)
            self._stat, _ = self.state.push(innov)
            self._step = step
        return self._stat


def judge(
    result: BatchResult,
    events: list[tuple[float, int, int]],  # (t, robot, family: 0 reference, 1 innovation)
    faults: tuple[Any, ...],
    ids: tuple[str, ...],
    reach: list[list[bool]],
    table: SignatureTable,
    settings: DiagnoserSettings,
) -> set[str]:
    """One run's alarm onsets: false alarms, detection delays, and the first episode's verdict (returned: the
    robots it isolates, also of a fault-free run, whose identifications are false ones)."""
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
    if not events:
        return set()
    if settings.decision == "local":
        verdict = _local_verdict(events, ids, table, settings)
    else:
        verdict = _table_verdict(events, ids, table, settings.decision_window)
    if faults and verdict and verdict == {f.robot for f in faults}:
        result.isolated += 1
    return verdict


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
