"""The diagnoser's judgement of one whole fleet step at once, over arrays: the fast path of a quiet fleet.

A fleet of hundreds sends a residual per robot per step, and judging them one by
one costs the diagnoser about 50 us each in Python. Most steps of most runs are
quiet: no alarm is on, no timing condition is open, no episode is going on, and
the step judges every robot. :class:`FleetJudge` holds, for such stretches, the
state of every robot's :class:`~fdi.diagnoser.detectors.RobotDetector` (the
``cusum`` and ``isum`` detectors) and of its stream's staleness window in arrays,
and judges a whole step with array operations that repeat the scalar ones
operation for operation, so the floats are the same.

A step is only *committed* if it is quiet: every reference residual finite, no
robot late, and no channel in alarm afterwards. Otherwise :meth:`FleetJudge.step`
leaves its state as it was and returns False: the state goes back to the scalar
detectors (:meth:`FleetJudge.release`), and the diagnoser judges that step one
residual at a time, with everything that can happen then (alarms, episodes,
timing conditions, latches). It takes the state back once the fleet has been quiet
again for ``SCALAR_HOLD`` steps. Beside an episode it holds a subset: the robots in
alarm go the scalar way, one residual at a time, and the others' step is judged here
(``scalar`` of :meth:`FleetJudge.judge`). The verdicts are the scalar path's,
run for run (``tests/test_fleet_judge.py``).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from fdi.base.scenario import DiagnoserSettings
from fdi.diagnoser import chi2
from fdi.diagnoser.channels import ISUM, REFERENCE, WindowSum
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import HOST_AT, HostSteps, Residual

if TYPE_CHECKING:
    from fdi.diagnoser.detectors import RobotDetector
    from fdi.diagnoser.order import Stream

__all__ = ["Columns", "FleetJudge", "ResidualRows", "steps_heard"]

Array = NDArray[np.float64]
#: Steps judged one by one after a step that was not quiet, before the fleet path takes over again.
SCALAR_HOLD = 100


@dataclass(frozen=True, slots=True, eq=False)
class ResidualRows:
    """Some rows of a robot host's batch, as the diagnoser queues them: its residuals without a
    :class:`Residual` each.

    ``index[j]`` is the fleet index of row ``rows[j]`` of ``batch``. A quiet fleet step is
    judged straight from such rows (:meth:`Columns.of_rows`); anything else takes them as
    residuals (:meth:`residuals`), the same values :meth:`HostSteps.residuals` gives.
    """

    batch: HostSteps
    rows: NDArray[np.intp]
    index: NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def k(self) -> NDArray[np.int64]:
        """Each row's step."""
        k: NDArray[np.int64] = self.batch.ints[self.rows, 1]
        return k

    def after(self, cursor: tuple[int, int]) -> tuple[ResidualRows, list[int]]:
        """The rows after ``cursor`` (step, fleet index) in evaluation order, and the fleet index of each other."""
        k, index = self.k, self.index
        behind = (k < cursor[0]) | ((k == cursor[0]) & (index <= cursor[1]))
        if not behind.any():
            return self, []
        return ResidualRows(self.batch, self.rows[~behind], index[~behind]), index[behind].tolist()

    def ends(self) -> list[tuple[int, list[tuple[int, float]]]]:
        """Per robot (fleet order): its fleet index and the (step, time) of its first and, if another, last row."""
        k, index = self.k, self.index
        t = self.batch.floats[self.rows, _T]
        by_robot = np.lexsort((k, index))
        ri = index[by_robot]
        starts = np.flatnonzero(np.r_[True, ri[1:] != ri[:-1]])
        ends = np.r_[starts[1:], len(ri)] - 1
        out = []
        for i, a, b in zip(ri[starts].tolist(), by_robot[starts].tolist(), by_robot[ends].tolist(), strict=True):
            rows = (a, b) if a != b else (a,)
            out.append((i, [(int(k[j]), float(t[j])) for j in rows]))
        return out

    def residuals(self) -> list[Residual]:
        """The rows as residuals, robot by robot in step order (as :meth:`HostSteps.residuals`)."""
        b = self.batch
        part = HostSteps(b.host, b.robots, b.ints[self.rows], b.floats[self.rows])
        return [m for _, msgs in part.residuals() for m in msgs]


