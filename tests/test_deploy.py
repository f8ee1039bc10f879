"""Multiprocess tests: the scenario deployed as real processes talking over Zenoh on loopback.

Every test starts `fdi up` (router, recorder, diagnoser, one process per robot),
waits on real readiness signals (the process's own exit, its stderr line, Zenoh
liveliness), and checks afterwards that every process it started is gone.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fdi.agents.sim import simulate
from fdi.base.scenario import Scenario
from fdi.bench.fleet import isolation_latencies_ms
from fdi.deploy.processes import group_alive, pid_alive, wait_pid_exit
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.codec import decode, encode
from fdi.protocol.messages import Command, Steps
from fdi.recorder.reader import iter_messages, read_recording
from fdi.recorder.scanner import has_footer

from .helpers import (
    PAPER,
    ROOT,
    SPEED,
    assert_all_gone,
    assert_realtime_equals_the_simulator,
    fdi,
    fleet_session,
    kill_as_it_runs,
    offline,
    run_dirs,
    scenario_file,
    sim_summary,
    supervisor_stopped_after,
    up_background,
    up_json,
)

pytestmark = pytest.mark.multiprocess


@pytest.mark.parametrize("faulty", ["m", "s1", "s2"])
def test_up_isolates_the_faulty_robot(tmp_path: Path, paper_thresholds_file: Path, faulty: str) -> None:
    extra = ("--fault-on", faulty) if faulty != "m" else ()
    out, run_dir = up_json(tmp_path / "runs", paper_thresholds_file, *extra)
    if assert_realtime_equals_the_simulator(out, run_dir, paper_thresholds_file):
        # ... and `fdi sim` isolates the paper's fault wherever it is (tests/test_paper.py).
        assert out["isolated"] == [faulty], out["events"]
        assert out["false_alarms"] == []
    # Every robot reports how late its ticks ran.
    for robot in ("m", "s1", "s2"):
        assert {"ticks", "late_ticks", "lag_ms_p50", "lag_ms_p99", "lag_ms_max"} <= set(out["timing"][robot])
    # The same schema as `fdi sim --json`, plus latency and counts.
    for key in ("robots", "signature_table", "faults", "events", "isolated", "false_alarms", "detection_delay_s"):
        assert key in out
    assert out["signature_table"] == {"m": [1, 1, 1], "s1": [0, 1, 1], "s2": [0, 0, 1]}
    iso = next(e for e in out["events"] if e["kind"] == "isolated")
    # Fault at 15 s: the local rule isolates at the faulty robot's own innovation alarm, at once.
    assert iso["robot"] == faulty and 15.0 <= iso["t"] <= 15.5
    # ... and names it: an offset of 0.5 m in x from t = 15 s (fdi.diagnoser.identify), within a second.
    named = next(e for e in out["events"] if e["kind"] == "identified")
    assert named["robot"] == faulty and named["channel"] == "offset:x" and named["t"] - iso["t"] <= 1.0
    (found,) = out["identified"]
    assert (found["robot"], found["kind"], found["target"]) == (faulty, "offset", "x"), found
    assert abs(found["magnitude"] - 0.5) < 0.1 and found["low"] < found["magnitude"] < found["high"]
    # ... and the verdict leaves the diagnoser milliseconds after its step was due (fdi bench measures it).
    latencies = isolation_latencies_ms(out)
    assert latencies and 0.0 < latencies[0] < 1000.0, latencies
    # Six separate OS processes, each ended cleanly.
    services = out["services"]
    assert set(services) == {"router", "recorder", "diagnoser", "m", "s1", "s2"}
    assert len({s["pid"] for s in services.values()}) == 6
    assert all(s["exit_code"] == 0 for s in services.values()), services
    # Measured per-edge latency is reported for every link that carries messages.
    assert {"m->s1", "s1->s2", "m->diagnoser", "s1->diagnoser", "s2->diagnoser"} <= set(out["latency_ms"])
    assert out["latency_ms"]["m->s1"]["n"] > 2900
    # A pose every step from the robots that have followers; the steps in batches of 10 for the diagnoser, but
    # the faulty robot sends its urgent steps at once, and every robot its steps up to them (the diagnoser's
    # Flush): the verdict does not wait for a batch.
    assert {r: sent["pose"] for r, sent in out["messages"].items()} == {"m": 3000, "s1": 3000, "s2": 0}
    # The recording holds every batch the robots sent, so every step (the poses repeat them).
    rec = read_recording(run_dir / "recording.mcap")
    assert rec.complete
    # 300 batches of 10, and early ones: each urgent step's, and a Flush makes every robot send what it has up
    # to that step, then each of its steps up to it alone; a robot that was behind when the Flush came (a busy
    # machine) sends one a step until it catches up. Not one batch a step.
    assert all(300 <= sent["steps"] <= 360 for sent in out["messages"].values()), out["messages"]
    for robot, sent in out["messages"].items():
        assert rec.messages[f"fdi/{rec.fleet}/{robot}/steps"] == sent["steps"]
        assert f"fdi/{rec.fleet}/{robot}/pose" not in rec.messages
    ends: dict[str, set[int]] = {r: set() for r in ("m", "s1", "s2")}
    lag_ms: dict[str, dict[int, float]] = {r: {} for r in ends}
    for m in iter_messages(run_dir / "recording.mcap"):
        if m.key.endswith("/steps") and isinstance(batch := decode(m.payload).msg, Steps):
            ends[batch.robot].add(batch.steps[-1].k)
            lag_ms[batch.robot].update((s.k, s.lag_ms) for s in batch.steps)
    due = round(iso["t"] / rec.scenario.te)
    # The faulty robot's batch ends at its urgent step; the others' as the Flush reaches them: within a few
    # steps of the diagnoser's verdict (the Flush leaves before it, as the urgent step arrives), not at the
    # next multiple of 10. On a quiet machine the verdict leaves within a step; a busy one delays both.
    assert due in ends[faulty], f"{faulty}: no batch ends at its urgent step {due}"
    flushed = due + math.ceil(latencies[0] / (1e3 * rec.scenario.te))

    def behind(r: str) -> int:  # steps the robot itself ran late then: a Flush waits for its next step
        worst = max((lag_ms[r].get(k, 0.0) for k in range(due, flushed + 10)), default=0.0)
        return math.ceil(worst / (1e3 * rec.scenario.te))

    late = {
        r: (sorted(e for e in ends[r] if e >= due)[:3], behind(r))
        for r in ends
        if not any(due <= e <= flushed + 4 + behind(r) for e in ends[r])
    }
    assert not late, f"no batch ends soon after step {due} (verdict out at step {flushed}; ends, steps behind): {late}"
    assert rec.trace.counts() == {r: {"truth": 3000, "state": 3000, "residual": 3000} for r in ("m", "s1", "s2")}
    assert rec.faults == tuple(f for f in rec.scenario.faults)
    assert [f.robot for f in rec.faults] == [faulty]


def test_recording_is_read_by_diagnose_and_plot(tmp_path: Path, paper_thresholds_file: Path) -> None:
    out, run_dir = up_json(tmp_path / "runs", paper_thresholds_file, "--fault-on", "s1")
    rec_path = run_dir / "recording.mcap"
    again = json.loads(fdi("diagnose", str(rec_path), "--thresholds", str(paper_thresholds_file), "--json").stdout)
    # The recording holds every residual the diagnoser judged, so offline the diagnosis is the live one,
    # unless the live diagnoser declared a robot silent (from when residuals arrived, which no file keeps).
    if not any(e["kind"] == "silent" for e in out["events"]):
        assert [(e["kind"], e["t"]) for e in again["events"]] == [(e["kind"], e["t"]) for e in out["events"]]
        assert again["isolated"] == out["isolated"]
    files = fdi(
        "plot", str(rec_path), "-o", str(tmp_path / "plots"), "--thresholds", str(paper_thresholds_file)
    ).stdout.split()
    assert sorted(Path(f).name for f in files) == ["controls.png", "positions.png", "residuals.png", "trajectories.png"]
    # A recorder killed mid-file leaves chunks that `fdi recover` turns into a valid file.
    cut = tmp_path / "cut.mcap"
    data = rec_path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert not has_footer(cut)
    msg = fdi("recover", str(cut), "-o", str(tmp_path / "fixed.mcap")).stdout
    assert "messages" in msg and has_footer(tmp_path / "fixed.mcap")
    fixed = read_recording(tmp_path / "fixed.mcap")
    assert fixed.complete and 0 < fixed.total < read_recording(rec_path).total


IMPAIRED = [
    {"from": "m", "to": "s1", "delay": 0.03, "jitter": 0.02, "loss": 0.2},
    {"from": "s2", "to": "diagnoser", "loss": 0.1},
]


def test_lockstep_matches_the_simulator_exactly(tmp_path: Path, paper_thresholds_file: Path) -> None:
    # Impaired links too: delay, jitter and loss are drawn identically in both.
    scenario = scenario_file(tmp_path / "impaired.toml", links=IMPAIRED)
    out, run_dir = up_json(
        tmp_path / "runs", paper_thresholds_file, "--clock", "lockstep", "--seed", "3", scenario=scenario
    )
    rec = read_recording(run_dir / "recording.mcap")
    sim = simulate(rec.scenario)
    assert rec.scenario.seed == 3
    for robot in rec.scenario.ids:
        a, b = rec.trace.robots[robot], sim.robots[robot]
        assert len(a.residual) == len(b.residual) == 3000
        np.testing.assert_array_equal(a.ref(), b.ref())
        np.testing.assert_array_equal(a.innov(), b.innov())
        np.testing.assert_array_equal(a.x(), b.x())
        np.testing.assert_array_equal(a.u(), b.u())
    sim_out = json.loads(
        fdi("sim", str(scenario), "--seed", "3", "--json", "--thresholds", str(paper_thresholds_file)).stdout
    )
    assert out["diagnoser_received"]["s2"] == 3000 and out["latency_ms"]["s2->diagnoser"]["lost"] > 200

    assert offline(out["events"]) == sim_out["events"]
    assert offline(out["alarms"]) == sim_out["alarms"]


def test_link_delay_delays_the_downstream_alarm(tmp_path: Path, paper: Scenario, paper_thresholds: Thresholds) -> None:
    # The undelayed fleet's delays are the simulator's (a realtime run equals it: test_up_isolates_the_faulty_robot);
    # the delayed one calibrates its own thresholds, as a user's run of it would.
    delayed = scenario_file(tmp_path / "delayed.toml", links=[{"from": "m", "to": "s1", "delay": 0.1}])
    runs = tmp_path / "runs"
    out = json.loads(fdi("up", str(delayed), "--json", "--speed", SPEED, "--runs-dir", str(runs), "--no-plots").stdout)
    (run_dir,) = run_dirs(runs)
    assert_all_gone(run_dir)
    outs = {"base": sim_summary((paper, paper_thresholds, paper.seed)), "delayed": out}
    d0, d1 = outs["base"]["detection_delay_s"], outs["delayed"]["detection_delay_s"]
    assert outs["delayed"]["isolated"] == ["m"] and outs["delayed"]["false_alarms"] == []
    shift = d1["s1"] - d0["s1"]
    print(f"\ns1 alarm: {d0['s1']:.3f} s -> {d1['s1']:.3f} s after the onset with 100 ms on m->s1 (+{shift:.3f} s)")
    assert d1["m"] == pytest.approx(d0["m"], abs=0.02)
    assert 0.07 <= shift <= 0.25
    assert d1["s2"] - d0["s2"] >= 0.07
    emulated = outs["delayed"]["latency_ms"]["m->s1"]
    assert emulated["emulated_mean_ms"] == pytest.approx(100.0)
    assert emulated["p50"] >= 100.0


def test_ctrl_c_shuts_down_cleanly_with_a_finished_recording(tmp_path: Path, paper_thresholds_file: Path) -> None:
    runs = tmp_path / "runs"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "fdi.cli",
            "up",
            str(PAPER),
            "--speed",
            "1",
            "--runs-dir",
            str(runs),
            "--thresholds",
            str(paper_thresholds_file),
            "--no-plots",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        assert proc.stderr is not None
        for line in proc.stderr:  # readiness: the supervisor's own announcement
            if "processes ready" in line:
                break
        else:
            pytest.fail("fdi up never became ready")
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130
    (run_dir,) = run_dirs(runs)
    assert_all_gone(run_dir)
    assert has_footer(run_dir / "recording.mcap")
    assert read_recording(run_dir / "recording.mcap").complete


def test_process_that_fails_to_start_gives_a_clear_error(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    from fdi.base.loader import load
    from fdi.deploy.plan import UpOptions
    from fdi.deploy.supervisor import up

    bad = tmp_path / "other-fleet.json"
    bad.write_text(
        json.dumps(
            {"format": "fdi-thresholds/2", "scenario": "x", "robots": ["a"], "warmup": 5, "runs": 1, "channels": {}}
        )
    )
    runs = tmp_path / "runs"
    # `fdi up` reads the file before it starts anything, and names it.
    proc = fdi("up", str(PAPER), "--runs-dir", str(runs), "--thresholds", str(bad), check=False, timeout=120)
    assert proc.returncode == 2
    assert f"{bad}: robots: thresholds are for ['a'], the scenario has ['m', 's1', 's2']" in proc.stderr
    assert not runs.exists()  # nothing was started
    # A service that fails before it is ready (the same file, past the CLI) stops the run: one line
    # with the cause its log gives and the log's place.
    code, _ = up(load(PAPER), UpOptions(scenario_path=PAPER, thresholds=bad, runs_dir=runs, progress=False))
    assert code == 1
    (run_dir,) = run_dirs(runs)
    (line,) = [ln for ln in capfd.readouterr().err.splitlines() if ln.startswith("fdi up: error:")]
    assert line == (
        f"fdi up: error: diagnoser exited with code 2 before it was ready: {bad}: robots: thresholds are for "
        f"['a'], the scenario has ['m', 's1', 's2'] (log: {run_dir / 'logs' / 'diagnoser.log'})"
    )
    assert "thresholds are for ['a']" in (run_dir / "logs" / "diagnoser.log").read_text()
    assert_all_gone(run_dir)


def test_detached_ps_logs_inject_down(tmp_path: Path, paper_thresholds_file: Path) -> None:
    import zenoh

    from fdi.protocol import keys
    from fdi.protocol.codec import decode
    from fdi.protocol.messages import Event, Report
    from fdi.protocol.transport import client_config, open_session

    runs = tmp_path / "runs"
    restartable = scenario_file(tmp_path / "restart.toml", {"deploy.restart": "on-failure", "deploy.max_restarts": 2})
    out = fdi(
        "up",
        "-d",
        "--no-secure",  # its probes below publish where only deploy or a robot may in a secure run
        str(restartable),
        "--no-faults",
        "--speed",
        "1",
        "--runs-dir",
        str(runs),
        "--thresholds",
        str(paper_thresholds_file),
        "--no-plots",
        timeout=120,
    ).stdout
    assert "started paper in the background" in out
    run_dir = (runs / "latest").resolve()
    state = json.loads((run_dir / "state.json").read_text())
    try:
        table = fdi("ps", "--runs-dir", str(runs)).stdout
        for name in ("router", "recorder", "diagnoser", "m", "s1", "s2"):
            assert any(line.startswith(name) and "running" in line for line in table.splitlines()), table
        assert "ready" in fdi("logs", "m", "--runs-dir", str(runs)).stdout

        decided = threading.Event()
        seen: list[Event] = []
        restarted = threading.Event()

        def on_event(sample: zenoh.Sample) -> None:
            msg = decode(sample.payload.to_bytes()).msg
            if isinstance(msg, Event):
                seen.append(msg)
                if msg.kind in ("isolated", "ambiguous"):
                    decided.set()

        def on_alive(sample: zenoh.Sample) -> None:
            if str(sample.key_expr).endswith("/s2") and sample.kind == zenoh.SampleKind.PUT:
                restarted.set()

        # A fault injected into s2 late in the run must survive s2's restart below.
        fdi("inject", "s2", "--kind", "offset", "--magnitude", "0.3", "--start", "29.5", "--runs-dir", str(runs))
        with open_session(client_config(state["router"])) as session:
            sub = session.declare_subscriber(keys.diagnosis(state["fleet"]), on_event)
            # Malformed payloads are rejected, counted and logged; nobody crashes.
            session.put(keys.steps(state["fleet"], "m"), b"\x93garbage")
            session.put(keys.command(state["fleet"], "s1"), b"\x81\xa1v\x07")
            # One that decodes but asks what s1 cannot do (an accommodation without its onset): refused and counted.
            refused = Command("s1", "accommodate", {"kind": "offset", "target": "x", "magnitude": 0.5})
            session.put(keys.command(state["fleet"], "s1"), encode(refused, 0, time.time()))
            bad = fdi("inject", "s1", "--kind", "offset", "--runs-dir", str(runs), check=False)
            assert bad.returncode == 2 and "magnitude: required key is missing" in bad.stderr
            # Timed after the warmup (5 s): a fault during the warmup would be judged only from its aftermath.
            msg = fdi(
                "inject",
                "s1",
                "--kind",
                "offset",
                "--target",
                "x",
                "--magnitude",
                "0.5",
                "--start",
                "6",
                "--runs-dir",
                str(runs),
            ).stdout
            assert "sent inject" in msg
            assert decided.wait(40), [e.kind for e in seen]
            # The first decision is about the injected fault, before anything else happens.
            first = next(e for e in seen if e.kind in ("isolated", "ambiguous"))
            assert (first.kind, first.robot) == ("isolated", "s1")
            # The restart policy: a robot killed from outside is started again (from its initial
            # state, which the diagnoser may well flag: a rebooted robot is off its path).
            s2 = next(s for s in state["services"] if s["name"] == "s2")
            live = session.liveliness().declare_subscriber(keys.alive_all(state["fleet"]), on_alive)
            reinjected = threading.Event()

            def on_report(sample: zenoh.Sample) -> None:
                msg = decode(sample.payload.to_bytes()).msg
                if isinstance(msg, Report) and "injected" in msg.data and restarted.is_set():
                    reinjected.set()

            reports = session.declare_subscriber(keys.report(state["fleet"], "s2"), on_report)
            os.killpg(s2["pid"], signal.SIGKILL)
            assert restarted.wait(30), "s2 was not restarted"
            # Deploy sends the restarted s2 the fault injected into it before; s2 confirms it.
            assert reinjected.wait(30), "the restarted s2 did not get its fault back"
            for z in (live, reports, sub):
                z.undeclare()
        assert "stopped" in fdi("down", "--runs-dir", str(runs)).stdout
    finally:
        if pid_alive(state["supervisor_pid"]):
            os.kill(state["supervisor_pid"], signal.SIGINT)
            wait_pid_exit(state["supervisor_pid"], 60)
    assert_all_gone(run_dir)
    final = json.loads((run_dir / "state.json").read_text())
    assert next(s for s in final["services"] if s["name"] == "s2")["restarts"] == 1
    summary = json.loads((run_dir / "summary.json").read_text())
    assert any(f["robot"] == "s1" and f["kind"] == "offset" for f in summary["faults"])
    assert summary["rejected"] == {f"fdi/{state['fleet']}/m/steps": 1}
    s2_log = (run_dir / "logs" / "s2.log").read_text()
    assert s2_log.count("injecting Fault(robot='s2', kind='offset'") == 2, s2_log  # before and after the restart
    s1_log = (run_dir / "logs" / "s1.log").read_text()
    assert "rejected payload #1 on fdi/" in s1_log
    assert f"refused command #2 on {keys.command(state['fleet'], 's1')}: accommodate: " in s1_log, s1_log
    assert has_footer(run_dir / "recording.mcap")
    assert not (run_dir / "plots").exists()  # --no-plots reaches the detached supervisor


def test_a_crashed_robot_is_declared_silent_and_isolated(tmp_path: Path, paper_thresholds_file: Path) -> None:
    crash = scenario_file(tmp_path / "crash.toml", faults=[{"robot": "s1", "kind": "crash", "start": 15.0}])
    out, _ = up_json(tmp_path / "runs", paper_thresholds_file, scenario=crash)
    events = [(e["kind"], e.get("robot")) for e in out["events"]]
    # In the defined order: s2's inputs go stale (late), s1 is silent, then lost and blamed.
    assert [ev for ev in events if ev[0] != "late"][:4] == [
        ("silent", "s1"),
        ("lost", "s1"),
        ("detected", "s1"),
        ("isolated", "s1"),
    ]
    assert ("late", "s2") in events and not any(a["robot"] == "s2" for a in out["alarms"])
    assert out["crashed"] == ["s1"]
    assert out["services"]["s1"]["exit_code"] == 70
    assert all(s["exit_code"] == 0 for name, s in out["services"].items() if name != "s1")
    assert out["messages"]["s1"]["pose"] == 1500  # a pose every step until it crashed


def test_a_robot_stopped_for_a_second_is_late_and_not_blamed(tmp_path: Path, paper_thresholds_file: Path) -> None:
    import zenoh

    from fdi.protocol import keys
    from fdi.protocol.codec import decode
    from fdi.protocol.messages import Progress

    short = scenario_file(tmp_path / "short.toml", faults=[], duration=16.0)
    runs = tmp_path / "runs"
    argv = ["up", str(short), "--json", "--speed", "1", "--runs-dir", str(runs)]
    proc = subprocess.Popen(
        [sys.executable, "-m", "fdi.cli", *argv, "--thresholds", str(paper_thresholds_file), "--no-plots"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    s1_pid = None
    try:
        assert proc.stderr is not None
        for line in proc.stderr:  # readiness: the supervisor's own announcement
            if "processes ready" in line:
                break
        else:
            pytest.fail("fdi up never became ready")
        state = json.loads(((runs / "latest").resolve() / "state.json").read_text())
        s1_pid = next(s["pid"] for s in state["services"] if s["name"] == "s1")
        reached = threading.Event()

        def on_progress(sample: zenoh.Sample) -> None:
            msg = decode(sample.payload.to_bytes()).msg
            if isinstance(msg, Progress) and msg.service == "s1" and msg.t >= 7.0:
                reached.set()

        with fleet_session(state) as session:
            sub = session.declare_subscriber(keys.progress(state["fleet"]), on_progress)
            assert reached.wait(60), "s1 never reached t = 7 s"
            sub.undeclare()
        os.kill(s1_pid, signal.SIGSTOP)
        time.sleep(1.0)  # the experiment itself: s1's process is stopped for one second
        os.kill(s1_pid, signal.SIGCONT)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if s1_pid is not None and pid_alive(s1_pid):
            os.kill(s1_pid, signal.SIGCONT)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0
    out = json.loads(stdout)
    kinds = [(e["kind"], e.get("robot")) for e in out["events"]]
    # Timing conditions, reported as such: s1 fell silent, s2 held s1's stale state meanwhile.
    assert ("silent", "s1") in kinds and ("resumed", "s1") in kinds, kinds
    assert ("late", "s2") in kinds, kinds
    # Nobody is blamed: no alarm, no detection, no false alarm.
    assert out["alarms"] == [] and out["false_alarms"] == [] and out["isolated"] == []
    assert not any(k in ("detected", "isolated", "ambiguous", "lost") for k, _ in kinds)
    assert out["timing"]["s1"]["lag_ms_max"] >= 900.0
    assert out["timing"]["s1"]["ticks"] == 1600 and out["complete"] is True
    (run_dir,) = run_dirs(runs)
    assert_all_gone(run_dir)


def test_a_killed_supervisor_leaves_no_orphans(tmp_path: Path, paper_thresholds_file: Path) -> None:
    runs = tmp_path / "runs"
    out = fdi("up", "-d", str(PAPER), "--no-faults", "--runs-dir", str(runs), "--thresholds",
              str(paper_thresholds_file), timeout=120).stdout  # fmt: skip
    assert "started paper in the background" in out
    run_dir = (runs / "latest").resolve()
    state = json.loads((run_dir / "state.json").read_text())
    pids = {s["name"]: s["pid"] for s in state["services"]}
    assert set(pids) == {"router", "recorder", "diagnoser", "m", "s1", "s2"} and all(pids.values())
    try:
        os.kill(state["supervisor_pid"], signal.SIGKILL)
        # Each service notices within PARENT_POLL_S that its parent is gone and shuts down cleanly.
        for name, pid in pids.items():
            assert wait_pid_exit(pid, 15.0), f"{name} (pid {pid}) outlived its supervisor"
            # An exited orphan stays a zombie (its group "alive") until init reaps it: no signal for that.
            deadline = time.monotonic() + 10.0
            while group_alive(pid) and time.monotonic() < deadline:
                time.sleep(0.05)
            assert not group_alive(pid), f"{name}'s process group outlived its supervisor"
        assert "supervisor pid" in (run_dir / "logs" / "m.log").read_text()
        # The diagnoser's own summary says the run was cut short.
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["complete"] is False and "its supervisor is gone" in summary["incomplete_reason"]
        # `fdi down` still finds the run, stops nothing more and marks it stopped.
        msg = fdi("down", "--runs-dir", str(runs)).stdout
        assert "is not running" in msg
        assert json.loads((run_dir / "state.json").read_text())["status"] == "stopped"
    finally:
        for pid in pids.values():
            if pid_alive(pid):
                os.killpg(pid, signal.SIGKILL)


PARENT_OF_UP = """
import os, subprocess, sys
env = dict(os.environ, FDI_PARENT_PID=str(os.getpid()))  # what fdi.deploy.child gives a sweep's deployment
with open(sys.argv[4], "w") as err:
    up = subprocess.Popen([sys.executable, "-m", "fdi.cli", "up", sys.argv[1], "--no-faults", "--no-plots", "--json",
                           "--runs-dir", sys.argv[2], "--thresholds", sys.argv[3]], env=env, stdout=subprocess.DEVNULL,
                          stderr=err)
