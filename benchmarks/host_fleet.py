"""One fleet in robot hosts, deployed for real (``fdi up``): clean or not, and each process's CPU and RSS.

A fault-free fleet of the paper's settings on a star or a chain, calibrated, then run
at 100 Hz in real time in hosts of PER robots; CPU of every service from ``/proc``
over 10 s mid-run (what ``fdi bench``'s ``scale_*_hosts`` do, at one size).

    .venv/bin/python benchmarks/host_fleet.py star 500 --per 250 --seconds 30
    .venv/bin/python benchmarks/host_fleet.py tree 1000 --per 250 --seconds 20 --shards 2   # diagnoser shards
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from fdi.bench.fleet import _fleet, _judge, up_once


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("topology", choices=("star", "chain", "tree", "ring"))
    ap.add_argument("robots", type=int)
    ap.add_argument("--per", type=int, default=250, help="robots per host (default 250)")
    ap.add_argument("--seconds", type=float, default=30.0, help="simulated (and wall) seconds (default 30)")
    ap.add_argument("--shards", type=int, default=1, help="diagnoser shards (default 1: one diagnoser)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        scenario, thresholds = _fleet(args.topology, args.robots, args.seconds, Path(tmp))
        began = time.monotonic()
        extra = ("--robots-per-process", str(args.per), "--diagnoser-shards", str(args.shards))
        summary, procs = up_once(scenario, thresholds, Path(tmp) / "runs", min(10.0, args.seconds - 3), extra)
    row = _judge(summary) | {"wall_s": round(time.monotonic() - began, 1), "cpu_pct": procs}
    row["whole_run_cpu_pct"] = round(sum(p["cpu_pct"] for p in procs.values()), 1)
    print(json.dumps(row))


if __name__ == "__main__":
    main()