def steps_heard(
    msgs: Iterable[Residual | ResidualRows], index: Mapping[str, int]
) -> Iterator[tuple[int, int, list[tuple[int, float]]]]:
    """Per message and robot: its fleet index, how many of its steps came, and the (step, time) of its first and
    last (a robot outside ``index`` left out)."""
    for msg in msgs:
        if isinstance(msg, ResidualRows):
            counts = np.bincount(msg.index)
            for i, heard in msg.ends():
                yield i, int(counts[i]), heard
        elif msg.robot in index:
            yield index[msg.robot], 1, [(msg.k, msg.t)]


@dataclass(frozen=True, slots=True)
class Columns:
    """One fleet step's residuals as arrays, row ``i`` robot ``i``, and the step's time."""

    t: float
    ref: Array  # (R, 4)
    innov: Array  # (R, 2)
    nis: Array
    measured: NDArray[np.bool_]
    stale: NDArray[np.int64]
    lag_ms: Array
    u: Array  # (R, 2): each robot's command (NaN unknown)

    @classmethod
    def of(cls, msgs: list[Residual]) -> Columns:
        """The messages (in fleet order, one time) as columns."""
        a = np.array([(*m.ref, *m.innov, m.nis, m.measured, m.stale, m.lag_ms, *m.u) for m in msgs], dtype=float)
        return cls(
            msgs[0].t, a[:, 0:4], a[:, 4:6], a[:, 6], a[:, 7] != 0.0, a[:, 8].astype(np.int64), a[:, 9], a[:, 10:12]
        )

    @classmethod
    def of_rows(cls, parts: list[ResidualRows], robots: int) -> Columns | None:
        """Host rows of one step as columns in fleet order; None unless they hold every robot once, at one time."""
        index = parts[0].index if len(parts) == 1 else np.concatenate([p.index for p in parts])
        if len(index) != robots:
            return None
        order = np.argsort(index)
        if index[order[0]] != 0 or index[order[-1]] != robots - 1 or np.any(np.diff(index[order]) != 1):
            return None
        if len(parts) == 1:
            ints, f = parts[0].batch.ints[parts[0].rows[order]], parts[0].batch.floats[parts[0].rows[order]]
        else:
            ints = np.concatenate([p.batch.ints[p.rows] for p in parts])[order]
            f = np.concatenate([p.batch.floats[p.rows] for p in parts])[order]
        t = f[:, _T]
        if np.any(t != t[0]):
            return None
        return cls(
            float(t[0]), f[:, _REF : _REF + 4], f[:, _INNOV : _INNOV + 2], f[:, _NIS], ints[:, 4] == 1,
            ints[:, 3], f[:, _LAG], f[:, _U : _U + 2],
        )  # fmt: skip


_T, _REF, _INNOV, _NIS, _LAG, _U = (HOST_AT[name] for name in ("t", "ref", "innov", "nis", "lag_ms", "u"))


