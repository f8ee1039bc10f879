"""``fdi bench``'s figures measured on real deployments: robot -> diagnoser latency, the largest clean fleets."""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from fdi.bench import skeleton
from fdi.bench.common import PY, TICK, figure, paper, say

__all__ = [
    "bare_loops",
    "bench_isolation",
    "bench_latency",
    "bench_scale",
    "bench_scale_hosts",
    "isolation_latencies_ms",
    "proc_stat",
    "running_state",
    "up_once",
]


# --------------------------------------------------------------------------- latency


def _raw_latency(n: int, size: int) -> dict[str, float]:
    out = subprocess.run(
        [
            PY,
            "-m",
            "fdi.bench.transport",
            "--messages",
            str(n),
            "--raw-bytes",
            str(size),
            "--topology",
            "router",
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def up_once(
    scenario: Path,
    thresholds: Path,
    runs: Path,
    sample_s: float | None,
    extra: tuple[str, ...] = (),
    faults: bool = False,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """One ``fdi up`` run (``--no-faults`` unless ``faults``); the summary and, if asked, CPU and RSS per service."""
    cmd = [
        PY,
        "-m",
        "fdi.cli",
        "up",
        str(scenario),
        *([] if faults else ["--no-faults"]),
        "--thresholds",
        str(thresholds),
        "--runs-dir",
        str(runs),
        "--no-plots",
        "--json",
        *extra,
    ]
    samples: dict[str, Any] = {}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    sampler = None
    if sample_s:
        sampler = threading.Thread(target=_sample, args=(runs, sample_s, samples, proc), daemon=True)
        sampler.start()
    try:
        stdout, stderr = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 15)
        proc.communicate(timeout=30)
        raise
    if sampler is not None:
        sampler.join(timeout=30)
    if proc.returncode == 1 and stdout.lstrip().startswith("{"):  # it ran, but not to the end: not clean
        return json.loads(stdout), samples
    if proc.returncode != 0:
        raise RuntimeError(f"fdi up {scenario.name} exited {proc.returncode}: {stderr[-2000:]}")
    return json.loads(stdout), samples


def running_state(runs: Path, proc: subprocess.Popen[str]) -> dict[str, Any]:
    """The run's ``state.json`` (in ``runs``' latest run) once every service runs; {} if ``fdi up`` ended first."""
    state: dict[str, Any] = {}
    while state.get("status") != "running":
        if proc.poll() is not None:
            return {}
        with contextlib.suppress(OSError, ValueError):  # not written yet, or half written
            state = json.loads((runs / "latest" / "state.json").read_text())
        time.sleep(0.1)
    return state


def proc_stat(pid: int) -> tuple[float, int]:
    """A process's CPU seconds so far and its resident bytes, from ``/proc``; OSError once it is gone."""
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK"), int(f[21]) * os.sysconf("SC_PAGE_SIZE")


def _sample(runs: Path, seconds: float, out: dict[str, Any], proc: subprocess.Popen[str]) -> None:
    state = running_state(runs, proc)
    if not state:
        return
    pids = {s["name"]: s["pid"] for s in state["services"]}

    def stat() -> dict[str, tuple[float, int]]:
        got = {}
        for name, pid in pids.items():
            with contextlib.suppress(OSError):
                got[name] = proc_stat(pid)
        return got

    time.sleep(2.0)  # past the start
    a, t0 = stat(), time.time()
    time.sleep(seconds)
    b, t1 = stat(), time.time()
    for name in b:
        if name in a:
            out[name] = {
                "cpu_pct": round(100 * (b[name][0] - a[name][0]) / (t1 - t0), 2),
                "rss_mb": round(b[name][1] / 2**20, 1),
            }


BARE_LOOP = r"""
import sys, time
t0, n = float(sys.argv[1]), int(sys.argv[2]); late = 0
while time.time() < t0 - 0.05: time.sleep(0.01)
for k in range(n):
    target = t0 + k * 0.01
    d = target - time.time()
    if d > 0: time.sleep(d)
    if time.time() - target > 0.01: late += 1
print(late)
"""


def bare_loops(n: int, ticks: int) -> float:
    """Late ticks (%) of ``n`` bare Python processes sleeping to common 10 ms deadlines."""
    t0 = time.time() + 1.0 + 0.02 * n
    procs = [
        subprocess.Popen([PY, "-c", BARE_LOOP, str(t0), str(ticks)], stdout=subprocess.PIPE, text=True)
        for _ in range(n)
    ]
    late = [int(p.communicate(timeout=ticks * TICK + 120)[0]) for p in procs]
    return 100.0 * sum(late) / (n * ticks)


def _fleet(topology: str, n: int, duration: float, tmp: Path) -> tuple[Path, Path]:
    from fdi.base.fleets import fleet_toml
    from fdi.base.loader import load, loads
    from fdi.diagnoser.calibration import calibrate_scenario

    base = load("paper").replace(duration=duration).as_dict()
    text = fleet_toml(base, topology, n)
    scenario = tmp / f"{topology}{n}.toml"
    scenario.write_text(text)
    thresholds = tmp / f"{topology}{n}.thresholds.json"
    calibrate_scenario(loads(text, source=str(scenario)), fork=True).save(thresholds)
    return scenario, thresholds


def _judge(out: dict[str, Any]) -> dict[str, Any]:
    late = [v["late_ticks"] / max(1, v["ticks"]) for v in out["timing"].values()]
    lost = sum(int(v.get("lost", 0)) for v in out["latency_ms"].values())
    sent = sum(int(v) for v in out.get("diagnoser_received", {}).values())
    return {
        "events": len(out["events"]),
        "event_kinds": sorted({e["kind"] for e in out["events"]}),
        "first_at": {e["kind"]: e["t"] for e in reversed(out["events"])},  # each kind's first event (s)
        "lost": lost,
        "late_ticks_pct": round(100 * float(np.mean(late)), 3),
        "residuals_judged": sent,
        "complete": out.get("complete", True),
        "ok": not out["events"] and lost == 0 and out.get("complete", True),
    } | ({"incomplete_reason": out["incomplete_reason"]} if out.get("incomplete_reason") else {})


@functools.cache
def bench_scale(quick: bool) -> dict[str, Any]:
    """The largest clean star and chain at one process per robot (measured once per ``fdi bench``)."""
    duration = 8.0 if quick else 30.0
    sizes = {
        "star": (10, 20, 30) if quick else (10, 20, 30, 40, 50, 60, 80, 100),
        "chain": (10, 20) if quick else (10, 20, 30, 40, 50),
    }
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for topology, ns in sizes.items():
            best, rows, best_row = 0, {}, None
            for n in ns:
                say(f"{topology} of {n}: calibrating, then {duration:g} s in real time")
                scenario, thresholds = _fleet(topology, n, duration, tmp)
                summary, procs = up_once(scenario, thresholds, tmp / f"runs-{topology}{n}", min(10.0, duration - 3))
                row = _judge(summary)
                robots = [v for k, v in procs.items() if k not in ("router", "recorder", "diagnoser")]
                row["robot_cpu_pct"] = round(float(np.mean([r["cpu_pct"] for r in robots])), 2) if robots else None
                row["robot_rss_mb"] = round(float(np.mean([r["rss_mb"] for r in robots])), 1) if robots else None
                row["services"] = {k: v for k, v in procs.items() if k in ("router", "recorder", "diagnoser")}
                row["total_cpu_pct"] = round(sum(v["cpu_pct"] for v in procs.values()), 1)
                if topology == "star":
                    row["bare_loops_late_ticks_pct"] = round(bare_loops(n, int(duration / TICK)), 3)
                if topology == "star" and n == ns[0]:
                    say(f"skeleton star of {n}: the same processes and messages, no robot inside")
                    skel = skeleton.run(n, duration)
                    out["robot_cpu_pct"] = figure(
                        row["robot_cpu_pct"],
                        skel["robot_cpu_pct"],
                        "% of a core",
                        "fdi bench --only scale_star",
                        f"a zenoh client ticking at 100 Hz with a robot's messages and nothing else ({n}-robot star)",
                        skeleton=skel,
                    )
                    out["robot_rss_mb"] = figure(
                        row["robot_rss_mb"],
                        skel["robot_rss_mb"],
                        "MB",
                        "fdi bench --only scale_star",
                        "the same bare zenoh client (numpy not imported)",
                    )
                rows[n] = row
                say(f"{topology} of {n}: {'ok' if row['ok'] else 'FAILED'} {row}")
                if not row["ok"]:
                    break
                best, best_row = n, row
            floor = out["robot_cpu_pct"]["baseline"]
            out[f"scale_{topology}"] = figure(
                best,
                math.floor(100 * (os.cpu_count() or 1) / floor),
                "robots",
                f"fdi bench --only scale_{topology}",
                f"bare zenoh clients at 100 Hz the machine's {os.cpu_count()} cores would hold, from the skeleton's "
                f"measured {floor:g} % each",
                runs=rows,
                duration_s=duration,
                target_robots=50,
            )
            if topology == "star":
                row = best_row or rows[ns[0]]
                out["late_ticks_pct_star"] = figure(
                    row["late_ticks_pct"],
                    max(row.get("bare_loops_late_ticks_pct", 0.0), 1e-9),
                    "%",
                    "fdi bench --only scale_star",
                    f"{best or ns[0]} bare Python loops sleeping to the same 10 ms deadlines, this run",
                    target_pct=0.1,
                )
    return out


#: Robots per host in ``bench_scale_hosts``.
PER_HOST = 250


def bench_scale_hosts(quick: bool) -> dict[str, Any]:
    """The largest clean star and chain with robot hosts, the marginal CPU of a robot in a host, and start-up.

    Baselines, measured in the same ``fdi bench``: the largest clean fleets and a
    robot's CPU at one process per robot (:func:`bench_scale`), and the start-up of
    the smallest fleet with hosts.
    """
    flat = bench_scale(quick)
    duration = 8.0 if quick else 30.0
    per = 100 if quick else PER_HOST
    sizes = {
        "star": (100, 300, 500) if quick else (100, 250, 500, 1000, 1500, 2000),
        "chain": (100, 300, 500) if quick else (100, 250, 500, 1000, 1500, 2000),
    }
    out: dict[str, Any] = {}
    ready: dict[int, float] = {}
    cpu_per_robot: dict[str, dict[int, float]] = {}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for topology, ns in sizes.items():
            best, rows = 0, {}
            cpu_per_robot[topology] = {}
            for n in ns:
                say(f"{topology} of {n} in hosts of {per}: calibrating, then {duration:g} s in real time")
                scenario, thresholds = _fleet(topology, n, duration, tmp)
                extra = ("--robots-per-process", str(per))
                runs = tmp / f"runs-{topology}{n}"
                summary, procs = up_once(scenario, thresholds, runs, min(10.0, duration - 3), extra)
                row = _judge(summary)
                hosts = [v for k, v in procs.items() if k.startswith("host")]
                row["hosts"] = len(hosts)
                row["host_cpu_pct"] = round(sum(h["cpu_pct"] for h in hosts), 1)
                row["cpu_pct_per_robot"] = round(row["host_cpu_pct"] / n, 4)
                row["rss_mb_per_robot"] = round(sum(h["rss_mb"] for h in hosts) / n, 2)
                row["services"] = {k: v for k, v in procs.items() if not k.startswith("host")}
                row["total_cpu_pct"] = round(sum(v["cpu_pct"] for v in procs.values()), 1)
                row["ready_s"] = summary.get("ready_s")
                if topology == "star" and summary.get("ready_s") is not None:
                    ready[n] = float(summary["ready_s"])
                cpu_per_robot[topology][n] = row["cpu_pct_per_robot"]
                rows[n] = row
                say(f"{topology} of {n} in hosts: {'ok' if row['ok'] else 'FAILED'} {row}")
                shutil.rmtree(runs, ignore_errors=True)  # a 1,000-robot recording is large
                if not row["ok"]:
                    break
                best = n
            k1 = flat[f"scale_{topology}"]
            out[f"scale_{topology}_hosts"] = figure(
                best,
                k1["figure"],
                "robots",
                f"fdi bench --only scale_{topology}_hosts",
                f"the largest clean {topology} at one process per robot, this run",
                runs=rows,
                duration_s=duration,
                robots_per_process=per,
                target_robots=500,
            )
    star = cpu_per_robot["star"]
    largest, smallest = max(star), min(star)
    out["robot_cpu_pct_hosts"] = figure(
        star[largest],
        flat["robot_cpu_pct"]["figure"],
        "% of a core",
        "fdi bench --only robot_cpu_pct_hosts",
        "a robot's CPU at one process per robot, this run",
        per_robot_by_size=star,
        target_pct=0.2,
    )
    if ready:
        with tempfile.TemporaryDirectory() as tmpdir:
            started = start_once(START_ROBOTS, PER_HOST, Path(tmpdir))
        out["start_s"] = figure(
            started["ready_s"],
            ready[min(ready)],
            "s",
            "fdi bench --only start_s",
            f"the start-up of the {min(ready)}-robot star in hosts, this run",
            robots=START_ROBOTS,
            robots_per_process=PER_HOST,
            cpu_s_at_ready=started["cpu_s"],
            target_s=20.0,
        )
    del largest, smallest
    return out


#: The fleet whose start-up ``start_s`` measures.
START_ROBOTS = 1000


def start_once(n: int, per: int, tmp: Path) -> dict[str, Any]:
    """How long an ``n``-robot star in hosts of ``per`` takes to be ready, and each process's CPU seconds by then.

    The fleet is started in the background (``fdi up -d``) and stopped once ready:
    what is measured is start-up and discovery (each robot's publishers, subscriptions
    and liveliness token, declared through the router), not the run.
    """
    say(f"star of {n} in hosts of {per}: calibrating, then started and stopped once ready")
    scenario, thresholds = _fleet("star", n, 20.0, tmp)
    runs = tmp / "runs"
    cmd = [PY, "-m", "fdi.cli", "up", str(scenario), "-d", "--no-faults", "--no-plots", "--thresholds",
           str(thresholds), "--runs-dir", str(runs), "--robots-per-process", str(per)]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, timeout=120)
    run_dir = (runs / "latest").resolve()
    log = run_dir / "logs" / "deploy.log"
    deadline = time.monotonic() + 180
    line = ""
    while time.monotonic() < deadline and "processes ready in" not in line:
        time.sleep(0.2)
        line = next((x for x in log.read_text().splitlines() if "processes ready in" in x), "") if log.exists() else ""
    cpu: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    for service in json.loads((run_dir / "state.json").read_text())["services"]:
        with contextlib.suppress(OSError, KeyError, TypeError):
            fields = Path(f"/proc/{service['pid']}/stat").read_text().rsplit(")", 1)[1].split()
            cpu[service["name"]] = round((int(fields[11]) + int(fields[12])) / tick, 2)
    subprocess.run([PY, "-m", "fdi.cli", "down", str(run_dir)], capture_output=True, timeout=120)
    if not line:
        raise RuntimeError(f"a {n}-robot star was not ready within 180 s (see {log})")
    ready_s = float(line.split("processes ready in")[1].split()[0])
    say(f"star of {n} in hosts of {per}: ready in {ready_s:g} s; CPU seconds by then {cpu}")
    return {"ready_s": ready_s, "cpu_s": cpu}


def bench_latency(quick: bool) -> dict[str, Any]:
    from fdi.base.loader import load
    from fdi.diagnoser.calibration import calibrate_scenario

    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        th = tmp / "paper.thresholds.json"
        calibrate_scenario(load("paper"), fork=True).save(th)
        say("paper scenario in real time, for robot -> diagnoser latency")
        summary, _ = up_once(paper(), th, tmp / "runs", None)
    lat = {k: v for k, v in summary["latency_ms"].items() if k.endswith("->diagnoser")}
    p50 = float(np.median([v["p50"] for v in lat.values()]))
    p99 = float(max(v["p99"] for v in lat.values()))
    size = _batch_size(load("paper"))
    say(f"raw zenoh pair through a router, {size}-byte payloads")
    raw = _raw_latency(1000 if quick else 3000, size)
    return {
        "latency_p50_ms": figure(
            p50,
            raw["p50"],
            "ms",
            "fdi bench --only latency",
            "raw zenoh-python pub/sub through a router, same payload size",
            edges=lat,
            payload_bytes=size,
        ),
        "latency_p99_ms": figure(
            p99,
            raw["p99"],
            "ms",
            "fdi bench --only latency",
            "raw zenoh-python pub/sub through a router, same payload size",
        ),
    }


def isolation_latencies_ms(summary: dict[str, Any]) -> list[float]:
    """Per ``isolated`` event of a run: ms from its step's due time (``t0 + t / speed``) to leaving the diagnoser."""
    t0, speed = float(summary["t0"]), float(summary["speed"])
    return [1e3 * (e["wall"] - (t0 + e["t"] / speed)) for e in summary["events"] if e["kind"] == "isolated"]


def bench_isolation(quick: bool) -> dict[str, Any]:
    """The time from a faulty step's due time to its ``isolated`` event on the bus, against the transport's latency.

    The paper's chain, one robot per process, at speed 1, its robots given a 0.5 m x
    offset one after the other (each isolated at its own step, by its innovation).
    """
    from fdi.base.loader import load
    from fdi.diagnoser.calibration import calibrate_scenario

    runs = 2 if quick else 6
    faults = [{"robot": r, "kind": "offset", "target": "x", "magnitude": 0.5, "start": t}
              for r, t in (("m", 6.0), ("s1", 8.0), ("s2", 10.0))]  # fmt: skip
    chain = load("paper").replace(duration=12.0, faults=faults)
    samples: list[float] = []
    transport: list[float] = []
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        scenario = tmp / "isolation.toml"
        scenario.write_text(chain.to_toml())
        thresholds = tmp / "isolation.thresholds.json"
        calibrate_scenario(chain, fork=True).save(thresholds)
        for i in range(runs):
            say(f"the paper's chain, its 3 robots faulty in turn, run {i + 1} of {runs}: isolation latency")
            summary, _ = up_once(scenario, thresholds, tmp / f"runs-{i}", None, faults=True)
            samples += isolation_latencies_ms(summary)
            edges = [v for k, v in summary["latency_ms"].items() if k.endswith("->diagnoser") and v.get("n")]
            transport += [float(v["transport_p50_ms"]) for v in edges]
    p50, p99 = float(np.percentile(samples, 50)), float(np.percentile(samples, 99))
    base_p50 = float(np.median(transport))
    command = "fdi bench --only isolation_latency"
    baseline_is = "the transport's robot -> diagnoser p50 latency, the same runs"
    return {
        "isolation_latency_p50_ms": figure(
            p50, base_p50, "ms", command, baseline_is, samples=len(samples), runs=runs, target_ms=20.0
        ),
        "isolation_latency_p99_ms": figure(
            p99, base_p50, "ms", command, baseline_is, max_ms=max(samples), target_ms=50.0
        ),
    }


def _batch_size(sc: Any) -> int:
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Step, Steps

    x = (0.1, 0.2, 0.3, 0.4)
    s = Step("m", 1, 0.01, x, (0.0, 0.1), x, (0.0, 0.1), x, (0.01, 0.02), 1.5, True, x, 1, 0, 1.0, 0.5)
    return len(encode(Steps("m", (s,) * sc.deploy.batch), 1, 0.0))
