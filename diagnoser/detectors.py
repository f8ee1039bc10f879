"""Residual evaluation: per robot, turn each residual sample into channel alarms.

Five detectors, selected by ``[diagnoser] detector``:

``paper``
    The paper's literal rule: a channel is in alarm on every sample where
    ``|r - mean| > 3 std``. At 100 Hz this raises false alarms on fault-free runs
    (measured in ``benchmarks/false_alarms.py``); it is kept for comparison.
``persistence``
    The same band, but a channel alarms only after ``persistence`` consecutive
    samples beyond it.
``cusum``
    Reference residuals: a two-sided CUSUM of the excess beyond ``cusum_nu``
    sigmas, ``g = max(0, g + |z| - nu)`` with ``z = (r - mean) / std``, alarm at
    ``g >= cusum_h`` (defaults nu = 4, h = 80). Innovations: chi-square test on the NIS summed over the last
    ``nis_window`` samples (``2 n`` degrees of freedom, false-alarm probability
    ``nis_alpha``), plus ``dropout`` consecutive missing measurements.
``isum`` (default)
    ``cusum``'s channels, plus ``isum_x`` and ``isum_y``. The reference CUSUMs
    start once the robot has settled from its start (every reference channel
    under ``cusum_nu`` sigma for ``isum_window`` samples in a row after the warm-up:
    at the end of the paper chain the start transient can outlast the 5 s warm-up).
    The sums: each innovation component
    summed over the last ``isum_window`` samples, ``z = (sum - mean) / std`` with the
    sum's calibrated band, and two one-sided CUSUMs on it, ``g+ = max(0, g+ + z - nu)``
    and ``g- = max(0, g- - z - nu)``, alarm at ``isum_h`` (defaults 100 samples,
    nu = 3, h = 20). The channel reports which side crossed (``direction``): a
    sensor bias that starts gives one side, the same bias ending gives the other.
``glr``
    ``isum``'s channels, plus ``glr``: the likelihood ratio of a sensor offset's
    response on the whitened innovations, maximised over its onset in the last
    ``glr_window`` samples, its size and its axis (``fdi.diagnoser.glr``). Raised at
    ``glr_h`` nats (default 20), held while above half of that; ``direction`` is the
    offset's sign. The thresholds file must hold each robot's model (calibration
    makes them when the scenario's detector is ``glr``).

Notes
-----
The filter's Q (1e-4 per step) is a hundred times the plant's process noise, so
its innovations are anti-correlated (lag-1 autocorrelation -0.19): a sum of 100 has
a standard deviation of 0.044 m where white innovations would give 0.22 m. A 0.1 m
bias step adds 0.23 m (5.3 sigma of the sum) within 10 samples, and an actuator
fault a steady drift, so the sum sees both far above its noise, while the NIS
(which squares each sample) does not. On 400 fault-free batch runs (8.3
robot-hours) the largest ``isum`` CUSUM statistic was 7.9 against h = 20
(``benchmarks/innovation_sums.py`` measures all of these); ``fdi compare`` finds
0.1 m offsets on m, s1 and s2 within 1 s in 97-98 % of runs.

Fault-free reference residuals of the paper scenario are strongly correlated
(lag-1 s autocorrelation ~0.4) and reach 5 sigma; a per-sample rule cannot be
quiet on them. Measured over 60 fault-free seeds (180 robot-runs), the largest
CUSUM statistic was 159 with nu = 3 but 3.5 with nu = 4. Over 100 robot-hours of
batch runs, though, h = 40 raised 4 false alarms (mid-run tails of the reference
residuals), h = 60 two and h = 80 none, while a 0.5 m offset (~20-25 sigma) still
trips it in 3-5 samples (s1's median delay 0.17 s at h = 40, 0.22 s at h = 80). The
innovation sums find the small faults now, so h = 80 is the default.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from fdi.base.scenario import DiagnoserSettings
from fdi.diagnoser import chi2
from fdi.diagnoser.channels import GLR, INNOVATION, ISUM, NIS, REFERENCE, WindowSum, values
from fdi.diagnoser.glr import GlrState
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import Residual

#: The detectors with the innovation sums (``glr`` is ``isum`` and its own test).
SUMMED = ("isum", "glr")


@dataclass(frozen=True, slots=True)
class ChannelState:
    """Whether a channel is in alarm after a sample, and the statistic it used."""

    channel: str
    alarm: bool
    statistic: float
    #: For a one-sided pair of tests (``isum_*``): +1 or -1 for the side at or above its level, else 0.
    direction: int = 0


class RobotDetector:
    """Channel alarms of one robot, sample by sample."""

    def __init__(self, robot: str, thresholds: Thresholds, settings: DiagnoserSettings) -> None:
        self.robot = robot
        self.settings = settings
        self.kind = settings.detector
        summed = ISUM if self.kind in SUMMED else ()
        if summed:
            thresholds.check_isum(settings.isum_window)
        #: The ``glr`` test of this robot (``fdi.diagnoser.glr``), and whether its alarm is on.
        self._glr = GlrState([thresholds.glr_model(robot, settings.glr_window)], 1) if self.kind == "glr" else None
        self._glr_alarm = (False, 0)
        self.bands = {c: thresholds.band(robot, c) for c in (*REFERENCE, *INNOVATION, NIS, *summed)}
        self._run: dict[str, int] = dict.fromkeys(REFERENCE + INNOVATION, 0)
        self._cusum: dict[str, float] = dict.fromkeys(REFERENCE, 0.0)
        self._cusum_alarm: dict[str, bool] = dict.fromkeys(REFERENCE, False)
        self._nis: deque[float] = deque(maxlen=settings.nis_window)
        self._nis_limit = chi2.quantile(1.0 - settings.nis_alpha, 2 * settings.nis_window)
        self._missing = 0
        self._sums = {c: WindowSum(settings.isum_window) for c in summed}
        self._sides = {c: (0.0, 0.0) for c in summed}
        self._sum_alarm = dict.fromkeys(summed, False)
        self._settled = False
        self._quiet = 0
        #: The step of the previous sample judged: a gap (steps lost, or refused) restarts the window sums.
        self._last_k: int | None = None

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
        if self._last_k is not None and msg.k != self._last_k + 1:
            self._restart_sums()
        self._last_k = msg.k
        if self.kind in ("cusum", *SUMMED):
            if self.kind in SUMMED and not self._settled and refs:
                # The reference CUSUMs start once the robot has settled from its start: every channel under
                # nu for isum_window samples in a row.
                self._quiet = self._quiet + 1 if self.reference_z(msg) < s.cusum_nu else 0
                self._settled = self._quiet >= s.isum_window
                if self._settled and self._glr is not None:
                    self._glr.restart()  # what came before, the start's transient, is no onset
            for c in refs:
                if self.kind in SUMMED and not self._settled:
                    out.append(ChannelState(c, False, 0.0))
                    continue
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
            for c, component in zip(ISUM, INNOVATION, strict=True) if self.kind in SUMMED else ():
                out.append(self._sum_test(c, vals[component]))
            if self._glr is not None:
                out.append(self._glr_test(msg, judged=self._settled))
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

    def _restart_sums(self) -> None:
        """Start every window sum afresh: its band is that of consecutive samples.

        The innovations are anti-correlated, so a sum over samples with gaps between
        them (a batch lost on the way, or refused) varies several times more than the
        calibrated sum of consecutive ones: judged against that band, it would alarm
        on a fault-free robot. The one-sided statistics keep what they hold.
        """
        for c in self._sums:
            self._sums[c] = WindowSum(self.settings.isum_window)
        if self._glr is not None:
            self._glr.restart()

    def _glr_test(self, msg: Residual, judged: bool) -> ChannelState:
        """The ``glr`` statistic of this sample: raised at ``glr_h``, held while it stays above half of that.

        Not ``judged`` (the robot has not settled from its start): 0, as the reference CUSUMs.
        """
        assert self._glr is not None
        stat, sign = self._glr.push(np.asarray(msg.innov, dtype=float).reshape(1, 1, 2), signed=True)
        assert sign is not None
        g, direction = (float(stat[0, 0]), int(sign[0, 0])) if judged else (0.0, 0)
        h = self.settings.glr_h
        on, side = self._glr_alarm
        if g >= h and not on:
            on, side = True, direction
        elif on and g < h / 2:
            on, side = False, 0
        self._glr_alarm = (on, side)
        return ChannelState(GLR, on, g, side if g >= h else 0)

    def _sum_test(self, channel: str, innovation: float) -> ChannelState:
        """The two one-sided CUSUMs on one innovation component's window sum."""
        acc = self._sums[channel]
        total = acc.push(innovation)
        if not acc.full:
            return ChannelState(channel, False, 0.0)
        s = self.settings
        band = self.bands[channel]
        z = (total - band.mean) / band.std
        up, down = self._sides[channel]
        up = max(0.0, min(up + z - s.isum_nu, 2.0 * s.isum_h))
        down = max(0.0, min(down - z - s.isum_nu, 2.0 * s.isum_h))
        self._sides[channel] = (up, down)
        direction = 1 if up >= s.isum_h else -1 if down >= s.isum_h else 0
        # Raised at h on either side, held until both have drained back to zero.
        alarm = direction != 0 or (self._sum_alarm[channel] and (up > 0.0 or down > 0.0))
        self._sum_alarm[channel] = alarm
        return ChannelState(channel, alarm, max(up, down), direction)

    def _dropout(self, msg: Residual) -> ChannelState:
        if msg.measured:
            self._missing = 0
        elif not msg.stale:  # a step held on stale data (a measurement too old to use) is timing, not a dropout
            self._missing += 1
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
