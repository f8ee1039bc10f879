"""Kill every kind of service in turn during a live run and measure the gaps the restarts leave.

    python benchmarks/restarts.py                 # recorder, diagnoser, s1, router, 3 s apart
    python benchmarks/restarts.py --kill 5:s2 --kill 9:router --speed 2
    python benchmarks/restarts.py --diagnosers 2 --kill 8:diagnoser   # a standby takes over
    python benchmarks/restarts.py --routers 2 --kill 8:router         # the clients move to router-2

Runs scenarios/paper.toml shortened to ``--duration`` s, its fault moved to
``--fault-at``, under ``restart = "on-failure"``; SIGKILLs each ``T:SERVICE`` once the
run's wall clock (from its start) passes T / speed, then prints the summary's gaps,
what the recording lost per robot (the holes in its batches' steps), and the diagnosis.
With ``--diagnosers 2`` a standby runs beside the diagnoser, and with ``--routers 2`` a second
router meshed with the first (neither kind is then restarted): it prints the failovers, who
published when, and whether the events on the bus are, each once, what one diagnoser gives
the recorded residuals.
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

from fdi.protocol.codec import decode
from fdi.recorder.reader import iter_messages

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kill", action="append", metavar="T:SERVICE", help="scenario time and service (repeatable)")
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--fault-at", type=float, default=17.0)
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--diagnosers", type=int, default=1, help="[deploy] diagnosers (2: a standby)")
    p.add_argument("--routers", type=int, default=1, help="[deploy] routers (2: two meshed routers)")
    args = p.parse_args()
    kills = sorted((float(t), name) for t, name in (k.split(":") for k in args.kill or
                   ["3:recorder", "6:diagnoser", "9:s1", "12:router"]))  # fmt: skip
    work = Path(tempfile.mkdtemp(prefix="fdi-restarts-"))
    scenario = work / "restarts.toml"
    text = PAPER.read_text().replace("duration = 30.0", f"duration = {args.duration:g}")
    deploy = (
        f'\n[deploy]\nrestart = "on-failure"\nmax_restarts = 3\ndiagnosers = {args.diagnosers}\n'
        f"routers = {args.routers}\n"
    )
    scenario.write_text(text.replace("start = 15.0", f"start = {args.fault_at:g}") + deploy)
    run_dir = work / "run"
    up = subprocess.Popen([sys.executable, "-m", "fdi.cli", "up", str(scenario), "--run-dir", str(run_dir),
                           "--no-plots", "--speed", f"{args.speed:g}"], cwd=ROOT, start_new_session=True,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    started = None
    try:
        while up.poll() is None and kills:
            time.sleep(0.05)
            try:
                state = json.loads((run_dir / "state.json").read_text())
            except (OSError, ValueError):
                continue
            if state["status"] != "running":
                continue
            started = started or time.monotonic()
            if (time.monotonic() - started) * args.speed >= kills[0][0]:
                t, name = kills.pop(0)
                pid = next(s["pid"] for s in state["services"] if s["name"] == name)
                print(f"SIGKILL {name} (pid {pid}) at about t = {t:g} s")
                os.killpg(pid, signal.SIGKILL)
        code = up.wait(timeout=args.duration / args.speed + 120)
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGINT)
            up.wait(60)
    summary = json.loads((run_dir / "summary.json").read_text())
    print(f"fdi up exited {code}; complete {summary['complete']}")
    print(f"{'gap of':<10}{'exit':>6}{'from':>8}{'to':>8}{'length':>9}")
    for g in summary.get("gaps", []):
        length = g["to"] - g["from"] if g["to"] is not None else float("nan")
        print(f"{g['service']:<10}{g['exit_code']:>6}{g['from']:>8.2f}{g['to']:>8.2f}{length:>8.2f}s")
    holes: dict[str, list[tuple[int, int]]] = {}
    last: dict[str, int] = {}
    for m in iter_messages(run_dir / "recording.mcap"):
        if m.key.endswith("/steps"):
            batch = decode(m.payload).msg
            r, first = batch.robot, batch.steps[0].k
            if first > last.get(r, -1) + 1:
                holes.setdefault(r, []).append((last.get(r, -1) + 1, first - 1))
            last[r] = max(last.get(r, -1), batch.steps[-1].k)
    for r in summary["robots"]:
        shown = ", ".join(f"steps {a}-{b} ({(b - a + 1) * 0.01:.2f} s)" for a, b in holes.get(r, [])) or "none"
        print(f"recording holes of {r}: {shown}")
    print(f"messages sent (counts across restarts): {summary['messages']}")
    events = ", ".join(f"{e['kind']} {e.get('robot', '')} at {e['t']:g}" for e in summary["events"])
    print(f"events: {events}")
    print(f"isolated {summary['isolated']}, false alarms {len(summary['false_alarms'])}")
    for f in summary.get("failovers", []):
        print(f"failover: {f['service']} exited with code {f['exit_code']} at t = {f['t']:.2f} s")
    if args.diagnosers > 1:
        _standby(summary, run_dir)
    return 0


def _standby(summary: dict[str, Any], run_dir: Path) -> None:
    """Who published when, and the events on the bus against one uninterrupted diagnosis of the recording."""
    from fdi.diagnoser.pipeline import diagnose
    from fdi.diagnoser.summary import event_dict
    from fdi.diagnoser.thresholds import load
    from fdi.recorder.reader import read_recording

    for d in summary.get("diagnosers", []):
        print(f"published by {d['name']} from t = {d['from']:.2f} s to {d['to']:.2f} s")
    rec = read_recording(run_dir / "recording.mcap")
    _, one = diagnose(rec.scenario, rec.trace.residuals_in_order(), load(run_dir / "thresholds.json"))
    bus = [{k: v for k, v in event_dict(e).items() if k != "wall"} for e in rec.events]
    verdicts = [e for e in bus if e["kind"] != "alarm"]
    alarms = [e for e in bus if e["kind"] == "alarm"]
    same = verdicts == one["events"] and alarms == one["alarms"]
    print(f"events on the bus: {len(verdicts)} and {len(alarms)} alarms; each once and as one diagnoser's: {same}")


if __name__ == "__main__":
    sys.exit(main())
