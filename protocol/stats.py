"""Measured statistics the services report: link latency, and the timing of a robot's ticks.

Both are bounded: a service that runs for hours keeps a fixed-size histogram,
not a list of samples (a list grew the diagnoser by about 24 KB/s at 100 Hz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["FleetTicks", "LatencyStats", "LogHistogram", "TickStats"]


class LogHistogram:
    """Counts of positive values in log-spaced bins: fixed memory, percentiles within 1.2 %.

    Bins are ``BINS_PER_DECADE`` to a decade from ``lo`` to ``hi``; a value below
    ``lo`` (zero included) counts in the first bin, one above ``hi`` in the last.
    A percentile is read as the geometric middle of its bin, so it is within half
    a bin (1.16 %) of the exact one for values inside the range. The exact
    minimum, maximum, sum and count are kept besides.
    """

    BINS_PER_DECADE = 100

    def __init__(self, lo: float = 1e-6, hi: float = 1e3) -> None:
        self.lo = lo
        self._log_lo = math.log10(lo)
        self.n_bins = math.ceil((math.log10(hi) - self._log_lo) * self.BINS_PER_DECADE) + 1
        self.counts = np.zeros(self.n_bins, dtype=np.int64)
        self.n = 0
        self.total = 0.0
        self.max = -math.inf
        self.min = math.inf

    def _bin(self, value: float) -> int:
        if not value > self.lo:  # zero, negative and NaN go in the first bin
            return 0
        b = int((math.log10(value) - self._log_lo) * self.BINS_PER_DECADE) + 1
        return min(b, self.n_bins - 1)

    def add(self, value: float, count: int = 1) -> None:
        """``count`` values equal to ``value``."""
        self.counts[self._bin(value)] += count
        self.n += count
        self.total += value * count
        self.max = max(self.max, value)
        self.min = min(self.min, value)

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0-100), clamped to the exact minimum and maximum."""
        if self.n == 0:
            return math.nan
        if q <= 0 or q >= 100:
            return self.min if q <= 0 else self.max
        rank = q / 100.0 * (self.n - 1)
        b = int(np.searchsorted(np.cumsum(self.counts), rank + 1, side="left"))
        if b == 0:
            return self.min  # at most lo: the exact minimum is as good as any
        value = 10 ** (self._log_lo + (b - 0.5) / self.BINS_PER_DECADE)
        return min(max(value, self.min), self.max)


@dataclass(slots=True)
class LatencyStats:
    """``transport`` (receive wall time - send wall time, s) and ``emulated`` (s) per message, binned."""

    transport: LogHistogram = field(default_factory=LogHistogram)
    total: LogHistogram = field(default_factory=LogHistogram)
    emulated_sum: float = 0.0

    def add(self, transport: float, emulated: float, count: int = 1) -> None:
        """``count`` messages with these latencies (the steps of one batch arrive together)."""
        self.transport.add(transport, count)
        self.total.add(transport + emulated, count)
        self.emulated_sum += emulated * count

    def summary(self) -> dict[str, float | int]:
        """Percentiles in milliseconds; ``p50``/``p99`` are of transport + emulated per message."""
        n = self.transport.n
        if n == 0:
            return {"n": 0}
        return {
            "n": n,
            "transport_p50_ms": round(self.transport.percentile(50) * 1e3, 4),
            "transport_p99_ms": round(self.transport.percentile(99) * 1e3, 4),
            "emulated_mean_ms": round(self.emulated_sum / n * 1e3, 4),
            "p50": round(self.total.percentile(50) * 1e3, 4),
            "p99": round(self.total.percentile(99) * 1e3, 4),
        }


@dataclass(slots=True)
class TickStats:
    """How late a robot's ticks ran and how stale their inputs were, in fixed memory.

    A tick is *late* when its step started more than one tick period after its
    scheduled wall time (it ran after the next tick was already due).

    Parameters
    ----------
    period : the wall-clock tick period ``Te / speed`` (s).
    """

    period: float
    lags: LogHistogram = field(default_factory=LogHistogram)
    late: int = 0
    stale_ticks: int = 0
    stale_max: int = 0

    def add(self, lag: float, stale: int) -> None:
        """One tick that started ``lag`` seconds after its schedule with inputs ``stale`` steps old."""
        self.lags.add(lag)
        if lag > self.period:
            self.late += 1
        if stale:
            self.stale_ticks += 1
            self.stale_max = max(self.stale_max, stale)

    def summary(self) -> dict[str, float | int]:
        """``ticks``, ``late_ticks``, lag percentiles (ms) and staleness (steps)."""
        n = self.lags.n
        if n == 0:
            return {"ticks": 0, "late_ticks": 0}
        return {
            "ticks": n,
            "late_ticks": self.late,
            "lag_ms_p50": round(self.lags.percentile(50) * 1e3, 3),
            "lag_ms_p99": round(self.lags.percentile(99) * 1e3, 3),
            "lag_ms_max": round(self.lags.max * 1e3, 3),
            "stale_ticks": self.stale_ticks,
            "stale_max": self.stale_max,
        }


class FleetTicks:
    """:class:`TickStats` of ``n`` robots that tick together (a robot host), added over arrays.

    A host's robots start each step at the same lag; the robots that stepped are
    counted at once, each in its own row, so :meth:`of` is what robot ``i``'s own
    :class:`TickStats` would hold (``tests/test_stats.py``).
    """

    def __init__(self, period: float, n: int) -> None:
        self.period = period
        self._shape = LogHistogram()
        self.counts = np.zeros((n, self._shape.n_bins), dtype=np.int64)
        self.n = np.zeros(n, dtype=np.int64)
        self.total = np.zeros(n)
        self.max = np.full(n, -math.inf)
        self.min = np.full(n, math.inf)
        self.late = np.zeros(n, dtype=np.int64)
        self.stale_ticks = np.zeros(n, dtype=np.int64)
        self.stale_max = np.zeros(n, dtype=np.int64)

    def add(self, rows: np.ndarray, lag: float, stale: np.ndarray) -> None:
        """One tick of the robots ``rows``, which started ``lag`` s late, their inputs ``stale[rows]`` steps old."""
        self.counts[rows, self._shape._bin(lag)] += 1
        self.n[rows] += 1
        self.total[rows] += lag
        self.max[rows] = np.maximum(self.max[rows], lag)
        self.min[rows] = np.minimum(self.min[rows], lag)
        if lag > self.period:
            self.late[rows] += 1
        s = stale[rows]
        self.stale_ticks[rows] += s > 0
        self.stale_max[rows] = np.maximum(self.stale_max[rows], s)

    def of(self, i: int) -> TickStats:
        """Robot ``i``'s ticks, as its own :class:`TickStats`."""
        lags = LogHistogram()
        lags.counts = self.counts[i].copy()
        lags.n, lags.total = int(self.n[i]), float(self.total[i])
        lags.max, lags.min = float(self.max[i]), float(self.min[i])
        return TickStats(self.period, lags, int(self.late[i]), int(self.stale_ticks[i]), int(self.stale_max[i]))
