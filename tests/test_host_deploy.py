"""Multiprocess tests of robot hosts: ``fdi up --robots-per-process K`` runs K robots to a process.

Each robot keeps its identity on the bus; the physics and the diagnosis do not depend
on K: lockstep at K > 1 is the simulator, and a fault on a robot of a host is
isolated at that robot.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from fdi.agents.sim import simulate
from fdi.base.loader import load
from fdi.experiments.containment import distances
from fdi.recorder.reader import read_recording

from .helpers import assert_all_gone, fdi, offline, run_dirs, scenario_file

pytestmark = pytest.mark.multiprocess

#: A link inside a host (m and r1 share host0) and one between hosts (r2 in host0, r3 in host1), both impaired.
IMPAIRED = [
    {"from": "m", "to": "r1", "delay": 0.03, "jitter": 0.02, "loss": 0.2},
    {"from": "r2", "to": "r3", "delay": 0.02, "loss": 0.1},
]


@pytest.fixture(scope="module")
def chain6(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A 6-robot chain with impaired links and the paper's fault on m, and its thresholds."""
    folder = tmp_path_factory.mktemp("chain6")
    generated = folder / "generated.toml"
    fdi("generate", "chain", "6", "-o", str(generated))
    scenario = scenario_file(folder / "chain6.toml", base=generated, links=IMPAIRED)
    thresholds = folder / "thresholds.json"
    fdi("calibrate", str(scenario), "-o", str(thresholds))
    return scenario, thresholds


def _up(runs: Path, scenario: Path, thresholds: Path, *extra: str) -> tuple[dict[str, object], Path]:
    proc = fdi("up", str(scenario), "--json", "--no-plots", "--runs-dir", str(runs), "--thresholds",
               str(thresholds), *extra, timeout=300)  # fmt: skip
    (run_dir,) = run_dirs(runs)
    assert_all_gone(run_dir)
    return json.loads(proc.stdout), run_dir


def test_lockstep_hosts_give_the_simulator(tmp_path: Path, chain6: tuple[Path, Path]) -> None:
    """Two hosts of three: a direct link, an impaired link inside a host, an impaired link between hosts."""
    scenario, thresholds = chain6
    out, run_dir = _up(tmp_path / "runs", scenario, thresholds, "--clock", "lockstep", "--robots-per-process", "3")
    state = json.loads((run_dir / "state.json").read_text())
    hosts = {s["name"]: s["robots"] for s in state["services"] if s["kind"] == "host"}
    assert hosts == {"host0": ["m", "r1", "r2"], "host1": ["r3", "r4", "r5"]}
    assert not any(s["kind"] == "robot" for s in state["services"])
    ps = fdi("ps", str(run_dir)).stdout
    assert "robots m..r2 (3)" in ps and "robots r3..r5 (3)" in ps
    assert "host1 ready" in fdi("logs", "r4", "--run", str(run_dir)).stdout  # a robot of a host: its host's log
    rec = read_recording(run_dir / "recording.mcap")
    sim = simulate(rec.scenario)
    for robot in rec.scenario.ids:
        a, b = rec.trace.robots[robot], sim.robots[robot]
        assert len(a.residual) == len(b.residual) == 3000, robot
        for get in ("x", "x_hat", "ref", "innov"):
            np.testing.assert_allclose(getattr(a, get)(), getattr(b, get)(), rtol=0, atol=1e-9, err_msg=robot)
    sim_out = json.loads(fdi("sim", str(scenario), "--json", "--thresholds", str(thresholds)).stdout)
    assert offline(out["events"]) == sim_out["events"]  # type: ignore[arg-type]
    assert offline(out["alarms"]) == sim_out["alarms"]  # type: ignore[arg-type]
    assert out["isolated"] == ["m"]
    timing = out["timing"]
    assert isinstance(timing, dict) and sorted(timing) == sorted(rec.scenario.ids)
    latency = out["latency_ms"]
    assert isinstance(latency, dict) and latency["r2->r3"]["lost"] > 0  # between hosts: over Zenoh
    assert "m->r1" in latency and latency["m->r1"]["lost"] > 0  # inside host0: through the same link model


