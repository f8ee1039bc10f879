"""Shared helpers of the benchmark scripts: run many diagnosed simulations on all cores."""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from typing import Any

from diagnoser.decision import diagnose_stream
from diagnoser.signatures import SignatureTable
from diagnoser.thresholds import Thresholds
from fdi.report import summarize
from fdi.scenario import Scenario
from fdi.sim import diagnoser_feed, simulate


def diagnosed(args: tuple[Scenario, Thresholds]) -> dict[str, Any]:
    """One simulated, diagnosed run: the summary dict of ``fdi sim --json``."""
    scenario, thresholds = args
    trace = simulate(scenario)
    table = SignatureTable.from_adjacency(scenario.ids, scenario.adjacency)
    d = diagnose_stream(diagnoser_feed(scenario, trace.residuals_in_order()), table, thresholds, scenario.diagnoser)
    return summarize(table, scenario.faults, d.events, d.alarm_onsets)


def run_all(jobs: list[tuple[Scenario, Thresholds]]) -> list[dict[str, Any]]:
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1, mp_context=get_context("fork")) as pool:
        return list(pool.map(diagnosed, jobs))
