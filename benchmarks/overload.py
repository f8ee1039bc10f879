"""Fleets too big for this machine, deployed for real: whoever is blamed, and how soon the summary comes.

Each case is a fault-free fleet of the paper's settings, ``fdi up --json --no-faults`` at speed 1,
calibrated first (5 runs). A row says what the summary names (the overload's span, the steps the
diagnoser shed), what it blames (``detected``, ``isolated``, ``lost``, ``clock``, ``silent``: it must
be nothing), whether it is complete, and how many wall-clock seconds after the run's end it came.

    .venv/bin/python benchmarks/overload.py                      # the issue's four cases (about 6 minutes)
    .venv/bin/python benchmarks/overload.py --cases star:3000:500 --seconds 20
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

FDI = [sys.executable, "-m", "fdi.cli"]
#: TOPOLOGY:ROBOTS:K (K robots per process; 1 one each, auto fdi up's choice).
CASES = ("chain:60:1", "star:100:1", "star:3000:500", "star:1000:auto")
BLAME = ("detected", "isolated", "ambiguous", "lost", "clock", "silent", "link")


def run(case: str, seconds: float, tmp: Path) -> dict[str, Any]:
    topology, robots, k = case.split(":")
    scenario = tmp / f"{topology}{robots}.toml"
    subprocess.run([*FDI, "generate", topology, robots, "-o", str(scenario)], check=True, capture_output=True)
    text = scenario.read_text()
    scenario.write_text(text.replace("duration = 30.0", f"duration = {seconds:g}", 1))
    thresholds = tmp / f"{topology}{robots}.json"
    subprocess.run([*FDI, "calibrate", str(scenario), "-o", str(thresholds)], check=True, capture_output=True)
    began = time.monotonic()
    proc = subprocess.run([*FDI, "up", str(scenario), "--json", "--no-plots", "--no-faults", "--thresholds",
                           str(thresholds), "--robots-per-process", k, "--runs-dir", str(tmp / "runs")],
                          capture_output=True, text=True, timeout=900)  # fmt: skip
    wall = time.monotonic() - began
    out = json.loads(proc.stdout)
    kinds = Counter(e["kind"] for e in out["events"])
    auto = [line for line in proc.stderr.splitlines() if "--robots-per-process auto:" in line]
    return {
        "case": case,
        "k": auto[0].split("auto: ")[1].split(" ")[0] if auto else k,
        "exit": proc.returncode,
        "complete": out["complete"],
        "overloads": out.get("overloads", []),
        "shed_steps": sum(out.get("shed", {}).values()),
        "blamed": {kind: kinds[kind] for kind in BLAME if kinds[kind]},
        "false_alarms": len(out["false_alarms"]),
        "late_events": kinds["late"],
        "ready_s": out.get("ready_s"),
        "summary_after_end_s": round(wall - float(out.get("ready_s") or 0.0) - seconds, 1),
        "warned": any("it will not keep real time here" in line for line in proc.stderr.splitlines()),
        "incomplete_reason": out.get("incomplete_reason"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"TOPOLOGY:ROBOTS:K,... (default {','.join(CASES)})")
    ap.add_argument("--seconds", type=float, default=20.0, help="each run's duration (default 20)")
    args = ap.parse_args()
    for case in args.cases.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            print(json.dumps(run(case, args.seconds, Path(tmp))), flush=True)


if __name__ == "__main__":
    main()