def test_a_fault_on_a_robot_of_a_host_is_isolated_and_accommodated_and_a_crash_routed_around(
    tmp_path: Path, chain6: tuple[Path, Path]
) -> None:
    """Realtime, secure, with recovery: the paper's offset on r4 (host1's second robot) is isolated at r4 only and
    accommodated there; r2 (host0) crashes at 20 s, and r3 (host1) is routed to r1, whose pose host0 publishes
    for it. lost_after is wall-clock: 1 s is 2 s of the run at speed 2."""
    scenario, thresholds = chain6
    faults = [{"robot": "r4", "kind": "offset", "target": "x", "magnitude": 0.5, "start": 15.0},
              {"robot": "r2", "kind": "crash", "start": 20.0}]  # fmt: skip
    crash = scenario_file(tmp_path / "crash.toml", {"faults": faults, "diagnoser.lost_after": 1.0}, base=scenario)
    out, run_dir = _up(tmp_path / "runs", crash, thresholds, "--robots-per-process", "3", "--speed", "2", "--recover")
    assert out["isolated"] == ["r4", "r2"] and out["false_alarms"] == [] and out["crashed"] == ["r2"]
    assert out["complete"] is True
    # Named in a host as at one process per robot: the paper's 0.5 m offset in x (fdi.diagnoser.identify).
    (found,) = out["identified"]  # type: ignore[misc]
    assert (found["robot"], found["kind"], found["target"]) == ("r4", "offset", "x"), found
    assert abs(found["magnitude"] - 0.5) < 0.15
    actions = [(a["robot"], a["action"], a.get("follows")) for a in out["recovered"]]  # type: ignore[attr-defined]
    assert actions == [("r4", "accommodate offset:x", None), ("r3", "route around r2", ["r1"])], out["recovered"]
    received = out["diagnoser_received"]
    assert isinstance(received, dict) and all(received[r] == 3000 for r in ("m", "r1", "r3", "r4", "r5"))
    rec = read_recording(run_dir / "recording.mcap")
    # Routed about 2 s after the crash (lost_after), r3 catches up with r1's place in 5 s: 1.4 m off at 24 s,
    # 0.16-0.22 m (r3-r5) at 28 s in one run. Without the route they would follow r2's body, 8 m off by then.
    t, d = distances(rec.scenario, rec.trace)
    late = {r: float(d[t >= 28.0, j].max()) for j, r in enumerate(rec.scenario.ids)}
    assert max(v for r, v in late.items() if r != "r2") < 0.4 < 5.0 < late["r2"], late


def test_a_host_may_publish_its_own_robots_keys_only(tmp_path: Path) -> None:
    """The router's access control in secure mode: host0 runs m and r1; r2 is host1's."""
    import os
    import signal
    import subprocess
    import sys
    import threading
    import time

    import zenoh

    from fdi.protocol import keys
    from fdi.protocol.security import fleet_credentials
    from fdi.protocol.transport import client_config, free_endpoint, open_session

    fleet, hosts = "f", {"host0": ("m", "r1"), "host1": ("r2",)}
    names = ["router", "recorder", "diagnoser", *hosts]
    creds = fleet_credentials(tmp_path, names, fleet, ("m", "r1", "r2"), None, router=True, hosts=hosts)
    endpoint = free_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "fdi.cli", "router", "--listen", endpoint, "--fleet", fleet,
                               "--secure", str(tmp_path)], stderr=subprocess.PIPE, text=True,
                              start_new_session=True)  # fmt: skip
    try:
        assert router.stderr is not None
        for line in router.stderr:  # readiness: the router's own line
            if "router ready" in line:
                break
        got: list[str] = []
        arrived = threading.Event()

        def on_sample(sample: zenoh.Sample) -> None:
            got.append(str(sample.key_expr))
            arrived.set()

        with open_session(client_config(endpoint, "diagnoser", creds["diagnoser"])) as reader:
            sub = reader.declare_subscriber(f"{keys.PREFIX}/{fleet}/**", on_sample)
            with open_session(client_config(endpoint, "host0", creds["host0"])) as host0:
                # Readiness: its own key, until the reader hears it (the subscription has reached the router).
                deadline = time.monotonic() + 10
                while not got and time.monotonic() < deadline:
                    host0.put(keys.steps(fleet, "m"), b"probe")
                    arrived.wait(0.1)
                host0.put(keys.steps(fleet, "r2"), b"x")  # host1's robot: dropped by the router
                host0.put(keys.pose(fleet, "r2"), b"x")
                host0.put(keys.pose(fleet, "r1"), b"x")  # its own: the last, and in order after the others
                while keys.pose(fleet, "r1") not in got and time.monotonic() < deadline:
                    arrived.clear()
                    arrived.wait(0.1)
            sub.undeclare()
        assert got and set(got) == {keys.steps(fleet, "m"), keys.pose(fleet, "r1")}
    finally:
        os.killpg(router.pid, signal.SIGTERM)
        router.wait(10)


