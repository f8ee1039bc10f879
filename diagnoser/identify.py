"""Identification: what failed in an isolated robot, how, since when and how big.

Isolation names the robot; this names its fault: the kind (``offset``, ``drift``, ``stuck``,
``noise``, ``dropout``, ``actuator_bias``, ``actuator_loss``), the target (``x``, ``y``, ``a``,
``omega``), the onset, and the size with a 95 % interval, or ``unidentified`` when no shape fits.

**Why a bank of signatures.** A sensor and an actuator fault of one robot fire the same residual
families, so which channels fire cannot tell them apart; their shapes over time can. A 0.1 m
offset in x moves the innovation by 0.1 m at once, and the filter absorbs it within 10 steps,
while the estimate, and so the reference residual, holds the step for half a second. A
0.1 m/s^2 acceleration bias moves the innovation by 2 mm only, but the reference residual grows
into a parabola (0.2 m after 4 s). Each fault direction ``d`` has a *signature*: how the robot's
six residual channels (innovation x, y; reference x, y, theta, v) change ``n`` steps after the
onset, per unit of the fault. The response is linear (paired runs with the same noise differ by
the fault's response exactly), so it is measured at calibration (:func:`measure`), once per
robot: one batch of paired runs, every robot and direction probed in a run of its own, at three
onsets a third of the path's period apart (the heading the fault meets moves its response a
little), averaged.

**The fit** (Willsky and Jones' GLR with the noise taken white per channel). For every onset
``k0`` from :data:`BACK_S` before the first alarm to the alarm, and every direction, the
weighted least squares size ``b = S / F`` with ``S = sum g'y``, ``F = sum g'g`` from ``k0`` to
one window after the earliest onset (the same data for every onset: with a window of its own, a
later onset would reach further into a growing response and win for it; channels scaled by their
fault-free spread), and the energy it explains, ``S^2 / F``. The largest wins: kind, target,
onset and size at once. Four directions are not fixed shapes but the robot's own motion driven
through a fixed one: a ``stuck`` sensor is an offset that cancels the motion since the onset
(the offset's impulse response driven by minus the nominal motion), an ``actuator_loss`` a bias
of minus the command (the bias's impulse response driven by the command the robot made, which each
residual carries; ``fdi.diagnoser.drives``). The
residuals are not white, so the size's spread is not ``1 / sqrt(F)``: calibration measures the
fit on fault-free stretches, and the interval is ``b +- 1.96 kappa / sqrt(F)`` with ``kappa``
the measured spread over the white one.

Before the bank: ``dropout`` when most steps since the onset carried no measurement, ``noise``
when an innovation's variance is :data:`NOISE_RATIO` times its fault-free one and the bank
explains little of it (its size from the variance: the extra noise passes through the offset's
impulse response). After it: ``unidentified`` when the best fit explains less than
:data:`EXPLAINED` of the energy above the fault-free level, or its size is within its interval of
0: a shape the bank does not know is never given a confident wrong name.

The maths is in arrays over every onset and direction at once (:func:`fit_bank`), the same for
the simulator, ``fdi up`` at one process per robot or in hosts, and ``fdi mc``: they all feed
the diagnoser core (``fdi.diagnoser.decision``), which holds an :class:`Identifier`.
"""

from __future__ import annotations

import base64
import binascii
import copy
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fdi.base.path import Sinusoid
from fdi.base.scenario import Scenario
from fdi.diagnoser.drives import drives, nominal
from fdi.diagnoser.glr import checked_arrays
from fdi.errors import ThresholdsError
from fdi.protocol.messages import Event

__all__ = [
    "BACK_S", "DIRECTIONS", "EXPLAINED", "IDENTIFY_S", "NOISE_RATIO", "Answer", "Identifications", "Identifier",
    "Signatures", "answer_event", "fit_bank", "window_steps",
]  # fmt: skip

Array = NDArray[np.float64]
Steps = NDArray[np.int64]

#: Fixed shapes (kind, target), each measured at calibration; then the shapes driven by the robot's motion.
FIXED = (("offset", "x"), ("offset", "y"), ("drift", "x"), ("drift", "y"),
         ("actuator_bias", "omega"), ("actuator_bias", "a"))  # fmt: skip
