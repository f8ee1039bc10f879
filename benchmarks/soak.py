"""Soak: the paper fleet in real time for many minutes, fault-free, with every process's memory sampled.

    python benchmarks/soak.py --minutes 10

Starts ``fdi up -d`` on scenarios/paper.toml (duration stretched to the soak,
``--no-faults``), reads each service's RSS from ``/proc/<pid>/status`` every
``--every`` seconds, and prints per service: RSS after the first minute, at the
end, and the growth rate after the first minute (KB/min). Then the run's false
alarms, lost messages and late ticks. ``--json`` prints the same as one object;
``tests/test_soak.py`` (marker ``soak``, not in the default run) asserts on it.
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

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def growth_kb_per_min(samples: list[tuple[float, int]], skip_s: float) -> float:
    """Least-squares slope of RSS after ``skip_s`` (start-up allocations are not a leak)."""
    pts = [(t, kb) for t, kb in samples if t >= skip_s]
    if len(pts) < 2:
        return 0.0
    n = len(pts)
    mt = sum(t for t, _ in pts) / n
    mk = sum(kb for _, kb in pts) / n
    var = sum((t - mt) ** 2 for t, _ in pts)
    return 60.0 * sum((t - mt) * (kb - mk) for t, kb in pts) / var if var else 0.0


def soak(minutes: float, every: float = 5.0, workdir: Path | None = None) -> dict[str, Any]:
    seconds = minutes * 60.0
    work = workdir or Path(tempfile.mkdtemp(prefix="fdi-soak-"))
    scenario = work / "soak.toml"
    scenario.write_text(PAPER.read_text().replace("duration = 30.0", f"duration = {seconds:g}"))
    runs = work / "runs"
    fdi = [sys.executable, "-m", "fdi.cli"]
    subprocess.run([*fdi, "up", "-d", str(scenario), "--no-faults", "--no-plots", "--runs-dir", str(runs)],
                   check=True, cwd=ROOT, capture_output=True, timeout=300)  # fmt: skip
    run_dir = (runs / "latest").resolve()
    state_file = run_dir / "state.json"
    samples: dict[str, list[tuple[float, int]]] = {}
    t_start: float | None = None
    sup = json.loads(state_file.read_text())["supervisor_pid"]
    try:
        while rss_kb(sup) is not None:
            state = json.loads(state_file.read_text())
            if state["status"] == "running":
                t_start = t_start or time.monotonic()
                t = time.monotonic() - t_start
                for svc in [{"name": "supervisor", "pid": sup}, *state["services"]]:
                    kb = rss_kb(svc["pid"]) if svc["pid"] else None
                    if kb is not None:
                        samples.setdefault(svc["name"], []).append((t, kb))
                done = t / seconds
                sys.stderr.write(f"\rsoak: {done:6.1%} of {minutes:g} min")
            elif state["status"] in ("stopped", "failed"):
                break
            time.sleep(every)
    finally:
        sys.stderr.write("\n")
        if rss_kb(sup) is not None and (time.monotonic() - (t_start or 0)) > seconds + 120:
            os.kill(sup, signal.SIGINT)
    deadline = time.monotonic() + 120
    while rss_kb(sup) is not None and time.monotonic() < deadline:
        time.sleep(0.5)
    summary = json.loads((run_dir / "summary.json").read_text())
    processes = {}
    for name, pts in samples.items():
        after_1 = next((kb for t, kb in pts if t >= 60.0), pts[0][1])
        processes[name] = {
            "rss_mb_after_1_min": round(after_1 / 1024, 1),
            "rss_mb_end": round(pts[-1][1] / 1024, 1),
            "growth_kb_per_min": round(growth_kb_per_min(pts, 60.0), 1),
            "samples": len(pts),
        }
    lost = sum(int(st.get("lost", 0)) for st in summary.get("latency_ms", {}).values() if isinstance(st, dict))
    sent = {r: c.get("steps", 0) for r, c in summary.get("messages", {}).items()}
    received = summary.get("diagnoser_received", {})
    residuals_expected = round(seconds / 0.01)
    return {
        "minutes": minutes,
        "run_dir": str(run_dir),
        "processes": processes,
        "false_alarms": len(summary.get("false_alarms", [])),
        "events": [e["kind"] + " " + str(e.get("robot", "")) for e in summary.get("events", [])],
        "emulated_lost": lost,
        "diagnoser_received": received,
        "residuals_expected_per_robot": residuals_expected,
        "steps_batches_sent": sent,
        "late_ticks": {r: t.get("late_ticks") for r, t in summary.get("timing", {}).items()},
        "complete": summary.get("complete"),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--every", type=float, default=5.0, help="seconds between two RSS samples")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    out = soak(args.minutes, args.every)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"soak of {out['minutes']:g} min ({out['run_dir']})")
    print(f"{'process':<12}{'RSS at 1 min':>14}{'RSS at end':>12}{'growth after 1 min':>22}")
    for name, p_ in out["processes"].items():
        print(f"{name:<12}{p_['rss_mb_after_1_min']:>11.1f} MB{p_['rss_mb_end']:>9.1f} MB"
              f"{p_['growth_kb_per_min']:>15.1f} KB/min")  # fmt: skip
    print(f"false alarms {out['false_alarms']}, events {out['events'] or 'none'}, complete {out['complete']}")
    print(
        f"residuals received by the diagnoser {out['diagnoser_received']} of {out['residuals_expected_per_robot']} each"
    )
    print(f"late ticks {out['late_ticks']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
