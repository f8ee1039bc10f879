"""The best any detector could do on these residuals: Lorden's bound, from their measured statistics.

A detector that raises a false alarm once every ``gamma`` samples on average (its
ARL) cannot find a change faster, on average, than ``log(gamma) / I`` samples, where
``I`` is the Kullback-Leibler divergence per sample between the residuals after the
change and before (Lorden 1971; asymptotically, as ``gamma`` grows). A sensor offset
is not a change of a steady rate: the filter absorbs it at the robot within a second,
while a follower, which tracks the robot's body, keeps its reference residual shifted
for as long as the fault lasts. So the bound here is the time at which the *cumulative*
divergence ``K(t)`` of what the fault does reaches ``log(gamma)`` (for a steady rate,
``log(gamma) / I`` again; for a change that fades, an extension by analogy, not a
theorem). And since a detector whose false alarms come once every
``gamma`` samples raises one within ``T`` s with probability ``alpha <= T / (te
gamma)`` at most, no detector finds the change within ``T`` s more often than
Neyman and Pearson's most powerful test of that size on the same data
(:func:`best_probability`): that is the rigorous statement, and a fault whose
``K(T)`` is small is beyond every detector at that false-alarm rate, whatever its
windows (within the model: Gaussian residuals, as measured).

Everything is measured on the scenario's own batch runs (``fdi.agents.batch``):

- the **noise**: the fault-free residuals of the channels considered (each robot's
  reference residual, 4, and innovation, 2), less their mean over the runs at each
  step (the path's own part), fitted by a vector autoregression of order
  :data:`ORDER` (:class:`NoiseModel`). Its one-step prediction errors are what is left
  of the residuals once their correlation, in time and across channels, is known;
- the **signal**: what the fault changes, the mean over paired runs (the same seeds,
  with and without the fault) of their residuals' difference, from the onset on;
- ``K(t) = 1/2 sum_{s <= t} nu_s' W^-1 nu_s``, with ``nu`` the signal passed through
  the autoregression's whitening filter and ``W`` the covariance of its prediction
  errors: the divergence of two Gaussian processes with the same correlation whose
  means differ by the signal.

Two bounds (:func:`columns`): ``robot``, on the faulty robot's innovation (what the
detectors read when they find a fault "at its robot"), and ``fleet``, with the
reference residuals of the robots downstream of it too.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.diagnoser.autoregression import fit_var
from fdi.diagnoser.calibration import batched_samples
from fdi.diagnoser.signatures import SignatureTable

__all__ = [
    "ORDER",
    "SIGNAL_SIZE",
    "NoiseModel",
    "arl_samples",
    "best_probability",
    "bound_delay",
    "bounds",
    "columns",
    "divergence",
    "fit_noise",
    "poisson_upper",
    "residuals",
    "unit_signal",
    "window_alpha",
]  # fmt: skip

Array = np.ndarray

#: Lags of the autoregression that whitens the residuals (0.2 s at te = 0.01 s): the reference residuals
#: follow the controller's dynamics, correlated 0.92 from one step to the next on the paper.
ORDER = 20
#: Channels per robot: the reference residual (x, y, theta, v), then the innovation (x, y).
PER_ROBOT = 6


def residuals(scenario: Scenario, seeds: list[int]) -> Array:
    """Every robot's residual channels, every step, of the batch runs ``seeds``: ``(runs, steps, 6 * robots)``.

    An innovation not measured (NaN) counts as 0, which is what it says of the change.
    """
    steps = np.stack(list(batched_samples(scenario, tuple(seeds), warmup=True)), axis=1)  # (runs, steps, robots, 7)
    out: Array = np.nan_to_num(steps[..., :PER_ROBOT].reshape(len(seeds), scenario.steps, -1), nan=0.0)
    return out


@dataclass(frozen=True)
class NoiseModel:
    """A vector autoregression of the fault-free residuals: ``e_t = sum_i A_i e_{t-i} + w_t``, ``w ~ N(0, W)``."""

    coef: Array  # (order, d, d): A_1 .. A_order
    w_inv: Array  # (d, d): W^-1

    @property
    def order(self) -> int:
        return int(self.coef.shape[0])

    def whiten(self, x: Array) -> Array:
        """``x_t - sum_i A_i x_{t-i}`` for a signal ``(steps, d)`` that is 0 before its first step."""
        out = x.copy()
        for i in range(1, self.order + 1):
            out[i:] -= x[:-i] @ self.coef[i - 1].T
        return out


def fit_noise(e: Array, start: int, order: int = ORDER) -> NoiseModel:
    """Fit :class:`NoiseModel` by least squares to fault-free residuals ``(runs, steps, d)`` from step ``start``.

    The mean over the runs at each step is taken off first: the path's own part, the
    same in every run, is no noise.
    """
    e = e[:, start:] - e[:, start:].mean(axis=0)
    runs, steps, d = e.shape
    if steps <= 2 * order or runs < 2:
        raise ValueError(f"too few fault-free samples to fit {order} lags: {runs} runs of {steps} steps")
    a, cov = fit_var(e, order)
    w = cov * runs / (runs - 1) + 1e-12 * np.eye(d)  # the mean taken off cost one run
    return NoiseModel(a, np.linalg.inv(w))


def divergence(model: NoiseModel, signal: Array) -> Array:
    """``K(t)`` (nats), cumulative over the steps of ``signal`` ``(steps, d)``, the change's mean from its onset."""
    nu = model.whiten(signal)
    k: Array = 0.5 * np.cumsum(np.einsum("ti,ij,tj->t", nu, model.w_inv, nu))
    return k