DRIVEN = (("stuck", "x"), ("stuck", "y"), ("actuator_loss", "omega"), ("actuator_loss", "a"))
DIRECTIONS = FIXED + DRIVEN
#: Onsets a period of the path apart at which each fixed shape is measured.
PHASES = 8
#: The size of each fixed probe at calibration: m, m/s, rad/s and m/s^2 (small: the response is linear).
PROBES = (0.1, 0.1, 0.05, 0.05, 0.1, 0.1)
#: How long after the onset the signature is measured and fitted (s).
IDENTIFY_S = 3.0
#: How far before the first alarm the onset is looked for (s). Every onset is fitted on the same data, to one
#: window after the earliest, so this leaves ``IDENTIFY_S - BACK_S`` of data after the alarm to the latest onset.
BACK_S = 1.5
#: Onsets tried, every this many steps.
ONSET_STRIDE = 4
#: The share of the energy above the fault-free level the best fit must explain to name a fault.
EXPLAINED = 0.5
#: A direction competes on the energy it explains once its size is this many squared spreads from 0 (5 sigma).
SIGNIFICANT_Z2 = 25.0
#: An innovation's variance over its fault-free one from which an unexplained change is ``noise``.
NOISE_RATIO = 3.0
#: An isolated robot is first fitted this long after its isolation, then every :data:`EVERY_S` while its window fills.
FIRST_S = 0.5
EVERY_S = 0.5
#: A driven shape's size must be within this of its own: 1 for a stuck sensor (a loss: in (0, 1 + a tenth of it)).
STUCK_SIZE_TOL = 0.5
#: A reading that spreads over less than this share of the robot's motion (at least STUCK_MOVE m, over
#: STUCK_STEPS steps at least) since the onset is ``stuck``.
STUCK_SHARE = 0.1
STUCK_MOVE = 0.3
STUCK_STEPS = 30
#: The share of steps without a measurement, since the onset, that is a ``dropout``.
DROPOUT_SHARE = 0.5
Z95 = 1.959964


def window_steps(te: float) -> int:
    """Steps a signature spans at step ``te`` (:data:`IDENTIFY_S`)."""
    return max(2, round(IDENTIFY_S / te))


