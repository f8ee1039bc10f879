"""The ``fdi`` command as a user runs it: sim (text and JSON), calibrate, plot, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .helpers import PAPER, ROOT, scenario_file


def fdi(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(
        [sys.executable, "-m", "fdi.cli", *args], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


@pytest.mark.parametrize(
    ("option", "expected"), [((), "m"), (("--fault-on", "s1"), "s1"), (("--fault-on", "s2"), "s2")]
)
def test_sim_json_isolates_the_faulty_robot(
    paper_thresholds_file: Path, option: tuple[str, ...], expected: str
) -> None:
    out = json.loads(fdi("sim", str(PAPER), "--json", "--thresholds", str(paper_thresholds_file), *option).stdout)
    assert out["robots"] == ["m", "s1", "s2"]
    assert out["signature_table"] == {"m": [1, 1, 1], "s1": [0, 1, 1], "s2": [0, 0, 1]}
    assert out["isolated"] == [expected]
    assert out["faults"] == [{"robot": expected, "kind": "offset", "target": "x", "magnitude": 0.5, "start": 15.0}]
    assert out["false_alarms"] == []
    kinds = [e["kind"] for e in out["events"]]
    assert kinds[:2] == ["detected", "isolated"]
    assert all({"kind", "t"} <= e.keys() and ("robot" in e or "candidates" in e) for e in out["events"])
    assert out["detection_delay_s"][expected] <= 0.2


def test_sim_without_faults_has_no_events(paper_thresholds_file: Path) -> None:
    out = json.loads(fdi("sim", str(PAPER), "--json", "--no-faults", "--thresholds", str(paper_thresholds_file)).stdout)
    assert out["events"] == [] and out["faults"] == [] and out["isolated"] == []
    assert all(v is None for v in out["detection_delay_s"].values())


@pytest.mark.slow
def test_sim_calibrates_itself_and_says_so() -> None:
    proc = fdi("sim", str(PAPER), "--seed", "7")
    assert "calibrating on 5 fault-free runs" in proc.stderr
    assert "result: isolated m (injected on m)" in proc.stdout
    assert "fault on" in proc.stdout and "events:" in proc.stdout


@pytest.mark.slow
def test_calibrate_then_plot(tmp_path: Path) -> None:
    th = tmp_path / "th.json"
    fdi("calibrate", str(PAPER), "-o", str(th), "--runs", "2")
    data = json.loads(th.read_text())
    assert data["runs"] == 2 and set(data["channels"]) == {"m", "s1", "s2"}
    out = fdi("plot", str(PAPER), "-o", str(tmp_path / "plots"), "--thresholds", str(th)).stdout.split()
    names = sorted(Path(p).name for p in out)
    assert names == ["controls.png", "positions.png", "residuals.png", "trajectories.png"]
    assert all(Path(p).stat().st_size > 20_000 for p in out)


def test_errors_name_the_problem(tmp_path: Path) -> None:
    proc = fdi("sim", str(PAPER), "--fault-on", "s7", check=False)
    # The model names the key; the command line puts the flag that set it in front.
    assert proc.returncode == 2 and "fdi: error: --fault-on: faults.robot: unknown robot 's7'" in proc.stderr
    bad = tmp_path / "bad.toml"
    text = PAPER.read_text()
    assert "measurement = 0.02" in text  # an invalid file cannot be made through the loader: edit the text
    bad.write_text(text.replace("measurement = 0.02", "measurement = -1"))
    proc = fdi("sim", str(bad), check=False)
    assert proc.returncode == 2 and "noise.measurement: expected a number >= 0 and <= 1000, got -1" in proc.stderr
    proc = fdi("sim", str(PAPER), "--thresholds", str(tmp_path / "missing.json"), check=False)
    assert proc.returncode == 2 and "cannot read thresholds" in proc.stderr


def test_help_teaches() -> None:
    out = fdi("--help").stdout
    assert "examples:" in out and "fdi sim scenarios/paper.toml" in out
    assert "--fault-on" in fdi("sim", "--help").stdout


def test_lockstep_refuses_process_faults(tmp_path: Path) -> None:
    crash = scenario_file(tmp_path / "crash.toml", faults=[{"robot": "m", "kind": "crash", "start": 15.0}])
    proc = fdi("up", str(crash), "--clock", "lockstep", "--runs-dir", str(tmp_path / "runs"), check=False)
    assert proc.returncode == 2 and "crash on m needs the realtime clock" in proc.stderr
    assert not (tmp_path / "runs").exists()


def test_summary_with_an_edge_that_carried_nothing() -> None:
    from fdi.base.loader import load
    from fdi.diagnoser.summary import format_summary

    s = load(PAPER)
    summary = json.loads(
        json.dumps(
            {
                "robots": list(s.ids),
                "faults": [],
                "signature_table": {r: [0, 0, 0] for r in s.ids},
                "events": [],
                "detection_delay_s": dict.fromkeys(s.ids),
                "false_alarms": [],
                "isolated": [],
                "latency_ms": {"m->s1": {"n": 0}},
            }
        )
    )
    assert "WARNING: edge m->s1 received nothing" in format_summary(summary, s)


def test_recording_errors_are_messages_not_tracebacks(tmp_path: Path) -> None:
    proc = fdi("diagnose", str(tmp_path / "nothing.mcap"), check=False)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "nothing.mcap" in proc.stderr


def test_a_failed_service_cause_is_read_from_the_end_of_its_log(tmp_path: Path) -> None:
    from fdi.deploy.processes import cause

    log = tmp_path / "x.log"
    log.write_text("2026 fdi.agent INFO: ready\nfdi: error: thresholds.json: std must be > 0\n")
    assert cause(log) == "thresholds.json: std must be > 0"
    log.write_text("Traceback (most recent call last):\n  File 'x.py', line 1\nzenoh.ZError: cannot connect\n")
    assert cause(log) == "zenoh.ZError: cannot connect"
    log.write_text("2026 fdi.agent INFO: nothing wrong said here\n")
    assert cause(log) is None
    assert cause(tmp_path / "missing.log") is None


def test_logs_follow_prints_what_is_written_until_the_run_stops(tmp_path: Path) -> None:
    import threading

    from fdi.deploy.control import follow
    from fdi.deploy.state import write_state

    run = tmp_path / "run"
    (run / "logs").mkdir(parents=True)
    # No process of its own: the suite's last check skips this pid and services without one.
    services = [{"name": "m", "pid": None}, {"name": "s1", "pid": None}]
    state = {"status": "running", "supervisor_pid": os.getpid(), "services": services}
    write_state(run, state)
    (run / "logs" / "m.log").write_text("old 1\nold 2\n")
    (run / "logs" / "s1.log").write_text("")
    started = threading.Event()

    def service() -> None:
        started.wait(10)
        with (run / "logs" / "s1.log").open("a") as f:
            f.write("new line\nhalf a li")
            f.flush()
            f.write("ne\n")
        write_state(run, state | {"status": "stopped"})

    writer = threading.Thread(target=service)
    writer.start()
    got = []
    for line in follow(run, None, tail=1, poll_s=0.01):
        got.append(line)
        started.set()
    writer.join()
    assert got == ["m         | old 2", "s1        | new line", "s1        | half a line"]
    with pytest.raises(Exception, match="unknown service 'x'"):
        list(follow(run, "x"))


def test_the_summary_of_a_big_fleet_fits_a_screen_and_names_what_stands_out() -> None:
    """Beyond 20 robots: one line for the signature table, the edges and the timing, the worst named, every verdict."""
    from fdi.base.loader import load
    from fdi.diagnoser.summary import ROWS_SHOWN, format_summary

    s = load(PAPER)
    ids = ["m", *(f"r{i}" for i in range(1, 100))]
    timing = {r: {"ticks": 2000, "late_ticks": 0, "lag_ms_p50": 0.2, "lag_ms_p99": 3.0, "lag_ms_max": 9.0,
                  "stale_ticks": 0} for r in ids}  # fmt: skip
    timing["r42"] |= {"late_ticks": 17, "lag_ms_p99": 40.0}
    latency = {f"m->{r}": {"n": 2000, "p50": 1.0, "p99": 4.0, "transport_p50_ms": 1.0, "emulated_mean_ms": 0.0}
               for r in ids[1:]}  # fmt: skip
    latency["m->r7"] |= {"p99": 55.0}
    latency["m->r9"] = {"n": 0}
    late = [{"kind": "late", "t": 1.0 + i, "robot": f"r{i}"} for i in range(1, 31)]
    summary = {
        "robots": ids,
        "faults": [{"robot": "r7", "kind": "offset", "target": "x", "magnitude": 0.5, "start": 15.0}],
        "signature_table": {r: [1 if r in ("m", c) else 0 for c in ids] for r in ids},
        "events": [*late, {"kind": "isolated", "t": 15.3, "robot": "r7", "signature": [0] * 200}],
        "detection_delay_s": {r: (0.31 if r == "r7" else None) for r in ids},
        "false_alarms": [],
        "isolated": ["r7"],
        "latency_ms": latency,
        "timing": timing,
    }
    text = format_summary(summary, s)
    lines = text.splitlines()
    assert len(lines) < 3 * ROWS_SHOWN + 10, text
    assert "signature table: 100 faults x 100 reference residuals (in summary.json); a fault fires 1 to 100" in text
    assert "isolated  r7" in text and "result: isolated r7 (injected on r7)" in text
    assert "... and 10 more timing events (late) in summary.json" in text
    assert "detection delay: r7 0.31 s; the other 99: -" in text
    assert "edge latency, 98 edges:" in text and "worst p99 55.00 ms (m->r7)" in text
    assert "WARNING: 1 of 99 edges received nothing: m->r9" in text
    assert "timing, 100 robots: 200000 ticks, 17 late (0.0 %), worst lag p99 40.0 ms (r42)" in text
    assert "timing r42: 2000 ticks, 17 late" in text and "timing r41" not in text
    small = format_summary(summary | {"robots": ids[:3]}, s)
    assert "fault on" in small  # up to 20 robots: the table itself
