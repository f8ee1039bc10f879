"""Realtime deployments against the simulator: with the same seed, the same diagnosis?

For every speed, scenario (paper chain, star), fault location (each robot, and none)
and seed, it runs a real deployment (`fdi up`, realtime clock) and the simulator
(`fdi sim`'s pipeline, in this process) with the same seed and thresholds, while
one extra CPU-bound process (`python -c 'while True: pass'`) runs beside the fleet
(`--no-busy` to leave the machine idle). Per run it prints what each isolated,
every event of the deployment, whether the recorded trajectories equal the
simulator's bit for bit, and the robots' timing (late ticks, stale ticks, lag).

The machine's own timing is the baseline, measured in the same run: a bare Python
loop ticking at the robots' rate beside each deployment. Its late ticks (more than
one period behind) are what the hypervisor and the scheduler do to any process;
the robots' late ticks are compared with it.

    .venv/bin/python benchmarks/realtime_vs_sim.py [--speeds 3,1] [--seeds 3] [--no-busy] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import diagnosed

from fdi.agents.sim import simulate
from fdi.base.loader import load
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.recorder.reader import read_recording

ROOT = Path(__file__).resolve().parent.parent
TIMING = ("silent", "late", "lost", "resumed")

PROBE = """
import sys, time
period, n = float(sys.argv[1]), int(sys.argv[2])
t0 = time.time()
late = worst = 0
for k in range(n):
    d = t0 + k * period - time.time()
    if d > 0:
        time.sleep(d)
    lag = time.time() - t0 - k * period
    late += lag > period
    worst = max(worst, lag)