class FleetJudge:
    """Every robot's detector and staleness window in arrays (row ``i``: robot ``i`` of the fleet)."""

    def __init__(
        self,
        robots: tuple[str, ...],
        thresholds: Thresholds,
        settings: DiagnoserSettings,
        detectors: list[RobotDetector],
        streams: list[Stream],
    ) -> None:
        s = self.settings = settings
        self._detectors, self._streams = detectors, streams
        #: Whether the arrays hold the state of some robots (``owned``; the scalar detectors' and streams' of
        #: those is then old).
        self.holds = False
        self.owned = np.zeros(len(robots), dtype=bool)
        #: The first step the fleet path judges again after one that was not quiet.
        self.resume_at = -1
        #: Steps judged here, and of those the steps some robots of which went the scalar way (beside an episode).
        self.steps = 0
        self.partial_steps = 0
        self.isum = settings.detector == "isum"
        n = len(robots)
        self._rows = np.arange(n)
        band = thresholds.band
        self.mean = np.array([[band(r, c).mean for c in REFERENCE] for r in robots]).reshape(n, len(REFERENCE))
        self.std = np.array([[band(r, c).std for c in REFERENCE] for r in robots]).reshape(n, len(REFERENCE))
        summed = ISUM if self.isum else ()
        self.sum_mean = np.array([[band(r, c).mean for c in summed] for r in robots]).reshape(n, len(summed))
        self.sum_std = np.array([[band(r, c).std for c in summed] for r in robots]).reshape(n, len(summed))
        self.stale_max = np.array([thresholds.stale(r).max + s.late_stale for r in robots], dtype=float)
        self.stale_mean_max = np.array([thresholds.stale(r).mean_max + s.late_stale_mean for r in robots])
        self.nis_limit = chi2.quantile(1.0 - s.nis_alpha, 2 * s.nis_window)
        # The detectors' state (RobotDetector's fields, one row per robot).
        self.g = np.zeros((n, len(REFERENCE)))
        self.settled = np.zeros(n, dtype=bool)
        self.quiet = np.zeros(n, dtype=np.int64)
        self.last_k = np.full(n, -1, dtype=np.int64)  # -1: no sample judged yet
        self.missing = np.zeros(n, dtype=np.int64)
        self.nis = np.zeros((n, s.nis_window))
        self.nis_count = np.zeros(n, dtype=np.int64)  # values ever appended (the ring's write position)
        self.nis_len = np.zeros(n, dtype=np.int64)
        self._nis_cols = np.arange(s.nis_window)
        w = s.isum_window
        self.sums = np.zeros((n, w, len(summed)))
        self.sum_count = np.zeros(n, dtype=np.int64)
        self.sum_total = np.zeros((n, len(summed)))
        self.up = np.zeros((n, len(summed)))
        self.down = np.zeros((n, len(summed)))
        # The streams' staleness windows (Stream's fields): (t, stale) pairs of the last late_window seconds.
        self.first_t = np.full(n, math.nan)
        self.quiet_since = np.full(n, math.nan)
        self.win_t = np.zeros((n, 1))
        self.win_stale = np.zeros((n, 1), dtype=np.int64)
        self.win_head = np.zeros(n, dtype=np.int64)  # the oldest sample's slot
        self.win_len = np.zeros(n, dtype=np.int64)
        self.stale_sum = np.zeros(n, dtype=np.int64)

    def judge(self, k: int, cols: Columns, scalar: NDArray[np.bool_] | None = None) -> bool:
        """Judge step ``k`` of every robot (``cols``, in fleet order) if it is quiet; whether it was.

        ``scalar``: the robots the scalar path judges at this step (those in alarm beside an
        episode); their rows are left alone, and the step is quiet if the others' is. A step
        that is not quiet hands the state back to the scalar path, which then judges
        ``SCALAR_HOLD`` steps before the arrays take it again.
        """
        mine = self._own(scalar)
        if self.step(k, cols.t, cols, None if scalar is None else mine):
            self.steps += 1
            self.partial_steps += scalar is not None
            return True
        self.release()
        self.resume_at = k + SCALAR_HOLD
        return False

    def _own(self, scalar: NDArray[np.bool_] | None) -> NDArray[np.bool_]:
        """Hold the state of every robot not in ``scalar``, and of none in it; the robots held."""
        mine = np.ones(len(self.owned), dtype=bool) if scalar is None else ~scalar
        if not self.holds:
            self._load(np.flatnonzero(mine), fresh=True)
        else:
            self._store(np.flatnonzero(self.owned & ~mine))
            self._load(np.flatnonzero(mine & ~self.owned), fresh=False)
        self.owned, self.holds = mine, True
        return mine

    def release(self) -> None:
        """Hand the state back to the scalar detectors and streams, if the arrays hold it."""
        if self.holds:
            self._store(np.flatnonzero(self.owned))
            self.owned = np.zeros_like(self.owned)
            self.holds = False

    # ---------------------------------------------------------------- the same state, scalar

    def _load(self, rows: NDArray[np.intp], fresh: bool) -> None:
        """Take over these robots' state from their scalar detectors and streams (``fresh``: nobody else's held)."""
        detectors, streams = self._detectors, self._streams
        longest = max((len(streams[i].recent_stale) for i in rows.tolist()), default=0)
        if fresh:
            cap = longest + 2  # grown by step() as needed
            self.win_t, self.win_stale = np.zeros((len(streams), cap)), np.zeros((len(streams), cap), dtype=np.int64)
            self.win_head, self.win_len = np.zeros_like(self.win_head), np.zeros_like(self.win_len)
        while self.win_t.shape[1] < longest + 2:
            self._grow_windows()
        for i in rows.tolist():
            d, st = detectors[i], streams[i]
            self.g[i] = [d._cusum[c] for c in REFERENCE]
            self.settled[i], self.quiet[i] = d._settled, d._quiet
            self.last_k[i] = -1 if d._last_k is None else d._last_k
            self.missing[i] = d._missing
            values = list(d._nis)
            self.nis_count[i] = self.nis_len[i] = len(values)
            self.nis[i, : len(values)] = values
            if self.isum:
                sums = [d._sums[c] for c in ISUM]
                held = [list(acc._values) for acc in sums]
                self.sum_count[i] = len(held[0])
                for c, (acc, vals) in enumerate(zip(sums, held, strict=True)):
                    self.sums[i, : len(vals), c] = vals
                    self.sum_total[i, c] = acc.total
                    self.up[i, c], self.down[i, c] = d._sides[ISUM[c]]
            self.first_t[i] = math.nan if st.first_t is None else st.first_t
            self.quiet_since[i] = math.nan if st.quiet_since is None else st.quiet_since
            recent = list(st.recent_stale)
            self.win_head[i], self.win_len[i] = 0, len(recent)
            self.win_t[i, : len(recent)] = [t for t, _ in recent]
            self.win_stale[i, : len(recent)] = [v for _, v in recent]
            self.stale_sum[i] = st.stale_sum

    def _store(self, rows: NDArray[np.intp]) -> None:
        """Write these robots' state into their scalar detectors and streams (every alarm is off: a committed
        step's)."""
        detectors, streams = self._detectors, self._streams
        w, nw = self.settings.isum_window, self.settings.nis_window
        cap = self.win_t.shape[1]
        for i in rows.tolist():
            d, st = detectors[i], streams[i]
            for c, name in enumerate(REFERENCE):
                d._cusum[name] = float(self.g[i, c])
                d._cusum_alarm[name] = False
            d._settled, d._quiet = bool(self.settled[i]), int(self.quiet[i])
            d._last_k = None if self.last_k[i] < 0 else int(self.last_k[i])
            d._missing = int(self.missing[i])
            n, count = int(self.nis_len[i]), int(self.nis_count[i])
            d._nis.clear()
            d._nis.extend(float(self.nis[i, (count - n + j) % nw]) for j in range(n))
            if self.isum:
                count = int(self.sum_count[i])
                held = min(count, w)
                for c, name in enumerate(ISUM):
                    acc = WindowSum(w)
                    acc._values.extend(float(self.sums[i, (count - held + j) % w, c]) for j in range(held))
                    acc.total = float(self.sum_total[i, c])
                    d._sums[name] = acc
                    d._sides[name] = (float(self.up[i, c]), float(self.down[i, c]))
                    d._sum_alarm[name] = False
            st.first_t = None if math.isnan(self.first_t[i]) else float(self.first_t[i])
            st.quiet_since = None if math.isnan(self.quiet_since[i]) else float(self.quiet_since[i])
            head, n = int(self.win_head[i]), int(self.win_len[i])
            slots = [(head + j) % cap for j in range(n)]
            st.recent_stale = deque((float(self.win_t[i, j]), int(self.win_stale[i, j])) for j in slots)
            st.stale_sum = int(self.stale_sum[i])

    # ---------------------------------------------------------------- one step of every robot

    def step(self, k: int, t: float, cols: Columns, mine: NDArray[np.bool_] | None = None) -> bool:
        """Judge every robot's residual of step ``k`` (time ``t``); commit and return True if the step is quiet.

        Quiet: every reference residual finite, no robot late, no channel in alarm.
        Otherwise nothing changes and the step is the scalar path's to judge. ``mine``:
        judge only these robots (the others' rows are neither read for quiet nor written).
        """
        s = self.settings
        rows = self._rows if mine is None else self._rows[mine]
        every = np.ones(len(self._rows), dtype=bool) if mine is None else mine
        stale = cols.stale
        # Diagnoser._stale_mean: the window of the last late_window seconds, every step (the warm-up too).
        if np.any(self.win_len[rows] >= self.win_t.shape[1]):
            self._grow_windows()
        cap = self.win_t.shape[1]
        head, length = self.win_head, np.where(every, self.win_len + 1, self.win_len)
        slot = (head + self.win_len) % cap
        undo = [_Undo(self.win_t, (rows, slot[rows])), _Undo(self.win_stale, (rows, slot[rows]))]
        self.win_t[rows, slot[rows]], self.win_stale[rows, slot[rows]] = t, stale[rows]
        stale_sum = np.where(every, self.stale_sum + stale, self.stale_sum)
        first_t = np.where(np.isnan(self.first_t) & every, t, self.first_t)
        while True:
            old = (self.win_t[self._rows, head] <= t - s.late_window) & (length > 0) & every
            if not old.any():
                break
            stale_sum = stale_sum - np.where(old, self.win_stale[self._rows, head], 0)
            head = np.where(old, (head + 1) % cap, head)
            length = length - old
        mean_stale = np.where(t - first_t >= s.late_window, stale_sum / np.maximum(length, 1), 0.0)
        committed: dict[str, NDArray[np.generic]] = {
            "win_head": head, "win_len": length, "stale_sum": stale_sum, "first_t": first_t,
        }  # fmt: skip
        lagging = cols.lag_ms > s.late_lag * 1e3
        if t < s.warmup:  # nothing is judged yet, but a step that started late is a timing condition already
            if (lagging & every).any():
                return _undone(undo)
            self._commit(committed, mine)
            return True
        # Diagnoser._track_lateness: a late robot opens a timing condition, for the scalar path.
        late = lagging | (stale > self.stale_max) | (mean_stale > self.stale_mean_max)
        z = np.abs(cols.ref - self.mean) / self.std
        if (late & every).any() or not np.isfinite(z[rows]).all():
            return _undone(undo)
        zmax = z.max(axis=1)
        calm = zmax < s.cusum_nu
        quiet_since = np.where(calm, np.where(np.isnan(self.quiet_since), t, self.quiet_since), math.nan)
        # RobotDetector.update, the cusum and isum detectors.
        settled, quiet = self.settled, self.quiet
        if self.isum:
            quiet = np.where(settled, quiet, np.where(calm, quiet + 1, 0))
            settled = settled | (quiet >= s.isum_window)
        g = np.maximum(0.0, np.minimum(self.g + z - s.cusum_nu, 2.0 * s.cusum_h))
        if self.isum:
            g = np.where(settled[:, None], g, self.g)
        alarm = bool((g[rows] >= s.cusum_h).any())
        # _nis_test: the dropout count, then the NIS summed over the window, oldest first (as sum() does).
        measured = cols.measured
        missing = np.where(measured, 0, np.where(stale > 0, self.missing, self.missing + 1))  # stale: held
        alarm |= bool((missing[rows] >= s.dropout).any())
        take = measured & np.isfinite(cols.nis) & every
        nw = s.nis_window
        where = (self._rows[take], self.nis_count[take] % nw)
        undo.append(_Undo(self.nis, where))
        self.nis[where] = cols.nis[take]
        nis_count = self.nis_count + take
        nis_len = np.minimum(self.nis_len + take, nw)
        order = (nis_count - nis_len)[:, None] + self._nis_cols
        held = np.where(self._nis_cols < nis_len[:, None], self.nis[self._rows[:, None], order % nw], 0.0)
        total = np.cumsum(held, axis=1)[:, -1]
        alarm |= bool(((nis_len == nw) & (total > self.nis_limit) & every).any())
        committed |= {
            "quiet_since": quiet_since, "g": g, "settled": settled, "quiet": quiet, "missing": missing,
            "nis_count": nis_count, "nis_len": nis_len, "last_k": np.full_like(self.last_k, k),
        }  # fmt: skip
        if self.isum:
            # _sum_test: each innovation component's window sum (restarted after a gap), then its two CUSUMs.
            w = s.isum_window
            gap = (self.last_k >= 0) & (self.last_k != k - 1)
            count = np.where(gap, 0, self.sum_count)
            sum_total = np.where(gap[:, None], 0.0, self.sum_total)
            v = np.where(np.isfinite(cols.innov), cols.innov, 0.0)
            slot = count % w
            sum_total = sum_total + v
            sum_total = np.where((count >= w)[:, None], sum_total - self.sums[self._rows, slot], sum_total)
            undo.append(_Undo(self.sums, (rows, slot[rows])))
            self.sums[rows, slot[rows]] = v[rows]
            count = count + 1
            full = (count >= w)[:, None]
            zs = (sum_total - self.sum_mean) / self.sum_std
            up = np.maximum(0.0, np.minimum(self.up + zs - s.isum_nu, 2.0 * s.isum_h))
            down = np.maximum(0.0, np.minimum(self.down - zs - s.isum_nu, 2.0 * s.isum_h))
            up, down = np.where(full, up, self.up), np.where(full, down, self.down)
            alarm |= bool((full & ((up >= s.isum_h) | (down >= s.isum_h)))[rows].any())
            committed |= {"sum_count": count, "sum_total": sum_total, "up": up, "down": down}
        if alarm:
            return _undone(undo)
        self._commit(committed, mine)
        return True

    def _grow_windows(self) -> None:
        """Twice the staleness windows' room, oldest sample first (until their length settles)."""
        cap = self.win_t.shape[1]
        order = (self.win_head[:, None] + np.arange(cap)) % cap
        rows = self._rows[:, None]
        self.win_t = np.concatenate([self.win_t[rows, order], np.zeros_like(self.win_t)], axis=1)
        self.win_stale = np.concatenate([self.win_stale[rows, order], np.zeros_like(self.win_stale)], axis=1)
        self.win_head = np.zeros_like(self.win_head)

    def _commit(self, values: dict[str, NDArray[np.generic]], mine: NDArray[np.bool_] | None) -> None:
        """The step's new state, for every robot or only those of ``mine`` (the others' stays)."""
        for name, value in values.items():
            if mine is not None:
                value = np.where(mine.reshape(-1, *([1] * (value.ndim - 1))), value, getattr(self, name))
            setattr(self, name, value)


class _Undo:
    """The values at ``where`` in ``array`` before a step wrote there, to put back if it is not committed."""

    def __init__(self, array: NDArray[np.generic], where: tuple[NDArray[np.intp], ...]) -> None:
        self.array, self.where, self.values = array, where, array[where].copy()

    def restore(self) -> None:
        self.array[self.where] = self.values


def _undone(undo: list[_Undo]) -> bool:
    """Put back what a step wrote (latest first); False, the step's verdict."""
    for u in reversed(undo):
        u.restore()
    return False