@dataclass(frozen=True, eq=False)
class Signatures:
    """One robot's bank, from calibration: each fixed direction's response at each phase, the fault-free channels.

    The path repeats every ``period`` s, and with it the heading and speed a fault meets: an
    acceleration bias pushes along the heading, so its response at one phase of the path is not its
    response at another (their cosine similarity is 0.8 to 0.97 on the paper's path). The response is
    measured at :data:`PHASES` onsets spread over one period, and an onset is fitted with the nearest.
    """

    phases: Array  # (P,): the onsets' phases of the path (s)
    period: float  # the path's period (s; inf: one phase)
    response: Array  # (P, W, 6 channels, 6 fixed directions): the change per unit of each, n steps after the onset
    mean: Array  # (6,): the channels' fault-free mean
    scale: Array  # (6,): their fault-free spread
    kappa: Array  # (10,): each direction's measured size spread over the white-noise one

    @property
    def window(self) -> int:
        return int(self.response.shape[1])

    def phase_of(self, t: Array) -> NDArray[np.int64]:
        """The nearest measured phase of each onset time ``t``."""
        if not math.isfinite(self.period):
            return np.zeros(np.shape(t), dtype=np.int64)
        d = np.abs((np.asarray(t)[..., None] - self.phases) % self.period)
        return np.asarray(np.argmin(np.minimum(d, self.period - d), axis=-1), dtype=np.int64)

    def impulse(self) -> Array:
        """Each fixed direction's response to a unit pulse (the step response differenced): (P, W, 6, 6)."""
        return np.diff(self.response, axis=1, prepend=0.0)

    @functools.cached_property
    def pulse_spectra(self) -> NDArray[np.complex128]:
        """The spectra of the pulse responses the driven shapes go through (offsets x, y for a stuck sensor;
        biases omega, a for a loss), zero-padded to twice the window: (P, W + 1, 6, 4)."""
        through = self.impulse()[..., [0, 1, 4, 5]]
        spectra: NDArray[np.complex128] = np.fft.rfft(through, 2 * self.window, axis=1)
        return spectra

    def noise_gain(self) -> Array:
        """The innovation variance (x, y) one unit of extra sensor noise variance adds (the offset's pulse)."""
        h = self.impulse().mean(axis=0)
        return np.array([np.sum(h[:, 0, 0] ** 2), np.sum(h[:, 1, 1] ** 2)])

    def keep(self) -> Array:
        """``1 - K`` of x and y: the share of an offset's jump its innovation keeps a step on (the filter's gain)."""
        r = self.response.mean(axis=0)
        return np.array([r[1, c, c] / max(r[0, c, c], 1e-12) for c in (0, 1)])

    def as_dict(self) -> dict[str, Any]:
        """The bank as a thresholds file holds it: the responses as little-endian float32, base64 (a paper robot's
        are 130,000 numbers)."""
        packed = base64.b64encode(self.response.astype("<f4").tobytes()).decode("ascii")
        return {"phases": self.phases.tolist(), "period": self.period if math.isfinite(self.period) else None,
                "response": {"shape": list(self.response.shape), "float32": packed},
                "mean": self.mean.tolist(), "scale": self.scale.tolist(), "kappa": self.kappa.tolist()}  # fmt: skip

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str) -> Signatures:
        """A bank from a thresholds file's entry; ThresholdsError naming ``where`` if it is malformed."""
        try:
            packed = data["response"]
            shape = tuple(int(n) for n in packed["shape"])
            raw = base64.b64decode(packed["float32"], validate=True)
            response = np.frombuffer(raw, dtype="<f4").astype(float).reshape(shape)
            period = math.inf if data["period"] is None else float(data["period"])
        except (KeyError, TypeError, ValueError, binascii.Error) as e:
            raise ThresholdsError(f"{where}.response: expected its shape and base64 float32 data ({e!r})") from e
        shapes = {"phases": (None,), "mean": (6,), "scale": (6,), "kappa": (len(DIRECTIONS),)}
        arrays = checked_arrays(data, shapes, where)
        ok = len(shape) == 4 and shape[0] == len(arrays["phases"]) >= 1 and shape[1] >= 2 and shape[2:] == (6, 6)
        if not ok or not np.isfinite(response).all() or not period > 0:
            raise ThresholdsError(f"{where}: expected a response (phases, steps >= 2, 6, 6) and finite numbers")
        if (arrays["scale"] <= 0).any() or (arrays["kappa"] <= 0).any():
            raise ThresholdsError(f"{where}: expected positive spreads")
        return cls(arrays["phases"], period, response, arrays["mean"], arrays["scale"], arrays["kappa"])


def fit_bank(sig: Signatures, y: Array, valid: Array, k0s: Array, drive: Array, te: float) -> tuple[Array, Array]:
    """``S`` and ``F`` of every onset and direction: ``(L, 10)`` each.

    ``y`` ``(L, W, 6)``: each onset's window of residuals less their fault-free mean, over their
    spread (0 where ``valid`` is 0); ``k0s`` the onsets (steps) and ``drive`` ``(L, W, 4)`` the
    robot's nominal motion from each (:func:`drives`). Each onset is fitted with the shapes of the
    phase of the path nearest to it; a driven shape is its drive through the fixed shape's pulse
    response, a product of spectra.
    """
    phase = sig.phase_of(k0s * te)
    w = sig.window
    s, f = np.zeros((len(k0s), len(DIRECTIONS))), np.zeros((len(k0s), len(DIRECTIONS)))
    drive_spectrum = np.fft.rfft(drive, 2 * w, axis=1)  # (L, W + 1, 4)
    for p in np.unique(phase):
        rows = phase == p
        g = sig.response[p] / sig.scale[:, None]  # (W, 6, 6)
        s[rows, : len(FIXED)] = np.einsum("lnc,ncd->ld", y[rows], g)
        f[rows, : len(FIXED)] = np.einsum("lnc,ncd->ld", valid[rows], g * g)
        shaped = np.fft.irfft(sig.pulse_spectra[p][None] * drive_spectrum[rows][:, :, None, :], 2 * w, axis=1)
        gd = shaped[:, :w] / sig.scale[None, None, :, None]  # (l, W, 6, 4): each onset's driven shapes
        s[rows, len(FIXED) :] = np.einsum("lnc,lncd->ld", y[rows], gd)
        f[rows, len(FIXED) :] = np.einsum("lnc,lncd->ld", valid[rows], gd * gd)
    return s, f