def poisson_upper(count: int, confidence: float = 0.95) -> float:
    """The upper ``confidence`` limit of a Poisson mean of which ``count`` were seen (3.0 for none)."""

    def below(mean: float) -> float:  # P(N <= count)
        return sum(math.exp(-mean + i * math.log(mean) - math.lgamma(i + 1)) for i in range(count + 1))

    lo, hi = 0.0, count + 10.0 + 10.0 * math.sqrt(count + 1)
    for _ in range(100):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if below(mid) > 1.0 - confidence else (lo, mid)
    return hi


def arl_samples(false_alarms: int, robot_hours: float, robots: int, te: float) -> float:
    """The mean samples between false alarms of a fleet's detector, at the least that ``false_alarms`` in
    ``robot_hours`` of runs allow (95 %): the fleet's samples over :func:`poisson_upper` of the count, so
    none in 100 robot-hours is an ARL of a third of them."""
    fleet_samples = robot_hours / robots * 3600.0 / te
    return fleet_samples / poisson_upper(false_alarms)


def bound_delay(k: Array, gamma: float, te: float) -> float | None:
    """Seconds until ``K(t)`` reaches ``log(gamma)``; None if it never does within the signal."""
    reached = np.flatnonzero(k >= math.log(gamma))
    return float(reached[0] * te) if reached.size else None


def best_probability(k: float, alpha: float) -> float:
    """The most often any detector can find, within a horizon, a change of divergence ``k`` (nats) over it, when
    it raises a false alarm within such a horizon with probability ``alpha``: Neyman and Pearson's power,
    ``Phi(sqrt(2 k) - z_(1 - alpha))``, the two hypotheses Gaussian with the same covariance and means
    ``sqrt(2 k)`` apart. Knowing the onset, as this test does, only helps."""
    if alpha >= 1.0:
        return 1.0
    normal = statistics.NormalDist()
    return normal.cdf(math.sqrt(2.0 * max(k, 0.0)) - normal.inv_cdf(1.0 - alpha))


def window_alpha(horizon: float, gamma: float, te: float) -> float:
    """The probability of a false alarm within ``horizon`` s of a detector whose alarms come once every
    ``gamma`` samples on average, at most: their expected number there (Markov)."""
    return min(1.0, horizon / te / gamma)


