"""fdi bench: every figure it prints comes with a baseline measured in the same run."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FIELDS = {"figure", "baseline", "ratio", "unit", "command", "baseline_is", "detail"}


@pytest.mark.slow
def test_bench_prints_figures_with_same_run_baselines(tmp_path: Path) -> None:
    out = tmp_path / "results.json"
    only = "step_us,sim_robot_steps_per_s,diagnoser_msgs_per_s"
    done = subprocess.run(
        [sys.executable, "-m", "fdi.cli", "bench", "--quick", "--json", "--only", only, "-o", str(out)],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    printed = json.loads(done.stdout)
    assert set(printed) == {"step_us", "sim_robot_steps_per_s", "diagnoser_msgs_per_s", "recorder_msgs_per_s"}
    for name, fig in printed.items():
        assert set(fig) == FIELDS, name
        assert fig["figure"] > 0 and fig["baseline"] > 0, (name, fig)
        assert abs(fig["ratio"] - fig["figure"] / fig["baseline"]) < 1e-3 * fig["ratio"] + 1e-4
    # The recorder lost nothing it was given, and the file on disk is the printed object (plus the run's facts).
    assert printed["recorder_msgs_per_s"]["detail"]["lost"] == 0
    written = json.loads(out.read_text())
    assert {k: v for k, v in written.items() if k != "_run"} == printed
    assert written["_run"]["quick"] is True
    assert "[bench" in done.stderr  # progress on stderr, not mixed into the JSON


def test_bench_refuses_an_unknown_figure() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "fdi.cli", "bench", "--only", "warp_speed"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 2 and "only: unknown warp_speed; expected step_us" in done.stderr