@dataclass(frozen=True, slots=True)
class Answer:
    """What the bank says of one robot's fault: a kind and target, or ``unidentified`` (kind None)."""

    kind: str | None
    target: str
    onset: float
    size: tuple[float, float, float] | None  # magnitude, low, high (none for stuck and dropout)

    def same(self, other: Answer | None) -> bool:
        """Whether ``other`` says the same: kind and target, and a size within this one's interval."""
        if other is None or (other.kind, other.target) != (self.kind, self.target):
            return False
        return self.size is None or other.size is None or self.size[1] <= other.size[0] <= self.size[2]


class Identifier:
    """Each robot's recent residuals, and the bank's answer for a robot once it is isolated.

    Parameters
    ----------
    robots : the fleet, in order.
    signatures : each robot's bank (a robot without one is ``unidentified``).
    path, offsets, te : the fleet's path, each robot's formation offset, the step: the driven shapes' inputs
        (:func:`drives`).
    """

    def __init__(
        self,
        robots: tuple[str, ...],
        signatures: Mapping[str, Signatures],
        path: Sinusoid,
        offsets: Mapping[str, Sequence[float]],
        te: float,
    ) -> None:
        self.robots, self.signatures, self.path, self.offsets, self.te = robots, signatures, path, offsets, te
        self.window = max((b.window for b in signatures.values()), default=window_steps(te))
        self._back = round(BACK_S / te)
        self._h = self._back + round((IDENTIFY_S + 2.0) / te)  # to the last fit, IDENTIFY_S + 1 s after the alarm
        self._buf = np.full((len(robots), self._h, 6), np.nan)
        self._u = np.full((len(robots), self._h, 2), np.nan)  # each step's command (Residual.u)
        self._k = np.full((len(robots), self._h), -1, dtype=np.int64)

    @classmethod
    def of(cls, scenario: Scenario, signatures: Mapping[str, Signatures]) -> Identifier | None:
        """The identifier of ``scenario``'s fleet, or None without signatures (a fleet too big to calibrate them)."""
        if not signatures:
            return None
        offsets = {r.id: r.offset for r in scenario.robots}
        return cls(scenario.ids, signatures, scenario.path, offsets, scenario.te)

    @property
    def span(self) -> int:
        """Steps of residuals kept per robot: from :data:`BACK_S` before an alarm to a full window and 1 s after."""
        return self._h

    def reading(self, buf: Array, k: Steps, u: Array) -> Identifier:
        """This identifier over another ring of residuals: ``buf`` ``(R, span, 6)`` (innovation, then reference),
        the commands ``u`` ``(R, span, 2)`` and the steps ``k`` ``(R, span)``, slot ``step % span``, as
        :meth:`push_step` fills them (``fdi mc`` keeps one ring per run)."""
        other = copy.copy(self)
        other._buf, other._k, other._u = buf, k, u
        return other

    def push(
        self, i: int, k: int, innov: Sequence[float], ref: Sequence[float], u: Sequence[float] = (math.nan, math.nan)
    ) -> None:
        """Robot ``i``'s residuals of step ``k`` and the command it made (NaN: unknown)."""
        slot = k % self._h
        self._buf[i, slot, :2], self._buf[i, slot, 2:], self._u[i, slot] = innov, ref, u
        self._k[i, slot] = k

    def push_step(self, k: int, innov: Array, ref: Array, u: Array | None = None) -> None:
        """Every robot's residuals of step ``k`` at once: ``(R, 2)`` and ``(R, 4)``, and commands ``(R, 2)``."""
        slot = k % self._h
        self._buf[:, slot, :2], self._buf[:, slot, 2:] = innov, ref
        self._u[:, slot] = np.nan if u is None else u
        self._k[:, slot] = k

    def _windows(self, i: int, k0s: Steps, k_now: int) -> tuple[Array, Steps]:
        """Robot ``i``'s residuals from each onset: ``(L, W, 6)`` (NaN where missing) and the steps."""
        steps = k0s[:, None] + np.arange(self.window)[None, :]
        out = self._gather(self._buf, i, steps)
        out[steps > k_now] = np.nan
        return out, steps

    def _commands(self, i: int, k0s: Steps) -> Array:
        """The command each step of robot ``i``'s windows was predicted with (the one made a step before): ``(L, W,
        2)``, NaN where unknown."""
        return self._gather(self._u, i, k0s[:, None] + np.arange(-1, self.window - 1)[None, :])

    def _gather(self, ring: Array, i: int, steps: Steps) -> Array:
        """Robot ``i``'s values of ``steps`` from one of the rings, NaN where its slot holds another step."""
        slots = steps % self._h
        out: Array = ring[i][slots]
        out[self._k[i][slots] != steps] = np.nan
        return out

    def identify(self, robot: str, k_alarm: int, k_now: int) -> Answer:
        """The bank's answer for ``robot`` whose first alarm was at step ``k_alarm``, with steps up to ``k_now``."""
        te, i = self.te, self.robots.index(robot)
        sig = self.signatures.get(robot)
        lo = max(0, k_alarm - self._back, k_now - self._h + 1)  # the oldest step still in the ring
        k0s = np.arange(lo, max(lo, k_alarm) + 1, ONSET_STRIDE, dtype=np.int64)
        if sig is None:
            return Answer(None, "", k_alarm * te, None)
        raw, _ = self._windows(i, k0s, k_now)
        measured = np.isfinite(raw[:, :, 0])
        seen = np.isfinite(raw[:, :, 2])  # a step heard at all
        if (dropped := self._dropout(measured, seen, k0s)) is not None:
            return dropped
        offset = self.offsets.get(robot, (0.0, 0.0))
        if (stuck := self._stuck(sig, raw, k0s, offset)) is not None:
            return stuck
        coarse = k0s
        # Every onset is fitted on the same data, to one window after the earliest: a later onset's window would
        # otherwise reach further into a growing response (a bias's, a drift's) and win for it.
        end = min(k_now, int(k0s[0]) + self.window - 1)
        s, f, y, valid = self._fit(sig, self._windows(i, k0s, end)[0], k0s, offset, self._commands(i, k0s))
        at, d = self._best(s, f, sig)  # each size over its measured spread: the likelihood ratio with their noise
        if ONSET_STRIDE > 1:  # the onsets between the ones tried, beside the best
            fine = np.clip(k0s[at] + np.arange(1 - ONSET_STRIDE, ONSET_STRIDE), k0s[0], k0s[-1])
            fine_raw, _ = self._windows(i, fine, end)
            fs, ff, fy, fvalid = self._fit(sig, fine_raw, fine, offset, self._commands(i, fine))
            fat, fd = self._best(fs, ff, sig)
            k0s, s, f, y, valid, at, d = fine, fs, ff, fy, fvalid, fat, fd
        b = float(s[at, d] / f[at, d]) if f[at, d] > 0 else 0.0
        excess = float(np.sum(y[at] ** 2) - np.sum(valid[at]))
        explained = float(s[at, d]) * b / excess if excess > 0 else 0.0
        onset = float(k0s[at] * te)
        noisy = self._noise(sig, raw[:, :, :2], coarse)
        if noisy is not None and explained < EXPLAINED:
            return noisy
        half = Z95 * float(sig.kappa[d]) / math.sqrt(max(float(f[at, d]), 1e-300))
        kind, target = DIRECTIONS[d]
        if explained < EXPLAINED or abs(b) <= half:
            return Answer(None, "", onset, None)
        if kind == "stuck":
            return Answer(kind, target, onset, None)
        return Answer(kind, target, onset, (b, b - half, b + half))

    def _fit(
        self, sig: Signatures, raw: Array, k0s: Steps, offset: Sequence[float], command: Array
    ) -> tuple[Array, ...]:
        """The bank's ``S`` and ``F`` from each onset (:func:`fit_bank`; ``command`` :meth:`_commands`), and the
        scaled windows and their mask."""
        y = (raw - sig.mean) / sig.scale
        valid = np.isfinite(y).astype(float)
        y = np.where(valid > 0, y, 0.0)
        drive = drives(self.path, offset, self.te, k0s.astype(float), self.window, command)
        s, f = fit_bank(sig, y, valid, k0s.astype(float), drive, self.te)
        return s, f, y, valid

    @staticmethod
    def _best(s: Array, f: Array, sig: Signatures) -> tuple[int, int]:
        """The onset and direction that explain the most energy, among the plausible ones :data:`SIGNIFICANT_Z2` or
        more over their spread (else the largest size over its spread); a driven shape has its own size: all of the
        motion for a stuck sensor (1), a share of the command for a loss (0 to 1). The size over its spread alone
        favours a shape noise moves little: a turn-rate bias (its shape the response's to a cosine of 0.999) came
        out a drift in y (0.80), whose kappa is 6.8 to its 9.0 on the paper's master."""
        b = s / np.maximum(f, 1e-300)
        driven_ok = np.concatenate([np.abs(b[:, 6:8] - 1.0) <= STUCK_SIZE_TOL,
                                    (b[:, 8:] > 0.0) & (b[:, 8:] <= 1.0 + STUCK_SIZE_TOL / 10)], axis=1)  # fmt: skip
        plausible = (f > 0) & np.concatenate([np.ones((len(s), len(FIXED)), dtype=bool), driven_ok], axis=1)
        energy = np.where(plausible, s * b, 0.0)
        z2 = energy / sig.kappa**2
        sure = z2 >= SIGNIFICANT_Z2
        score = np.where(sure, energy, 0.0) if sure.any() else z2
        at, d = np.unravel_index(int(np.argmax(score)), score.shape)
        return int(at), int(d)

    def _stuck(self, sig: Signatures, raw: Array, k0s: Steps, offset: Sequence[float]) -> Answer | None:
        """``stuck`` from the earliest onset after which a sensor's reading stood still while the robot moved.

        The reading is rebuilt from the residuals: ``z = x_nominal + ref + (1 - K) innov``, the filter's
        gain ``K`` read off the offset's response (its innovation keeps ``1 - K`` of the jump a step on).
        A stuck sensor's reading is constant to its last digit: its spread is a small share of the motion's.
        """
        steps = k0s[:, None] + np.arange(self.window)[None, :]
        path = nominal(self.path, offset, steps * self.te)[..., :2]  # (L, W, 2)
        z = path + raw[:, :, 2:4] + sig.keep() * np.nan_to_num(raw[:, :, :2])
        ok = np.isfinite(raw[:, :, 2])
        n = ok.sum(axis=1)
        spread = np.array([[np.ptp(z[i, ok[i], c]) if n[i] >= STUCK_STEPS else np.inf for c in (0, 1)]
                           for i in range(len(k0s))])  # fmt: skip
        moved = np.array([[np.ptp(path[i, ok[i], c]) if n[i] >= STUCK_STEPS else 0.0 for c in (0, 1)]
                          for i in range(len(k0s))])  # fmt: skip
        hit = np.argwhere((moved >= STUCK_MOVE) & (spread <= STUCK_SHARE * moved))
        if not len(hit):
            return None
        i, c = hit[0]
        return Answer("stuck", "xy"[int(c)], float(k0s[i] * self.te), None)

    def _dropout(self, measured: NDArray[np.bool_], seen: NDArray[np.bool_], k0s: Steps) -> Answer | None:
        """``dropout`` from the first step without a measurement in the earliest window most of whose heard steps
        carried none."""
        missing = seen & ~measured
        share = missing.sum(axis=1) / np.maximum(seen.sum(axis=1), 1)
        hit = np.flatnonzero(share >= DROPOUT_SHARE)
        if not len(hit):
            return None
        first = int(np.argmax(missing[hit[0]]))
        return Answer("dropout", "", float((k0s[hit[0]] + first) * self.te), None)

    def _noise(self, sig: Signatures, innov: Array, k0s: Steps) -> Answer | None:
        """``noise`` on the innovation whose variance rose :data:`NOISE_RATIO` times its own, from the onset that
        best explains the rise (the likelihood ratio of a change of variance, ``n (rho - 1 - ln rho) / 2``)."""
        n = np.isfinite(innov).sum(axis=1)  # (L, 2)
        var = np.nanvar(np.where(n[:, None, :] >= 10, innov, 0.0), axis=1)
        rho = np.maximum(var / sig.scale[:2] ** 2, 1e-12)
        lr = np.where(n >= 10, n * (rho - 1.0 - np.log(rho)) / 2.0, 0.0)
        at, c = np.unravel_index(int(np.argmax(lr)), lr.shape)
        if rho[at, c] < NOISE_RATIO:
            return None
        gain = sig.noise_gain()[c]
        v = float(var[at, c])
        half = Z95 * math.sqrt(2.0 / (float(n[at, c]) / 2.0))  # the variance's relative spread, samples counted half
        m, low, high = (math.sqrt(max(0.0, x - sig.scale[c] ** 2) / gain) for x in (v, v * (1 - half), v * (1 + half)))
        return Answer("noise", "xy"[c], float(k0s[at] * self.te), (m, low, high))


