"""A body fdi does not simulate measures late: its filter takes each position at its own time.

A robot on ROS 2 (``plant = "ros2"``) hands each step the newest measurement stamped by the step's due
time; on a busy machine that is tens or hundreds of milliseconds old. Used as if it were taken at the
step's time, it is off by the distance the robot moved since (7.5 cm after 0.15 s at 0.5 m/s, against a
2 cm sensor): NIS evidence of a fault that is the machine's. The filter compares it with where its
estimate was then (``UnicycleEkf.update_past``); one too old to use is a timing condition.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fdi.agents.params import robot_params
from fdi.agents.robot import MEASUREMENT_MAX_AGE, RobotCore
from fdi.base.loader import load
from fdi.diagnoser.detectors import RobotDetector
from fdi.plants import unicycle

from .helpers import PAPER, res, unit_thresholds
from .helpers import settings as diag_settings


class LateBody:
    """A unicycle driven by the robot's commands whose measurement is its position ``lag`` steps earlier during the
    bursts ``lag_in`` says (a starved machine), noisy, handed over with its age (as ``RosPlant.measure``)."""

    def __init__(
        self, x0: tuple[float, ...], te: float, lag: int, tell_age: bool = True, always: bool = False, seed: int = 3
    ) -> None:
        self.x = np.array(x0, dtype=float)
        self.te, self.lag, self.tell_age, self.always = te, lag, tell_age, always
        self.past = [self.x[:2].copy()]
        self.rng = np.random.default_rng(seed)

    def late_now(self, k: int) -> bool:
        """Late in 20 steps of every 200 (0.2 s of every 2 s), or always."""
        return self.always or k % 200 >= 180

    def measure(self, t: float) -> tuple[np.ndarray, float]:
        k = len(self.past) - 1
        j = max(0, k - self.lag) if self.late_now(k) else k
        z = self.past[j] + self.rng.normal(0.0, 0.02, 2)
        return z, (k - j) * self.te if self.tell_age else 0.0

    def truth(self) -> np.ndarray:
        return self.x.copy()

    def command(self, x_hat: np.ndarray, u: np.ndarray, te: float) -> None:
        self.x = unicycle.f(0.0, self.x, u, te)
        self.past.append(self.x[:2].copy())


def _nis_when_late(lag: int, tell_age: bool, steps: int = 1500) -> tuple[float, float, int]:
    """The mean NIS of the late steps and of the others, after the warm-up; the most ``stale`` of any step."""
    paper = load(PAPER).without_faults()
    params = robot_params(paper)[0]  # the master: it tracks the path, turning at up to 1 rad/s
    body = LateBody(params.x0, paper.te, lag, tell_age)
    core = RobotCore(params, seed=1, plant=body)
    late, fresh, stale = [], [], 0
    for k in range(steps):
        out = core.step(k, {})
        assert out is not None
        stale = max(stale, out.residual.stale)
        if k * paper.te >= 5.0:
            (late if body.late_now(k) else fresh).append(out.residual.nis)
    return float(np.mean(late)), float(np.mean(fresh)), stale


@pytest.mark.parametrize("lag", [5, 15, 30])  # 50, 150 and 300 ms late
def test_a_late_measurement_taken_at_its_own_time_keeps_the_nis_of_a_fresh_one(lag: int) -> None:
    late, fresh, stale = _nis_when_late(lag, True)
    assert late == pytest.approx(fresh, rel=0.3), (late, fresh)  # chi-square's, late or not
    assert stale == 0  # within MEASUREMENT_MAX_AGE: evidence, not a timing condition
    blind, _, _ = _nis_when_late(lag, False)  # the same measurements, as if taken at the step's time
    assert blind > (1.1 if lag < 10 else 3.0) * late, (blind, late)  # 2.5 cm off at 50 ms, 7.5 cm at 150 ms


def test_a_measurement_older_than_the_filter_takes_is_stale_not_measured() -> None:
    lag = math.ceil(MEASUREMENT_MAX_AGE / 0.01) + 10
    paper = load(PAPER).without_faults()
    body = LateBody(robot_params(paper)[0].x0, paper.te, lag, always=True)
    core = RobotCore(robot_params(paper)[0], seed=1, plant=body)
    outs = [core.step(k, {}) for k in range(lag + 5)]
    late = [o.residual for o in outs[lag:] if o is not None]
    assert all(not r.measured and r.stale == lag for r in late), late[:2]


def test_steps_held_on_stale_data_count_toward_no_dropout() -> None:
    detector = RobotDetector("m", unit_thresholds(("m",)), diag_settings(detector="paper", dropout=10))
    unmeasured = [res("m", k, measured=False) for k in range(30)]
    held = [replace(r, stale=60) for r in unmeasured]  # a measurement 0.6 s old each step: not used
    assert not any(st.alarm for r in held for st in detector.update(r) if st.channel in ("dropout", "nis"))
    assert any(st.alarm for r in unmeasured for st in detector.update(r) if st.channel in ("dropout", "nis"))
