"""Latency statistics of one link: real transport time and emulated delay, per message."""

from __future__ import annotations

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