@dataclass(slots=True)
class _Watched:
    k_alarm: int  # the episode's first alarm
    channel: str | None  # the isolation's
    next_t: float  # when it is fitted again
    until: float  # the last time it is
    said: Answer | None = None


class Identifications:
    """Which isolated robots are identified, and when: at once, then every :data:`EVERY_S` while the window since
    the onset fills; an answer that changes (kind, target, or a size outside the last interval) is said again."""

    def __init__(self, identifier: Identifier) -> None:
        self.identifier = identifier
        self._watched: dict[str, _Watched] = {}
        #: Fits that agreed with the one before: ``(robot, isolation channel, answer, t)``, for the recovery to read.
        self.agreed: list[tuple[str, str | None, Answer, float]] = []

    def settle(self, robot: str) -> None:
        """Fit ``robot`` no more: what it was last identified as stands (its fault is being acted on)."""
        if (w := self._watched.get(robot)) is not None:
            w.until = -math.inf

    def isolated(self, robot: str, first_alarm: float, t: float, channel: str | None) -> None:
        """``robot`` is isolated at ``t`` in an episode whose first alarm was at ``first_alarm``: fitted from
        :data:`FIRST_S` after, once the fault has shown more than its first steps."""
        if channel == "silence" or robot in self._watched:
            return  # a crash or hang is told by its silence
        te = self.identifier.te
        self._watched[robot] = _Watched(round(first_alarm / te), channel, t + FIRST_S, first_alarm + IDENTIFY_S + 1.0)

    def due(self, t: float, k_now: int, final: bool = False) -> list[Event]:
        """The events of the robots due to be fitted by ``t`` (``final``: every watched one, the run is over)."""
        out = []
        for robot, w in self._watched.items():
            if (w.next_t > t and not final) or w.next_t > w.until:
                continue
            answer = self.identifier.identify(robot, w.k_alarm, k_now)
            w.next_t = math.inf if final else t + EVERY_S
            if not answer.same(w.said):
                out.append(answer_event(robot, answer, t, w.channel))
            elif answer.kind is not None and not final:
                self.agreed.append((robot, w.channel, answer, t))
            w.said = answer
        return out


def answer_event(robot: str, answer: Answer, t: float, channel: str | None) -> Event:
    """The ``identified`` event of ``answer`` (channel ``kind:target``), or ``unidentified`` with ``channel``."""
    if answer.kind is None:
        return Event("unidentified", t, robot=robot, channel=channel, onset=answer.onset)
    name = f"{answer.kind}:{answer.target}" if answer.target else answer.kind
    return Event("identified", t, robot=robot, channel=name, onset=answer.onset, size=answer.size or ())