print(n, late, round(worst * 1e3, 1))
"""


def deploy(scenario: Path, seed: int, fault_on: str | None, speed: float, thresholds: Path, runs: Path) -> Any:
    """One `fdi up --json`; interrupted, it is sent SIGINT so it shuts its fleet down cleanly."""
    argv = [sys.executable, "-m", "fdi.cli", "up", str(scenario), "--json", "--no-plots", "--seed", str(seed)]
    argv += ["--speed", f"{speed:g}", "--thresholds", str(thresholds), "--runs-dir", str(runs)]
    argv += ["--fault-on", fault_on] if fault_on else ["--no-faults"]
    proc = subprocess.Popen(
        argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True
    )
    try:
        stdout, stderr = proc.communicate(timeout=600)
    except BaseException:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(60)
        raise
    if proc.returncode != 0:
        raise RuntimeError(f"fdi up failed ({proc.returncode}): {stderr[-2000:]}")
    return json.loads(stdout)


def same_as_sim(run_dir: Path) -> bool:
    rec = read_recording(run_dir / "recording.mcap")
    sim = simulate(rec.scenario)
    return all(
        np.array_equal(rec.trace.robots[r].x(), sim.robots[r].x())
        and np.array_equal(rec.trace.robots[r].ref(), sim.robots[r].ref())
        for r in rec.scenario.ids
    )


def one(
    base: Scenario, path: Path, th_file: Path, th: Any, seed: int, fault_on: str | None, speed: float, work: Path
) -> dict[str, Any]:
    runs = work / f"{base.name}-{fault_on or 'none'}-{seed}-x{speed:g}"
    period = base.te / speed
    ticks = int((base.duration / speed + 4.0) / period)
    probe = subprocess.Popen([sys.executable, "-c", PROBE, repr(period), str(ticks)], stdout=subprocess.PIPE, text=True)
    try:
        out = deploy(path, seed, fault_on, speed, th_file, runs)
    except BaseException:
        probe.kill()
        probe.wait()
        raise
    probe_out, _ = probe.communicate(timeout=120)
    scenario = base.with_seed(seed)
    scenario = scenario.with_faults_on(fault_on) if fault_on else scenario.without_faults()
    sim = diagnosed((scenario, th))
    (run_dir,) = [p for p in runs.iterdir() if p.is_dir() and not p.is_symlink()]
    timing = out["timing"]
    probe_ticks, probe_late, probe_worst = probe_out.split()
    return {
        "scenario": base.name,
        "speed": speed,
        "seed": seed,
        "fault_on": fault_on,
        "isolated": out["isolated"],
        "sim_isolated": sim["isolated"],
        "agrees": out["isolated"] == sim["isolated"] and (fault_on is not None or out["events"] == []),
        "events": [(e["kind"], e.get("robot"), e["t"]) for e in out["events"]],
        "timing_events": sum(e["kind"] in TIMING for e in out["events"]),
        "bitwise": same_as_sim(run_dir),
        "late_ticks_max": max(t["late_ticks"] for t in timing.values()),
        "stale_ticks": sum(t["stale_ticks"] for t in timing.values()),
        "lag_ms_max": max(t["lag_ms_max"] for t in timing.values()),
        "ticks": timing[base.ids[0]]["ticks"],
        "probe_ticks": int(probe_ticks),
        "probe_late_ticks": int(probe_late),
        "probe_lag_ms_max": float(probe_worst),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--speeds", default="3,1", help="comma-separated realtime speeds (default 3,1)")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per scenario and fault location (default 3)")
    ap.add_argument("--scenarios", default="scenarios/paper.toml,scenarios/star.toml")
    ap.add_argument("--no-busy", dest="busy", action="store_false", help="no CPU-bound process beside the fleet")
    ap.add_argument("--json", metavar="FILE", help="also write every row to FILE")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM cleans up as Ctrl-C does
    speeds = [float(s) for s in args.speeds.split(",")]
    scenarios = [(Path(p), load(p)) for p in args.scenarios.split(",")]
    rows: list[dict[str, Any]] = []
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.busy else None
    started = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory(prefix="fdi-rt-") as tmp:
            work = Path(tmp)
            for path, base in scenarios:
                th = calibrate_scenario(base, fork=True)
                th_file = work / f"{base.name}.thresholds.json"
                th.save(th_file)
                for speed in speeds:
                    for fault_on in (*base.ids, None):
                        for seed in range(1, args.seeds + 1):
                            row = one(base, path, th_file, th, seed, fault_on, speed, work)
                            rows.append(row)
                            print(
                                f"{row['scenario']:>6} x{speed:g} seed {seed} fault {fault_on or '-':>4}: "
                                f"isolated {row['isolated']} (sim {row['sim_isolated']}) "
                                f"{'agrees' if row['agrees'] else 'DIFFERS'}, bitwise {row['bitwise']}, "
                                f"late ticks {row['late_ticks_max']}/{row['ticks']} "
                                f"(bare loop {row['probe_late_ticks']}/{row['probe_ticks']}), "
                                f"stale {row['stale_ticks']}, lag max {row['lag_ms_max']:.0f} ms, "
                                f"events {row['events']}",
                                flush=True,
                            )
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    print(f"\nbusy core: {'yes' if args.busy else 'no'}; {len(rows)} runs in {time.perf_counter() - started:.0f} s\n")
    print(
        f"{'speed':>5} {'runs':>5} {'agree':>6} {'bitwise':>8} {'faultfree quiet':>16} "
        f"{'timing events':>14} {'late ticks':>11} {'bare loop':>10} {'stale':>6} {'lag max ms':>11}"
    )
    for speed in speeds:
        rs = [r for r in rows if r["speed"] == speed]
        free = [r for r in rs if r["fault_on"] is None]
        ticks = sum(r["ticks"] for r in rs)
        print(
            f"{speed:>5g} {len(rs):>5} {sum(r['agrees'] for r in rs):>6} {sum(r['bitwise'] for r in rs):>8} "
            f"{sum(r['events'] == [] for r in free):>9}/{len(free):<6} {sum(r['timing_events'] for r in rs):>14} "
            f"{sum(r['late_ticks_max'] for r in rs) / ticks:>10.2%} "
            f"{sum(r['probe_late_ticks'] for r in rs) / sum(r['probe_ticks'] for r in rs):>9.2%} "
            f"{sum(r['stale_ticks'] for r in rs):>6} "
            f"{max(r['lag_ms_max'] for r in rs):>11.0f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
