"""The ``glr`` detector: its statistic on known signals, its models in the thresholds file, and small offsets
found on the paper's runs where ``isum`` misses them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fdi.base.fault import Fault
from fdi.diagnoser.glr import GlrModel, GlrState, fit
from fdi.diagnoser.thresholds import load
from fdi.errors import ScenarioError, ThresholdsError


def model(window: int = 30, order: int = 3, seed: int = 0) -> GlrModel:
    rng = np.random.default_rng(seed)
    coef = rng.normal(0.0, 0.1, (order, 2, 2))
    response = np.zeros((window, 2, 2))
    decay = 0.8 ** np.arange(window)
    response[:, 0, 0] = decay  # an x offset shows in the x innovation and fades, as the filter absorbs it
    response[:, 1, 0] = 0.2 * decay
    response[:, 1, 1] = decay * (1 - 0.1 * np.arange(window) / window)
    return GlrModel(np.array([0.01, -0.02]), coef, np.linalg.inv(np.array([[1.0, 0.3], [0.3, 2.0]])), response)


def test_a_noiseless_offset_gives_its_divergence_at_every_age_across_the_ring_s_wrap() -> None:
    m = model()
    state = GlrState([m, model(seed=1)], runs=2)
    energy = m.energy()
    onset, b = 47, -0.3  # not a multiple of the window: the onset's slot wraps around the ring
    for t in range(onset + 2 * m.window):
        # Robot 0 of run 1 has the offset; its innovations are exactly the response (no noise).
        innov = np.broadcast_to(m.mean, (2, 2, 2)).copy()
        innov[:, 1] = model(seed=1).mean
        age = t - onset
        if 0 <= age < m.window:
            innov[1, 0] += b * m.response[age, :, 0]
        stat, sign = state.push(innov, signed=True)
        assert sign is not None
        if 0 <= age < m.window:
            assert stat[1, 0] == pytest.approx(0.5 * b * b * energy[age, 0], rel=1e-9)
            assert sign[1, 0] == -1.0
        assert stat[0, 0] == pytest.approx(0.0, abs=1e-20) and stat[0, 1] == pytest.approx(0.0, abs=1e-20)
    forget = np.array([[True, False], [True, False]])
    state.restart(forget)  # robot 0 settles, say: for the filter's order of samples it has no statistic
    for _ in range(m.order):
        stat, _ = state.push(np.full((2, 2, 2), 5.0))
        assert not stat[forget].any() and stat[~forget].all()
    stat, _ = state.push(np.full((2, 2, 2), 5.0))
    assert stat[forget].all()


def test_the_statistic_of_white_noise_has_the_spread_of_its_theory() -> None:
    """With no correlation left and one onset, the statistic is half a chi-square of one degree per direction."""
    m = GlrModel(np.zeros(2), np.zeros((1, 2, 2)), np.eye(2), np.stack([np.eye(2)] * 1))
    state = GlrState([m], runs=20_000)
    rng = np.random.default_rng(3)
    cold, _ = state.push(rng.normal(size=(20_000, 1, 2)))
    assert not cold.any()  # the first sample (the filter's order) has no past to be whitened with
    stat, _ = state.push(rng.normal(size=(20_000, 1, 2)))
    # max of two independent chi2(1)/2: P(max <= x) = erf(sqrt(x))^2; its median is 0.5535
    assert np.median(stat) == pytest.approx(0.5535, abs=0.02)


def test_fit_recovers_an_autoregression_and_its_noise() -> None:
    rng = np.random.default_rng(5)
    a1 = np.array([[-0.3, 0.1], [0.0, 0.5]])
    e = np.zeros((4, 6000, 2))
    for t in range(1, 6000):
        e[:, t] = e[:, t - 1] @ a1.T + rng.normal(0.0, [0.1, 0.2], size=(4, 2))
    mean, coef, w_inv = fit(e + 0.5, order=2)
    assert mean == pytest.approx([0.5, 0.5], abs=0.01)
    assert coef[0] == pytest.approx(a1, abs=0.02) and np.abs(coef[1]).max() < 0.02
    assert np.linalg.inv(w_inv) == pytest.approx(np.diag([0.01, 0.04]), abs=0.002)
    with pytest.raises(ThresholdsError, match="too few fault-free steps"):
        fit(e[:, :30], order=20)


def test_glr_models_travel_in_the_thresholds_file_and_bad_ones_are_named(
    paper: Any, paper_thresholds: Any, tmp_path: Path
) -> None:
    m = model()
    th = replace(paper_thresholds, glr={r: m for r in paper.ids})
    th.save(tmp_path / "t.json")
    back = load(tmp_path / "t.json", robots=paper.ids)
    assert back.glr_model("s1", 30).response == pytest.approx(m.response)
    with pytest.raises(ThresholdsError, match=r"calibrated over 30 samples, .* glr_window is 100"):
        back.glr_model("s1", 100)
    with pytest.raises(ThresholdsError, match=r"without glr models"):
        paper_thresholds.glr_model("s1", 100)
    text = (tmp_path / "t.json").read_text().replace('"w_inv": [', '"w_inv": [[1, 2, 3], ', 1)
    (tmp_path / "bad.json").write_text(text)
    with pytest.raises(ThresholdsError, match=r"glr\.m\.w_inv"):
        load(tmp_path / "bad.json")


def test_a_glr_window_longer_than_half_the_run_is_refused_by_its_key(paper: Any) -> None:
    from fdi.diagnoser.calibration import glr_models

    with pytest.raises(ScenarioError, match=r"diagnoser\.glr_window: 2000 samples"):
        glr_models(paper.replace({"diagnoser.glr_window": 2000}), (1,))


@pytest.mark.slow
def test_glr_finds_a_small_offset_that_isum_misses_on_the_same_runs(paper: Any, paper_thresholds: Any) -> None:
    """A 0.05 m offset on s1 (ten times smaller than the paper's): 8 runs, judged by the scalar diagnoser."""
    from fdi.agents.sim import simulate
    from fdi.diagnoser.calibration import calibration_seeds, with_glr
    from fdi.diagnoser.pipeline import diagnose

    thresholds = with_glr(paper_thresholds, paper, calibration_seeds(paper))
    small = replace(paper, faults=(Fault("s1", "offset", "x", 0.05, 15.0),))
    found = {"isum": 0, "glr": 0}
    for seed in range(700, 708):
        residuals = simulate(small.with_seed(seed)).residuals_in_order()
        for detector in found:
            summary = diagnose(small.with_detector(detector).with_seed(seed), residuals, thresholds)[1]
            delay = summary["detection_delay_s"]["s1"]
            found[detector] += delay is not None and delay <= 3.0 and "s1" in summary["isolated"]
            assert not summary["false_alarms"], (detector, seed)
    assert found["glr"] >= 3 and found["isum"] <= 1, found  # 3 and 0 of these 8 seeds
