"""Lorden's bound from the residuals' measured statistics (``fdi.experiments.bound``)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fdi.base.loader import load
from fdi.experiments.bound import (
    ORDER,
    arl_samples,
    best_probability,
    bound_delay,
    columns,
    divergence,
    fit_noise,
    poisson_upper,
    residuals,
    unit_signal,
    window_alpha,
)
from tests.helpers import PAPER


def ar1(runs: int, steps: int, a: float, sigma: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    e = np.zeros((runs, steps, 1))
    w = rng.normal(0.0, sigma, (runs, steps))
    for t in range(1, steps):
        e[:, t, 0] = a * e[:, t - 1, 0] + w[:, t]
    return e


def test_the_divergence_of_a_step_in_correlated_noise_is_the_closed_form() -> None:
    a, sigma, mu = 0.9, 0.01, 0.02
    model = fit_noise(ar1(40, 2000, a, sigma), start=100, order=3)
    assert model.coef[0, 0, 0] == pytest.approx(a, abs=0.01) and abs(model.coef[1, 0, 0]) < 0.02
    k = divergence(model, np.full((200, 1), mu))
    # The first step carries (mu / sigma)^2 / 2; every later one only what the correlation leaves: (1 - a)^2 of it.
    first = 0.5 * (mu / sigma) ** 2
    assert k[0] == pytest.approx(first, rel=0.05)
    assert k[-1] - k[0] == pytest.approx(199 * first * (1 - a) ** 2, rel=0.1)
    # White noise of the same variance would give far more: correlation is what a steady offset hides in.
    assert k[-1] < 0.1 * 200 * 0.5 * mu**2 / (sigma**2 / (1 - a * a))


def test_the_threshold_of_an_arl_and_the_best_detection_fraction() -> None:
    # None in 10 fleet-hours: at least a third of them (95 %); 4 of them: at least a ninth.
    assert poisson_upper(0) == pytest.approx(2.996, abs=1e-3) and poisson_upper(4) == pytest.approx(9.154, abs=1e-3)
    assert arl_samples(0, 30.0, 3, 0.01) == pytest.approx(3_600_000.0 / 2.996, rel=1e-3)
    assert arl_samples(4, 30.0, 3, 0.01) == pytest.approx(3_600_000.0 / 9.154, rel=1e-3)
    # Means 3 sigma apart (K = 4.5 nats), a test of size 0.1 % finds the change half the time less 0.1 sigma.
    assert best_probability(4.5, 0.00135) == pytest.approx(0.5, abs=0.01)
    assert best_probability(0.0, 0.01) == pytest.approx(0.01)  # no divergence: no better than chance
    assert best_probability(4.5, 1e-6) < 0.1 < 0.99 < best_probability(32.0, 1e-6)
    assert window_alpha(1.0, 1e6, 0.01) == pytest.approx(1e-4) and window_alpha(1.0, 10.0, 0.01) == 1.0
    gamma = math.exp(16.0)
    k = np.array([1.0, 5.0, 15.9, 16.1, 30.0])
    assert bound_delay(k, gamma, 0.01) == pytest.approx(0.03) and bound_delay(k[:3], gamma, 0.01) is None


def test_on_the_paper_the_model_is_the_noise_and_the_response_is_linear() -> None:
    # The matched filter of the measured response, on runs the model never saw: its spread is sqrt(2 K), as the
    # model says, and the divergence of two offsets goes as their squares.
    scenario = replace(load(PAPER), duration=20.0)
    fault = replace(scenario.faults[0], robot="s1", start=12.0)
    cols = columns(scenario, "s1", fleet=False)
    assert cols == [10, 11]  # s1's innovation x, y
    assert len(columns(scenario, "s1", fleet=True)) == 4  # and s2's reference x, y
    fit = residuals(scenario.without_faults(), list(range(100, 116)))
    model = fit_noise(fit[:, :, cols], 500)
    small = unit_signal(scenario, replace(fault, magnitude=0.05), [100, 101], fit)[:, cols]
    large = unit_signal(scenario, replace(fault, magnitude=0.1), [100, 101], fit)[:, cols]
    assert divergence(model, small)[-1] == pytest.approx(divergence(model, large)[-1], rel=0.01)
    signal = large[:100] * 0.05
    k = divergence(model, signal)[-1]
    test = residuals(scenario.without_faults(), list(range(500, 548)))[:, :, cols] - fit[:, :, cols].mean(axis=0)
    onset = round(fault.start / scenario.te)
    nu = model.whiten(np.vstack([np.zeros((ORDER, 2)), signal]))[ORDER:]
    stats = [float(np.einsum("ti,ij,tj->", nu, model.w_inv, model.whiten(r[onset - ORDER : onset + 100])[ORDER:]))
             for r in test]  # fmt: skip
    assert abs(np.mean(stats)) < 0.5 * math.sqrt(2 * k)
    assert np.std(stats) == pytest.approx(math.sqrt(2 * k), rel=0.3)


def test_a_fault_after_the_end_of_the_run_is_beyond_every_detector() -> None:
    from fdi.experiments.bound import bounds

    scenario = replace(load(PAPER), duration=8.0)  # its offset starts at t = 15 s
    b = bounds(scenario, scenario.faults[0], (0.1,), {"any": 1e6}, runs=4)
    assert b["robot"]["delay_s"]["any"] == [None] and b["fleet"]["kl_nats"]["1"] == [0.0]
    assert b["robot"]["detected_within"]["1"]["any"] == [pytest.approx(1e-4, abs=1e-5)]  # chance: the size of the test
