"""Shared helpers of the benchmark scripts: run many diagnosed simulations on all cores."""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

from fdi.agents.sim import simulate
from fdi.base.scenario import Scenario
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.thresholds import Thresholds


def diagnosed(args: tuple[Scenario, Thresholds]) -> dict[str, Any]:
    """One simulated, diagnosed run: the summary dict of ``fdi sim --json``."""
    scenario, thresholds = args
    return diagnose(scenario, simulate(scenario).residuals_in_order(), thresholds)[1]


def run_all(jobs: list[tuple[Scenario, Thresholds]]) -> list[dict[str, Any]]:
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1, mp_context=get_context("fork")) as pool:
        return list(pool.map(diagnosed, jobs))
