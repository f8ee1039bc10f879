"""Measured statistics the services report: link latency, and the timing of a robot's ticks."""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

import numpy as np


@dataclass(slots=True)
class LatencyStats:
    """Samples of ``transport`` (receive wall time - send wall time, s) and ``emulated`` (s)."""

    transport: list[float] = field(default_factory=list)
    emulated: list[float] = field(default_factory=list)

    def add(self, transport: float, emulated: float) -> None:
        self.transport.append(transport)
        self.emulated.append(emulated)

    def summary(self) -> dict[str, float | int]:
        """Percentiles in milliseconds; ``total`` = transport + emulated per message."""
        if not self.transport:
            return {"n": 0}
        tr = np.asarray(self.transport) * 1e3
        em = np.asarray(self.emulated) * 1e3
        tot = tr + em
        return {
            "n": int(tr.size),
            "transport_p50_ms": round(float(np.percentile(tr, 50)), 4),
            "transport_p99_ms": round(float(np.percentile(tr, 99)), 4),
            "emulated_mean_ms": round(float(em.mean()), 4),
            "p50": round(float(np.percentile(tot, 50)), 4),
            "p99": round(float(np.percentile(tot, 99)), 4),
        }


@dataclass(slots=True)
class TickStats:
    """How late a robot's ticks ran and how stale their inputs were.

    A tick is *late* when its step started more than one tick period after its
    scheduled wall time (it ran after the next tick was already due). One float
    and one small int per tick are kept: 12 bytes, 36 kB for a 30 s run at 100 Hz.

    Parameters
    ----------
    period : the wall-clock tick period ``Te / speed`` (s).
    """

    period: float
    lags: array[float] = field(default_factory=lambda: array("d"))
    stales: array[int] = field(default_factory=lambda: array("i"))
    late: int = 0

    def add(self, lag: float, stale: int) -> None:
        """One tick that started ``lag`` seconds after its schedule with inputs ``stale`` steps old."""
        self.lags.append(lag)
        self.stales.append(stale)
        if lag > self.period:
            self.late += 1

    def summary(self) -> dict[str, float | int]:
        """``ticks``, ``late_ticks``, lag percentiles (ms) and staleness (steps)."""
        n = len(self.lags)
        if n == 0:
            return {"ticks": 0, "late_ticks": 0}
        lag = np.frombuffer(self.lags, dtype=np.float64) * 1e3
        stale = np.frombuffer(self.stales, dtype=np.int32)
        return {
            "ticks": n,
            "late_ticks": self.late,
            "lag_ms_p50": round(float(np.percentile(lag, 50)), 3),
            "lag_ms_p99": round(float(np.percentile(lag, 99)), 3),
            "lag_ms_max": round(float(lag.max()), 3),
            "stale_ticks": int(np.count_nonzero(stale)),
            "stale_max": int(stale.max()),
        }