print(up.pid, flush=True)
up.wait()
"""


def test_a_deployment_whose_parent_dies_shuts_down_cleanly(tmp_path: Path, paper_thresholds_file: Path) -> None:
    """A deployment an experiment started (a sweep's shard on a dask worker) stops, as on Ctrl-C, once its parent
    is killed: nothing keeps running beside the deployment dask starts again elsewhere."""
    runs, err = tmp_path / "runs", tmp_path / "up.err"
    argv = [sys.executable, "-c", PARENT_OF_UP, str(PAPER), str(runs), str(paper_thresholds_file), str(err)]
    parent = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert parent.stdout is not None
        up_pid = int(parent.stdout.readline())
        state: dict[str, Any] = {}
        deadline = time.monotonic() + 60.0
        while state.get("status") != "running" and time.monotonic() < deadline:
            time.sleep(0.1)  # the run folder's state file is the readiness signal of a process not ours
            try:
                state = json.loads((runs / "latest" / "state.json").read_text())
            except (OSError, ValueError):
                state = {}
        assert state.get("status") == "running", err.read_text()[-2000:]
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=10)
        assert wait_pid_exit(up_pid, 15.0), "fdi up outlived the process that started it"  # the run is 30 s
        assert "parent pid" in err.read_text() and "is gone" in err.read_text()
        (run_dir,) = run_dirs(runs)
        assert_all_gone(run_dir)
        assert json.loads((run_dir / "state.json").read_text())["status"] == "stopped"
    finally:
        if group_alive(parent.pid):
            os.killpg(parent.pid, signal.SIGKILL)


def test_down_stops_the_listed_services_when_the_supervisor_is_gone(tmp_path: Path) -> None:
    from fdi.deploy.control import down
    from fdi.deploy.state import write_state

    fleet = "orphans-1"
    # Stand-ins for services that ignore their parent: fdi.cli and the fleet on their command line.
    sleepers = [
        subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)", "fdi.cli", "--fleet", fleet],
                         start_new_session=True)
        for _ in range(2)
    ]  # fmt: skip
    stranger = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True)
    try:
        services = [{"name": f"r{i}", "kind": "robot", "pid": p.pid} for i, p in enumerate(sleepers)]
        services.append({"name": "reused", "kind": "robot", "pid": stranger.pid})  # a pid reused by someone else
        write_state(tmp_path, {"status": "running", "supervisor_pid": os.getpid(), "fleet": fleet,
                               "services": services})  # fmt: skip
        msg = down(tmp_path)
        assert "was gone; stopped r0, r1" in msg
        assert all(p.wait(timeout=15) == -signal.SIGTERM for p in sleepers)
        assert stranger.poll() is None  # not ours: left alone
        assert json.loads((tmp_path / "state.json").read_text())["status"] == "stopped"
    finally:
        for p in [*sleepers, stranger]:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)


#: Rounds of the fuzz test below: 20 bogus messages each (and 40 replays), 10,040 in all.
ROUNDS = 500


def test_impossible_messages_on_every_key_change_nothing(tmp_path: Path, paper_thresholds_file: Path) -> None:
    import math

    import zenoh

    from fdi.protocol import keys
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Pose, Report, Start, Step, Steps, Summary
    from fdi.protocol.transport import client_config, open_session

    runs = tmp_path / "runs"
    # Plain mode: what is tested is that the checks by meaning hold without authentication.
    out = fdi("up", "-d", "--no-secure", str(PAPER), "--speed", SPEED, "--runs-dir", str(runs), "--thresholds",
              str(paper_thresholds_file), "--no-plots", timeout=120).stdout  # fmt: skip
    assert "started paper in the background" in out
    launched = time.time()  # the fleet's step 0 is at about this time or later
    run_dir = (runs / "latest").resolve()
    state = json.loads((run_dir / "state.json").read_text())
    fleet, sup = state["fleet"], state["supervisor_pid"]
    x = (0.1, 0.2, 0.3, 0.5)
    nan4 = (math.nan,) * 4

    def step(r: str, k: int, **kw: Any) -> Step:
        s = Step(r, k, k * 0.01, x, (0.0, 0.1), x, (0.0, 0.1), x, (0.0, 0.0), 1.0, True, x)
        return Step(**{f: kw.get(f, getattr(s, f)) for f in Step.__slots__})  # type: ignore[arg-type]

    sent = 0
    with supervisor_stopped_after(sup):
        with open_session(client_config(state["router"])) as session:
            block = zenoh.CongestionControl.BLOCK  # every message delivered, so every one is counted

            def put(key: str, msg: Any, i: int) -> None:
                session.put(key, encode(msg, i, time.time()), congestion_control=block)

            # Real messages, kept to be replayed verbatim later.
            real: dict[str, list[bytes]] = {keys.pose(fleet, "m"): [], keys.steps(fleet, "s2"): []}
            got_real = threading.Event()

            def keep(sample: zenoh.Sample) -> None:
                kept = real[str(sample.key_expr)]
                if len(kept) < 20:
                    kept.append(sample.payload.to_bytes())
                if all(len(v) == 20 for v in real.values()):
                    got_real.set()

            taps = [session.declare_subscriber(key, keep) for key in real]
            assert got_real.wait(30), "no real messages to replay"
            for tap in taps:
                tap.undeclare()

            garbage = np.random.default_rng(7)
            for i in range(ROUNDS):
                k = 10 + i
                for r in ("m", "s1"):  # what followers read: NaN poses, steps from beyond the run or the future
                    u = (0.0, 0.0)
                    # At least 5 s (1,500 steps at speed 3) ahead of the fleet's clock, but inside the run.
                    ahead = min(2999, int((time.time() - launched) * 300) + 1500)
                    put(keys.pose(fleet, r), Pose(r, k, k * 0.01, nan4, u, x, u), i)
                    put(keys.pose(fleet, r), Pose(r, 10**9, 1e7, x, u, x, u), i)
                    put(keys.pose(fleet, r), Pose(r, ahead, ahead * 0.01, x, u, x, u), i)
                for r in ("m", "s1", "s2"):  # what the diagnoser reads: residuals that cannot be
                    bad = Steps(r, (step(r, k, ref=nan4), step(r, k + 1)))
                    gap = Steps(r, (step(r, k), step(r, k + 5)))
                    put(keys.steps(fleet, r), bad, i)
                    put(keys.steps(fleet, r), gap, i)
                    put(keys.steps(fleet, r), Steps(r, (step(r, 10**6),)), i)
                put(keys.start(fleet), Start(time.time() + 3600, "realtime"), i)
                put(keys.report(fleet, "s2"), Report("s2", {"sent": {}}), i)  # no counts
                put(keys.summary(fleet), Summary(fleet, {"forged": True}), i)  # would have ended the run
                for key in (
                    keys.pose(fleet, "m"),
                    keys.pose(fleet, "s1"),
                    *(keys.steps(fleet, r) for r in ["m", "s1", "s2"]),
                ):
                    # Bytes that are no message at all (random lengths, random content).
                    junk = garbage.bytes(int(garbage.integers(0, 300)))
                    session.put(key, junk, congestion_control=block)
                sent += 20
            for key, payloads in real.items():  # replayed: steps the robots are already past
                for payload in payloads:
                    session.put(key, payload, congestion_control=block)
            flood_ended = time.time()
        assert wait_pid_exit(sup, 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["complete"] and summary["isolated"] == ["m"] and summary["false_alarms"] == []
    assert "forged" not in summary  # the supervisor took the diagnoser's summary, not the 200 forged ones
    # Nobody went silent. The flood itself (10,000 messages in a few seconds, on 2 cores shared with another
    # test) may stale a follower's inputs while it lasts: that is a timing condition on its edge, never a fault.
    until = (flood_ended - summary["t0"]) * float(SPEED) + 3.0  # + the 1 s window of mean staleness, + 2 s
    timing = [e for e in summary["events"] if e["kind"] in ("late", "link", "silent", "lost")]
    assert all(e["kind"] in ("late", "link") and e["t"] <= until for e in timing), (until, timing)
    final = json.loads((run_dir / "state.json").read_text())
    assert all(s["exit_code"] == 0 for s in final["services"]), final["services"]
    # Every refusal is counted where it happened, by key; together they are every message sent.
    by = summary["rejected_by"]
    n = ROUNDS
    assert sent >= 10_000
    assert by["s1"][keys.pose(fleet, "m")] == 4 * n + 20 and by["s2"][keys.pose(fleet, "s1")] == 4 * n
    assert by["diagnoser"] == {
        keys.steps(fleet, "m"): 4 * n,
        keys.steps(fleet, "s1"): 4 * n,
        keys.steps(fleet, "s2"): 4 * n + 20,  # and the replayed batches
        keys.start(fleet): n,
        keys.report(fleet, "s2"): n,
    }
    # The recorder keeps what it cannot decode as it came (it records the wire), and counts it.
    assert by["recorder"][keys.steps(fleet, "m")] >= n
    assert by["deploy"][keys.summary(fleet)] == n  # the supervisor refused every forged summary
    assert sum(n for counts in by.values() for n in counts.values()) >= sent - n  # robots refuse the starts too


def test_a_robot_killed_mid_run_is_diagnosed_and_the_run_goes_on(tmp_path: Path, paper_thresholds_file: Path) -> None:
    runs = tmp_path / "runs"
    run_dir, state = up_background(runs, PAPER, "--no-faults", "--speed", SPEED, "--thresholds",
                                   str(paper_thresholds_file))  # fmt: skip
    sup = state["supervisor_pid"]
    with supervisor_stopped_after(sup):
        kill_as_it_runs(run_dir, "s1", [(6.0, "s1")])  # restart = "no": nobody brings it back
        assert wait_pid_exit(sup, 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    # The run went to its end, said honestly that it is incomplete, and diagnosed the crash.
    assert summary["complete"] is False and summary["incomplete_reason"] == "s1 exited with code -9"
    (crash,) = summary["faults"]
    assert crash["robot"] == "s1" and crash["kind"] == "crash" and 6.0 <= crash["start"] <= 15.0
    kinds = [(e["kind"], e.get("robot")) for e in summary["events"]]
    assert ("silent", "s1") in kinds and ("lost", "s1") in kinds
    assert summary["isolated"] == ["s1"] and summary["false_alarms"] == []
    assert {n: s["exit_code"] for n, s in summary["services"].items()} == {
        "router": 0, "recorder": 0, "diagnoser": 0, "m": 0, "s1": -9, "s2": 0,
    }  # fmt: skip
    assert read_recording(run_dir / "recording.mcap").complete


def test_secure_mode_lets_each_process_publish_only_its_own_keys(tmp_path: Path, paper_thresholds_file: Path) -> None:
    import zenoh

    from fdi.protocol import keys
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Command, Pose, Start, Summary
    from fdi.protocol.transport import client_config, open_session

    runs = tmp_path / "runs"
    out = fdi("up", "-d", "--secure", str(PAPER), "--speed", SPEED, "--runs-dir", str(runs), "--thresholds",
              str(paper_thresholds_file), "--no-plots", timeout=120).stdout  # fmt: skip
    assert "started paper in the background" in out
    run_dir = (runs / "latest").resolve()
    state = json.loads((run_dir / "state.json").read_text())
    fleet, sup, router = state["fleet"], state["supervisor_pid"], state["router"]
    secrets = run_dir / "secrets"
    assert all((secrets / f).stat().st_mode & 0o077 == 0 for f in ("users.txt", "users.json"))
    creds = json.loads((secrets / "users.json").read_text())
    with supervisor_stopped_after(sup):
        # Without credentials, or with a wrong password, nobody connects.
        for user, password in ((None, None), ("m", "not-the-password")):
            with pytest.raises(zenoh.ZError):
                open_session(client_config(router, user, password)).close()
        # An authenticated robot publishes plausible lies on keys that are not its own: the router drops them.
        with open_session(client_config(router, "m", creds["m"])) as session:
            x, u = (0.0, 3.0, 0.0, 0.5), (0.0, 0.0)
            block = zenoh.CongestionControl.BLOCK
            for i in range(100):
                k = 300 + i  # were it let through, s2 would refuse (and count) these as steps gone by
                session.put(keys.pose(fleet, "s1"), encode(Pose("s1", k, k * 0.01, x, u, x, u), i, time.time()),
                            congestion_control=block)  # fmt: skip
            session.put(keys.command(fleet, "s2"), encode(Command("s2", "stop"), 0, time.time()))
            session.put(keys.start(fleet), encode(Start(time.time() + 1.0, "realtime"), 0, time.time()))
            session.put(keys.summary(fleet), encode(Summary(fleet, {"forged": True}), 0, time.time()))
        assert "sent inject" in fdi("inject", "s1", "--kind", "offset", "--target", "y", "--magnitude", "0.001",
                                    "--start", "25", "--runs-dir", str(runs)).stdout  # deploy may  # fmt: skip
        assert wait_pid_exit(sup, 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert "forged" not in summary and summary["complete"]
    assert summary["isolated"] == ["m"] and summary["false_alarms"] == []
    assert summary["diagnoser_received"]["s2"] == 3000  # every step of s2: not stopped by the forged command
    assert any(f["robot"] == "s1" and f["kind"] == "offset" for f in summary["faults"])  # fdi inject got through
    # The forgeries never reached anyone: nothing had to be refused by meaning.
    assert summary["rejected_by"] == {key: {} for key in ["diagnoser", "m", "s1", "s2", "recorder", "deploy"]}


def test_every_service_restarts_into_the_run_and_the_summary_reports_each_gap(tmp_path: Path) -> None:
    """`restart = "on-failure"`: the recorder, the diagnoser, a robot and the router killed in turn.

    Each comes back into the running clock: the recorder takes over its killed
    file, the diagnoser the events published before (from the recorder), the robot
    its last published state and counts. The fault on m is isolated once, before
    the kills, and the summary keeps it; each gap is reported.
    """
    from fdi.protocol.codec import decode
    from fdi.recorder.reader import iter_messages

    changes = {"duration": 24.0, "faults[0].start": 5.5, "deploy.restart": "on-failure", "deploy.max_restarts": 1}
    scenario = scenario_file(tmp_path / "restarts.toml", changes)
    runs = tmp_path / "runs"
    run_dir, state = up_background(runs, scenario, "--speed", "2")
    sup = state["supervisor_pid"]
    kills = [(9.0, "recorder"), (11.0, "diagnoser"), (14.0, "s1"), (17.0, "router")]
    with supervisor_stopped_after(sup):
        kill_as_it_runs(run_dir, "m", kills)
        assert wait_pid_exit(sup, 120), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert [g["service"] for g in summary["gaps"]] == [name for _, name in kills]
    for gap, (t, _) in zip(summary["gaps"], kills, strict=True):
        assert gap["exit_code"] == -9 and t - 1 <= gap["from"] <= gap["to"] <= gap["from"] + 8, gap
    assert all(summary["services"][name]["restarts"] == 1 for _, name in kills)
    assert summary["complete"] is True  # every service reached the end (gaps are reported apart)
    # The isolation at t = 7.5 s was made by the first diagnoser; the second took it over from the recorder.
    isolated = [e for e in summary["events"] if e["kind"] == "isolated"]
    assert isolated and isolated[0]["robot"] == "m" and isolated[0]["t"] < 9.0, summary["events"]
    assert summary["isolated"] == ["m"] and summary["false_alarms"] == []
    assert "events of the run so far taken over" in (run_dir / "logs" / "diagnoser.log").read_text()
    # s1 resumed from its last published step, and its counts go on from what was recorded of it.
    assert "resuming from its step" in (run_dir / "logs" / "s1.log").read_text()
    steps = round(24.0 / 0.01)
    # Not counted: what s1 could not send while it was down, what the recorder (whose counts s1 takes
    # over) did not record while it was down, and what no one could route while the router was down.
    gaps = [g for g in summary["gaps"] if g["service"] in ("s1", "recorder", "router")]
    missed = sum(round((g["to"] - g["from"]) / 0.01) for g in gaps)
    assert steps - missed - 0.05 * steps <= summary["messages"]["s1"]["pose"] < steps, (summary["messages"], gaps)
    # One recording with the killed recorder's messages in it, from step 0 to the end.
    first_k = [
        decode(m.payload).msg.steps[0].k for m in iter_messages(run_dir / "recording.mcap") if m.key.endswith("m/steps")
    ]
    assert first_k[0] == 0 and first_k[-1] >= steps - 20 and len(first_k) == len(set(first_k))
    assert read_recording(run_dir / "recording.mcap").complete


def test_without_restarts_a_killed_recorder_or_diagnoser_ends_in_an_honest_summary(tmp_path: Path) -> None:
    """`restart = "no"`: the run goes on unrecorded after the recorder dies; the diagnoser's death ends it."""
    runs = tmp_path / "runs"
    run_dir, state = up_background(runs, PAPER, "--speed", SPEED)
    sup = state["supervisor_pid"]
    with supervisor_stopped_after(sup):
        # m reaching t = 8 s after the recorder's death at 4 s: the run went on without its recorder.
        kill_as_it_runs(run_dir, "m", [(4.0, "recorder"), (8.0, "diagnoser")])
        assert wait_pid_exit(sup, 60), "the run did not end"
    assert_all_gone(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["complete"] is False
    reason = summary["incomplete_reason"]
    assert reason.startswith("diagnoser (pid ") and "exited with code -9" in reason and "no diagnosis summary" in reason
    assert "recorder exited with code -9 at t = " in reason
    assert summary["services"]["recorder"]["exit_code"] == -9 and summary["services"]["diagnoser"]["exit_code"] == -9
    assert json.loads((run_dir / "state.json").read_text())["status"] == "failed"
    # What the recorder wrote before it died is still readable (recovered on the fly by the reader).
    assert read_recording(run_dir / "recording.mcap").total > 0
