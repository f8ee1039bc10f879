"""The live dashboard of ``fdi up``: what it draws from what it is fed, and a real run under a terminal."""

from __future__ import annotations

import os
import pty
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rich.console import Console

from fdi.deploy.dashboard import Dashboard, describe
from fdi.diagnoser.channels import CALIBRATED
from fdi.diagnoser.thresholds import Band, Thresholds
from fdi.protocol.messages import Event, Step

from .helpers import ROOT, scenario_file

IDS = ("m", "s1", "s2")


def unit_bands() -> Thresholds:
    return Thresholds("t", IDS, {r: {c: Band(0.0, 0.1) for c in CALIBRATED} for r in IDS}, 5.0, 1)


def step(robot: str, ref_x: float, innov_x: float, age_ms: float = 0.0) -> Step:
    zero4, zero2 = (0.0, 0.0, 0.0, 0.0), (0.0, 0.0)
    return Step(robot, 10, 0.1, zero4, zero2, zero4, zero2, (ref_x, 0.0, 0.0, 0.0), (innov_x, 0.0), 1.0, True,
                zero4, age_ms=age_ms)  # fmt: skip


def drawn(d: Dashboard) -> str:
    console = Console(record=True, width=130, color_system=None)
    console.print(d.render())
    return console.export_text()


def test_the_dashboard_draws_each_robot_its_events_and_the_progress() -> None:
    d = Dashboard(IDS, 30.0, unit_bands(), 3.0)
    d.alive("m", True)
    d.alive("s1", True)
    for wall, k in ((0.0, 0), (1.0, 100)):
        for r in ("m", "s1"):
            d.progress(r, k * 0.01, k, late=2, wall=wall)
    d.step(step("m", ref_x=0.5, innov_x=0.05, age_ms=3.0))  # 5 sigma on the reference, 0.5 on the innovation
    d.event(Event("alarm", 15.0, robot="m", channel="isum_x"))
    d.event(Event("detected", 15.0, robot="m", channel="isum_x"))
    d.event(Event("isolated", 15.0, robot="m", channel="isum_x"))
    d.event(Event("late", 16.0, robot="s1", channel="stale"))
    d.restarted("s2")
    text = drawn(d)
    rows = {line.split("│")[1].strip(): line for line in text.splitlines() if line.startswith("│")}
    assert set(rows) == {"m", "s1", "s2"}
    assert "alive" in rows["m"] and "100 Hz" in rows["m"] and "3 ms" in rows["m"]
    assert "5.00" in rows["m"] and "0.50" in rows["m"] and "1 (isum_x)" in rows["m"]
    assert "late" in rows["s1"]  # the diagnoser's timing condition shows as its state
    assert "restarted (1)" in rows["s2"] and "-" in rows["s2"]  # no heartbeat yet: no rate
    assert "isolated  m" in text and "t =   1.00 / 30 s" in text
    d.event(Event("resumed", 17.0, robot="s1", channel="late"))
    assert describe(d)["robots"]["s1"]["condition"] is None
    d.finished()
    assert "t =  30.00 / 30 s" in drawn(d)


def test_a_fleet_of_a_thousand_gets_a_summary_and_the_robots_that_need_a_look() -> None:
    ids = tuple(f"r{i}" for i in range(1000))
    bands = Thresholds("t", ids, {r: {c: Band(0.0, 0.1) for c in CALIBRATED} for r in ids}, 5.0, 1)
    d = Dashboard(ids, 30.0, bands, 3.0)
    for r in ids:
        d.alive(r, True)
        for wall, k in ((0.0, 0), (1.0, 100 if r != "r600" else 40)):  # r600 ticks at 40 Hz, the fleet at 100
            d.progress(r, k * 0.01, k, late=0, wall=wall)
    d.event(Event("late", 12.0, robot="r300", channel="lag"))
    d.event(Event("alarm", 15.0, robot="r42", channel="isum_x"))
    d.step(step("r7", ref_x=0.5, innov_x=0.0))  # 5 sigma on the reference
    text = drawn(d)
    rows = [line.split("│")[1].strip() for line in text.splitlines() if line.startswith("│")]
    assert rows == ["r300", "r42", "r7", "r600"]  # the worst first: a condition, alarms, a band, a slow tick
    assert "1000 robots: 999 alive, 1 late; late ticks 0; alarms 1; tick rate 40-100 Hz; 4 need a look" in text
    assert "t =   0.40 / 30 s" in text  # as far as the slowest robot
    quiet = Dashboard(ids, 30.0, bands, 3.0)
    assert "1000 robots: 1000 starting; late ticks 0; alarms 0; all well" in drawn(quiet)


def test_the_dashboard_keeps_only_the_newest_events() -> None:
    d = Dashboard(IDS, 30.0, None, 3.0)
    for i in range(50):
        d.event(Event("late" if i % 2 else "resumed", float(i), robot="m", channel="lag"))
    assert len(describe(d)["events"]) == 8
    assert "t =  49.000 s" in drawn(d) and "t =  10.000 s" not in drawn(d)


def under_a_terminal(argv: list[str], timeout: float = 120.0) -> tuple[int, str]:
    """Run ``argv`` with a pseudo-terminal as its stdin, stdout and stderr; return its code and what it drew."""
    master, slave = pty.openpty()
    env = dict(os.environ, COLUMNS="140", LINES="40", TERM="xterm")
    proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env=env, cwd=ROOT, start_new_session=True)
    os.close(slave)
    out = b""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the terminal closed: the process is gone
                    break
                if not chunk:
                    break
                out += chunk
            elif proc.poll() is not None:
                break
        code = proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        os.close(master)
    return code, re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out.decode("utf-8", "replace"))


def short_paper(tmp_path: Path) -> Path:
    return scenario_file(tmp_path / "short.toml", {"faults[0].start": 6.0}, duration=8.0)


@pytest.mark.multiprocess
def test_fdi_up_on_a_terminal_shows_the_dashboard_and_plain_prints_lines(
    tmp_path: Path, paper_thresholds_file: Path
) -> None:
    base = [sys.executable, "-m", "fdi.cli", "up", str(short_paper(tmp_path)), "--speed", "3", "--no-plots",
            "--thresholds", str(paper_thresholds_file)]  # fmt: skip
    code, text = under_a_terminal([*base, "--runs-dir", str(tmp_path / "live")])
    assert code == 0, text[-3000:]
    assert "robot" in text and "tick rate" in text and "innovation" in text  # the table's header
    assert re.search(r"│ m\s+│ alive", text), text[-3000:]
    assert "isolated  m" in text  # the event, in the dashboard's event list
    assert "result: isolated m (injected on m)" in text  # and the summary after it
    code, plain = under_a_terminal([*base, "--plain", "--runs-dir", str(tmp_path / "plain")])
    assert code == 0, plain[-3000:]
    assert "tick rate" not in plain and "[t =   6.000 s] detected m" in plain
    assert "result: isolated m (injected on m)" in plain
