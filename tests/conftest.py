"""Shared fixtures: the paper scenario and its thresholds, calibrated once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from diagnoser.thresholds import Thresholds
from fdi.calibration import calibrate_scenario
from fdi.scenario import Scenario, load

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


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
