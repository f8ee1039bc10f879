"""The Python API: cheap to import, the same numbers as the command line, a live fleet that always stops."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import fdi

from .helpers import PAPER, ROOT, assert_all_gone
from .helpers import fdi as run_fdi

#: Figures of a result that measure this machine's speed, not the runs: they differ run to run.
TIMINGS = ("wall_s", "robot_steps_per_s", "scalar_robot_steps_per_s", "speedup")


def test_import_fdi_imports_nothing_heavy() -> None:
    code = "import sys, fdi; print(sorted(m for m in ('numpy', 'zenoh', 'matplotlib', 'filterpy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.strip() == "[]"
    assert set(fdi.__all__) >= {"load", "simulate", "diagnose", "calibrate", "mc", "compare", "sweep", "up"}
    with pytest.raises(AttributeError, match="no attribute 'simulat'"):
        fdi.simulat  # noqa: B018


def test_a_simulated_run_holds_arrays_and_diagnoses_as_fdi_sim(paper_thresholds_file: Path) -> None:
    run = fdi.simulate(fdi.load(PAPER), seed=2, thresholds=paper_thresholds_file)
    s1 = run.robot("s1")
    assert s1.t.shape == (3000,) and s1.truth.shape == s1.estimate.shape == s1.reference.shape == (3000, 4)
    assert s1.innovation.shape == s1.inputs.shape == (3000, 2) and s1.nis.shape == (3000,)
    assert np.allclose(s1.t[:3], [0.0, 0.01, 0.02])
    low, high = run.band("s1", "ref_x")
    assert low < 0 < high
    with pytest.raises(KeyError, match="'s9' is not a robot of this run; the fleet is m, s1, s2"):
        run.robot("s9")
    diagnosis = fdi.diagnose(run)
    assert diagnosis.isolated == ["m"] and diagnosis.false_alarms == []
    cli = json.loads(
        run_fdi("sim", str(PAPER), "--seed", "2", "--thresholds", str(paper_thresholds_file), "--json").stdout
    )
    mine = diagnosis.to_dict()
    assert {k: v for k, v in cli.items() if k not in ("messages", "wall_s")} == mine  # the same JSON, key for key
    mine["isolated"].append("s2")
    assert diagnosis.isolated == ["m"]  # to_dict() is a copy: the result stays frozen


def test_the_plot_helper_draws_on_the_axes_it_is_given(paper_thresholds_file: Path) -> None:
    from matplotlib.figure import Figure

    run = fdi.simulate(fdi.load(PAPER).replace(duration=8.0), thresholds=paper_thresholds_file)
    ax = Figure().subplots()
    assert run.plot(ax, channel="innov_x") is ax
    assert [line.get_label() for line in ax.get_lines()] == ["m", "s1", "s2"]  # the fault at 15 s is past the run
    assert len(ax.patches) == 3  # a band per robot
    with pytest.raises(ValueError, match="channel: expected one of ref_x"):
        run.plot(ax, channel="speed")


@pytest.mark.slow
def test_mc_gives_the_json_of_fdi_mc() -> None:
    result = fdi.mc(fdi.load(PAPER).without_faults(), runs=12)
    cli = json.loads(run_fdi("mc", str(PAPER), "--no-faults", "--runs", "12", "--json").stdout)

    def figures(d: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in d.items() if k not in TIMINGS}

    assert figures(result.to_dict()) == figures(cli) and result["runs"] == 12


@pytest.mark.slow
@pytest.mark.multiprocess
def test_a_live_fleet_isolates_an_injected_fault_and_stops_with_the_block(tmp_path: Path) -> None:
    paper = fdi.load(PAPER)
    with fdi.up(paper.without_faults(), speed=4, runs_dir=tmp_path / "runs") as fleet:
        sent = fleet.inject("s1", kind="offset", target="x", magnitude=0.3)
        assert sent["start"] >= paper.diagnoser.warmup  # "now" is after the warm-up: nothing is judged in it
        decided = next(e for e in fleet.events(timeout=60) if e["kind"] in ("isolated", "ambiguous"))
        run_dir = fleet.run_dir
        assert not fleet.done()
    assert (decided["kind"], decided["robot"]) == ("isolated", "s1")
    assert_all_gone(run_dir)  # the block's end stopped every process the fleet started
    summary = json.loads((run_dir / "summary.json").read_text())
    assert any(f["robot"] == "s1" and f["kind"] == "offset" for f in summary["faults"])
