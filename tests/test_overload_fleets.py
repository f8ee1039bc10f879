"""Never blame the machine, with real processes: fleets too big for this machine, overloaded on purpose.

A fault-free 60-chain and a fault-free 100-star at one process per robot need about three and
five of this machine's two cores (``fdi.deploy.sizing``; ``fdi up`` says so before it starts). Each
must end in a summary that names the ``overload`` and detects, isolates, loses and clock-flags nobody.
The sizing refusals and ``--robots-per-process auto`` are checked without starting a fleet.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import pytest

from fdi.deploy.sizing import Machine, auto_k

from .helpers import assert_all_gone, fdi, run_dirs, scenario_file

pytestmark = pytest.mark.multiprocess

#: What a starved fleet must never say of a robot.
BLAME = {"detected", "isolated", "ambiguous", "lost", "clock", "link", "silent"}


def _overloaded(tmp_path: Path, topology: str, n: int) -> tuple[dict[str, Any], str, float]:
    """``fdi up`` of a fault-free ``topology`` of ``n`` at one process per robot, 8 s at speed 1: the summary,
    the stderr, and the wall-clock seconds from the run's end to the summary on stdout."""
    generated = tmp_path / f"{topology}{n}.toml"
    fdi("generate", topology, str(n), "-o", str(generated))
    # 8 s of a fleet that starts in about 10-30 s here (every process imports numpy and zenoh).
    scenario = scenario_file(tmp_path / "short.toml", {"deploy.ready_timeout": 120.0}, base=generated, duration=8.0)
    started = time.monotonic()
    two = set(sorted(os.sched_getaffinity(0))[:2])  # this machine's two cores, on a bigger one too
    proc = fdi("up", str(scenario), "--json", "--no-plots", "--no-faults", "--runs-dir", str(tmp_path / "runs"),
               check=False, timeout=400, cpus=two)  # fmt: skip
    done = time.monotonic() - started
    (run_dir,) = run_dirs(tmp_path / "runs")
    assert_all_gone(run_dir)
    assert proc.returncode in (0, 1), proc.stderr[-3000:]  # 1: complete false, with its reason
    out = json.loads(proc.stdout)
    after_end = done - float(out["ready_s"]) - 8.0
    return out, proc.stderr, after_end


def _blames_nobody(out: dict[str, Any], stderr: str, after_end: float) -> None:
    events = out["events"]
    kinds = {e["kind"] for e in events}
    assert "overload" in kinds, sorted(kinds)
    assert not kinds & BLAME, [e for e in events if e["kind"] in BLAME][:5]
    assert out["isolated"] == [] and out["false_alarms"] == [] and out["clocks"] == []
    assert out["overloads"] and out["overloads"][0][0] <= 8.0
    if out["complete"] is False:  # the summary says why, and fdi up's exit code said so
        assert "the run did not complete" in stderr and out["incomplete_reason"]
    assert "it will not keep real time here (expect an overload)" in stderr  # said before it started
    assert "fdi up: note: the fleet did not keep real time on this machine" in stderr
    # The diagnoser summarises at most END_GRACE_S (20 s) after the end; the rest is shutting down.
    assert after_end < 90.0, after_end


def test_a_fault_free_60_chain_at_one_process_per_robot_is_overloaded_and_blames_nobody(tmp_path: Path) -> None:
    _blames_nobody(*_overloaded(tmp_path, "chain", 60))


def test_a_fault_free_100_star_at_one_process_per_robot_is_overloaded_and_blames_nobody(tmp_path: Path) -> None:
    _blames_nobody(*_overloaded(tmp_path, "star", 100))


@pytest.mark.one_core  # starts no fleet
def test_a_plan_that_cannot_fit_is_refused_before_anything_starts(tmp_path: Path) -> None:
    star = tmp_path / "star2000.toml"
    fdi("generate", "star", "2000", "-o", str(star))
    started = time.monotonic()
    proc = fdi("up", str(star), "--robots-per-process", "1", "--runs-dir", str(tmp_path / "runs"), check=False)
    took = time.monotonic() - started
    assert proc.returncode == 2 and not (tmp_path / "runs").exists()
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("fdi: error: --robots-per-process: 2000 robots, one process per robot: 2004 processes")
    k = auto_k(2000, Machine.here())  # 500 on 2 cores: 4 hosts of 500, each under 0.6 of a core
    assert f"--robots-per-process {k} (or auto)" in line
    assert took < 5.0, took
    # auto picks the hosts this machine runs (printed), then the run is checked as any other.
    proc = fdi("up", str(star), "--robots-per-process", "auto", "--only", "router", "--fleet", "f", "--no-secure",
               "--runs-dir", str(tmp_path / "runs"), check=False)  # fmt: skip
    assert f"--robots-per-process auto: {k} for 2000 robots on this machine" in proc.stderr
    assert proc.returncode == 2 and f"--only: not with robot hosts yet (robots_per_process = {k})" in proc.stderr