def test_a_fleet_too_big_for_the_machine_is_overloaded_and_blames_nobody(tmp_path: Path) -> None:
    """A fault-free 300-robot star in hosts of 150, on one core, at four times real time: `overload`.

    At speed 1 it needs about two of this machine's cores (docs/scale.md); CI's faster cores
    kept up with it on one, so the test asks for four times the work per second, an overload
    on any core up to about eight times this machine's. Its diagnoser falls seconds behind,
    refuses batches that arrive too old, and holds robots silent: none of it may be blamed on
    a robot. The fleet runs on one core so that the suite's other worker keeps the other one:
    an overload on every core would make the real-time tests running beside it late.
    """
    generated = tmp_path / "star300.toml"
    fdi("generate", "star", "300", "-o", str(generated))
    scenario = scenario_file(tmp_path / "short.toml", base=generated, duration=8.0)
    one_core = {max(os.sched_getaffinity(0))}
    proc = fdi("up", str(scenario), "--json", "--no-plots", "--no-faults", "--robots-per-process", "150",
               "--speed", "4", "--runs-dir", str(tmp_path / "runs"), check=False, timeout=400,
               cpus=one_core)  # fmt: skip
    (run_dir,) = run_dirs(tmp_path / "runs")
    assert_all_gone(run_dir)
    out = json.loads(proc.stdout)
    kinds = {e["kind"] for e in out["events"]}
    assert "overload" in kinds, sorted(kinds)
    assert not kinds & {"detected", "isolated", "ambiguous", "lost"}, [
        e for e in out["events"] if e["kind"] in ("detected", "isolated", "lost")
    ][:5]
    assert out["isolated"] == [] and out["false_alarms"] == []
    assert "fdi up: note: the fleet did not keep real time" in proc.stderr


def test_a_fleet_of_twenty_in_hosts_is_judged_a_step_at_a_time_as_the_simulator(tmp_path: Path) -> None:
    """Lockstep, two hosts of ten, the paper's fault moved to r7: the live diagnoser judges quiet steps of the
    whole fleet over arrays (``fdi.diagnoser.fleet``) and reaches ``fdi sim``'s events, alarm for alarm."""
    generated = tmp_path / "star20.toml"
    fdi("generate", "star", "20", "-o", str(generated))
    scenario = scenario_file(tmp_path / "star20-short.toml", base=generated, duration=20.0)
    thresholds = tmp_path / "thresholds.json"
    fdi("calibrate", str(scenario), "-o", str(thresholds))
    out, run_dir = _up(tmp_path / "runs", scenario, thresholds, "--clock", "lockstep", "--robots-per-process", "10",
                       "--fault-on", "r7")  # fmt: skip
    assert out["isolated"] == ["r7"]
    moved = tmp_path / "star20-r7.toml"
    moved.write_text(load(scenario).with_faults_on("r7").to_toml())
    sim_out = json.loads(fdi("sim", str(moved), "--json", "--thresholds", str(thresholds)).stdout)
    assert offline(out["events"]) == sim_out["events"]  # type: ignore[arg-type]
    assert offline(out["alarms"]) == sim_out["alarms"]  # type: ignore[arg-type]
    log = (run_dir / "logs" / "diagnoser.log").read_text()
    judged = re.search(r"judged (\d+) residuals: (\d+) steps of the whole fleet over arrays", log)
    assert judged is not None, log[-2000:]
    assert int(judged[1]) == 20 * 2000 and int(judged[2]) > 500
