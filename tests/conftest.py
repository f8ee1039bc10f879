"""Shared fixtures: the paper scenario and its thresholds, calibrated once per session."""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from fdi.base.loader import load
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.diagnoser.thresholds import Thresholds

from .helpers import PAPER


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """With ``-n 2 --dist loadgroup`` (``make test``) the fleets run one at a time, on one worker.

    Every multiprocess test joins one xdist group, so no two deployments ever share the
    machine's two cores; the in-process tests run beside them on the other worker (one
    busy core is what the realtime runs are measured to tolerate, docs/timing.md). So do
    the multiprocess tests marked ``one_core``: they start no fleet and keep to one core.
    The group is the suite's critical path: its tests took 1131 s of a 1147 s run (--durations, 2026-12-22).
    """
    for item in items:
        if item.get_closest_marker("multiprocess") is not None and item.get_closest_marker("one_core") is None:
            item.add_marker(pytest.mark.xdist_group("fleets"))


@pytest.fixture(scope="session", autouse=True)
def no_process_left_behind(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """After the whole suite, every service of every deployment a test ran is gone."""
    yield
    from fdi.deploy.processes import pid_alive

    left = []
    for state in tmp_path_factory.getbasetemp().rglob("state.json"):
        data = json.loads(state.read_text())
        pids = [data["supervisor_pid"]] + [s["pid"] for s in data["services"] if s["pid"]]
        left += [f"{state.parent.name}: pid {pid}" for pid in pids if pid != os.getpid() and pid_alive(pid)]
    assert not left, f"processes left behind: {left}"


@pytest.fixture(scope="session")
def paper() -> Scenario:
    return load(PAPER)


@pytest.fixture(scope="session")
def paper_thresholds(paper: Scenario) -> Thresholds:
    return calibrate_scenario(paper)


@pytest.fixture(scope="session")
def paper_thresholds_file(paper_thresholds: Thresholds, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("thresholds") / "paper.thresholds.json"
    paper_thresholds.save(path)
    return path