def unit_signal(scenario: Scenario, fault: Fault, seeds: list[int], clean: Array) -> Array:
    """The mean residual change of ``fault`` per metre of offset, from its onset: ``(steps after it, d)``.

    Paired runs (the same seeds with and without it) leave only the fault's part. The
    response is linear in the offset at the sizes measured (the divergence of 0.02,
    0.05 and 0.1 m goes as their squares to 0.1 %), so one size serves for all.
    """
    faulty = residuals(replace(scenario, faults=(fault,)), seeds)
    onset = round(fault.start / scenario.te)
    change: Array = (faulty - clean[: len(seeds)]).mean(axis=0)[onset:] / fault.magnitude
    return change


def columns(scenario: Scenario, robot: str, fleet: bool) -> list[int]:
    """The channels of :func:`residuals` a bound for a fault on ``robot`` reads.

    ``robot``'s innovation (its own measurements, whitened by its filter); with
    ``fleet`` also the position part of the reference residual of every robot
    downstream of it, which follows its body. Not the robot's own reference residual,
    nor the followers' innovations: those are its estimate, made of the same
    measurements, and the followers' own sensors, which the fault does not reach.
    """
    i = scenario.ids.index(robot)
    cols = [PER_ROBOT * i + 4, PER_ROBOT * i + 5]
    if fleet:
        table = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
        for j, other in enumerate(scenario.ids):
            if other != robot and other in table.reach(robot):
                cols += [PER_ROBOT * j, PER_ROBOT * j + 1]
    return cols


#: The offset (m) whose response is measured (:func:`unit_signal`): small enough to be linear.
SIGNAL_SIZE = 0.1


def bounds(
    scenario: Scenario,
    fault: Fault,
    sizes: tuple[float, ...],
    gammas: dict[str, float],
    horizons: tuple[float, ...] = (1.0, 3.0, 10.0),
    runs: int = 16,
) -> dict[str, Any]:
    """Lorden's bound for an offset of each of ``sizes`` on ``fault``'s robot and target, at each detector's ARL.

    ``gammas``: per detector, the mean samples between its false alarms as measured
    (:func:`arl_samples`). Returns, per family (``robot``, ``fleet``; :func:`columns`):
    ``delay_s`` (per detector, a list over ``sizes``: seconds until ``K`` reaches
    ``log(gamma)``, None if never), ``detected_within`` (per horizon ``T`` and
    detector: the most often any detector finds each size within ``T`` s,
    :func:`best_probability` at :func:`window_alpha`), ``kl_nats`` (``K`` within each horizon, per size) and
    ``kl_per_m2`` (``K / offset^2`` within each horizon, for other rates).
    """
    seeds = [90_000 + i for i in range(runs)]
    clean = residuals(scenario.without_faults(), seeds)
    start = max(round(scenario.diagnoser.warmup / scenario.te), 1)
    pairs = seeds[: max(2, runs // 4)]  # the response is nearly the same in every run: a few pairs suffice
    unit = unit_signal(scenario, replace(fault, magnitude=SIGNAL_SIZE), pairs, clean)
    if not len(unit):  # the fault starts at or after the run's end: nothing to find
        unit = np.zeros((1, clean.shape[2]))
    at = {f"{h:g}": min(round(h / scenario.te), len(unit)) - 1 for h in horizons}
    out: dict[str, Any] = {"runs": runs, "order": ORDER, "sizes": list(sizes), "horizons_s": list(horizons)}
    out["log_arl"] = {d: round(math.log(g), 3) for d, g in gammas.items()}
    for name, fleet in (("robot", False), ("fleet", True)):
        cols = columns(scenario, fault.robot, fleet)
        k1 = divergence(fit_noise(clean[:, :, cols], start), unit[:, cols])  # per m^2 of offset
        per = {h: float(k1[i]) for h, i in at.items()}
        out[name] = {
            "channels": len(cols),
            "kl_per_m2": {h: round(v, 3) for h, v in per.items()},
            "kl_nats": {h: [round(v * z * z, 3) for z in sizes] for h, v in per.items()},
            "delay_s": {d: [bound_delay(k1 * z * z, g, scenario.te) for z in sizes] for d, g in gammas.items()},
            "detected_within": {
                h: {
                    d: [round(best_probability(v * z * z, window_alpha(float(h), g, scenario.te)), 4) for z in sizes]
                    for d, g in gammas.items()
                }
                for h, v in per.items()
            },
        }
    return out
