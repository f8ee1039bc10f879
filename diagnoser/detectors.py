"""Residual evaluation: per robot, turn each residual sample into channel alarms.

Three detectors, selected by ``[diagnoser] detector``:

``paper``
    The paper's literal rule: a channel is in alarm on every sample where
    ``|r - mean| > 3 std``. At 100 Hz this raises false alarms on fault-free runs
    (measured in ``benchmarks/false_alarms.py``); it is kept for comparison.
``persistence``
    The same band, but a channel alarms only after ``persistence`` consecutive
    samples beyond it.
``cusum`` (default)
    Reference residuals: a two-sided CUSUM of the excess beyond ``cusum_nu``
    sigmas, ``g = max(0, g + |z| - nu)`` with ``z = (r - mean) / std``, alarm at
    ``g >= cusum_h`` (defaults nu = 4, h = 40). Innovations: chi-square test on the NIS summed over the last
    ``nis_window`` samples (``2 n`` degrees of freedom, false-alarm probability
    ``nis_alpha``), plus ``dropout`` consecutive missing measurements.

Notes
-----
Fault-free reference residuals of the paper scenario are strongly correlated
(lag-1 s autocorrelation ~0.4) and reach 5 sigma; a per-sample rule cannot be
quiet on them. Measured over 60 fault-free seeds (180 robot-runs), the largest
CUSUM statistic was 159 with nu = 3 but 3.5 with nu = 4, so nu = 4, h = 40 leaves
a tenfold margin, while a 0.5 m offset (~20-25 sigma) trips it in 2-4 samples.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from fdi.base.scenario import DiagnoserSettings
from fdi.diagnoser import chi2
from fdi.diagnoser.channels import INNOVATION, NIS, REFERENCE, values
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import Residual


@dataclass(frozen=True, slots=True)
class ChannelState:
    """Whether a channel is in alarm after a sample, and the statistic it used."""

    channel: str
    alarm: bool
    statistic: float


class RobotDetector:
    """Channel alarms of one robot, sample by sample."""

    def __init__(self, robot: str, thresholds: Thresholds, settings: DiagnoserSettings) -> None:
        self.robot = robot
        self.settings = settings
        self.bands = {c: thresholds.band(robot, c) for c in (*REFERENCE, *INNOVATION, NIS)}
        self.kind = settings.detector
        self._run: dict[str, int] = dict.fromkeys(REFERENCE + INNOVATION, 0)
        self._cusum: dict[str, float] = dict.fromkeys(REFERENCE, 0.0)
        self._cusum_alarm: dict[str, bool] = dict.fromkeys(REFERENCE, False)
        self._nis: deque[float] = deque(maxlen=settings.nis_window)
        self._nis_limit = chi2.quantile(1.0 - settings.nis_alpha, 2 * settings.nis_window)
        self._missing = 0

    def reset_reference(self) -> None:
        """Forget what the reference channels accumulated (after a stretch they were not judged)."""
        for c in REFERENCE:
            self._run[c] = 0
            self._cusum[c] = 0.0
            self._cusum_alarm[c] = False

    def reference_z(self, msg: Residual) -> float:
        """The largest ``|r - mean| / std`` over the reference channels of one sample."""
        vals = values(msg)
        return max(abs(vals[c] - self.bands[c].mean) / self.bands[c].std for c in REFERENCE)

    def update(self, msg: Residual, reference: bool = True) -> list[ChannelState]:
        """Evaluate one sample; return the state of every channel judged.

        With ``reference=False`` the reference channels are neither judged nor
        accumulated (their inputs were stale); the innovation channels are.
        """
        vals = values(msg)
        s = self.settings
        out: list[ChannelState] = []
        refs = REFERENCE if reference else ()
        if self.kind == "cusum":
            for c in refs:
                z = abs(vals[c] - self.bands[c].mean) / self.bands[c].std
                if not math.isfinite(z):
                    # No evidence either way: hold what was accumulated (max(0, nan) would reset it).
                    out.append(ChannelState(c, self._cusum_alarm[c], self._cusum[c]))
                    continue
                g = min(self._cusum[c] + z - s.cusum_nu, 2.0 * s.cusum_h)
                g = max(0.0, g)
                self._cusum[c] = g
                # Raised at h, held until the excess has drained back to zero.
                alarm = g >= s.cusum_h or (self._cusum_alarm[c] and g > 0.0)
                self._cusum_alarm[c] = alarm
                out.append(ChannelState(c, alarm, g))
            out.append(self._nis_test(msg))
            return out
        for c in (*refs, *INNOVATION):
            v = vals[c]
            need = 1 if self.kind == "paper" else s.persistence
            if not math.isfinite(v) and c in REFERENCE:
                # A reference residual is always computed: a non-finite one is no sample, not a quiet one.
                out.append(ChannelState(c, self._run[c] >= need, math.nan))
                continue
            beyond = math.isfinite(v) and abs(v - self.bands[c].mean) > s.sigma * self.bands[c].std
            self._run[c] = self._run[c] + 1 if beyond else 0
            out.append(ChannelState(c, self._run[c] >= need, abs(v - self.bands[c].mean) / self.bands[c].std))
        out.append(self._dropout(msg))
        return out

    def _dropout(self, msg: Residual) -> ChannelState:
        self._missing = 0 if msg.measured else self._missing + 1
        return ChannelState("dropout", self._missing >= self.settings.dropout, float(self._missing))

    def _nis_test(self, msg: Residual) -> ChannelState:
        drop = self._dropout(msg)
        if drop.alarm:
            return ChannelState(NIS, True, math.inf)
        if msg.measured and math.isfinite(msg.nis):
            self._nis.append(msg.nis)
        total = sum(self._nis)
        full = len(self._nis) == self._nis.maxlen
        return ChannelState(NIS, full and total > self._nis_limit, total)
