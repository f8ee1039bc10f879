"""What secure mode costs: the paper scenario plain and ``--secure``, alternated, in the same run.

Prints robot -> diagnoser latency (p50, p99) and the mean CPU of each kind of
process for both modes, and their ratio.

    .venv/bin/python benchmarks/secure_cost.py [--pairs 2] [--speed 1]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from fdi.bench.common import paper
from fdi.bench.fleet import up_once


def one(secure: bool, speed: float, thresholds: Path, tmp: Path, i: int) -> dict[str, float]:
    extra = ("--secure",) if secure else ("--no-secure",)
    summary, procs = up_once(paper(), thresholds, tmp / f"runs-{i}", 8.0, extra=(*extra, "--speed", f"{speed:g}"))
    lat = [v for k, v in summary["latency_ms"].items() if k.endswith("->diagnoser")]
    robots = [v["cpu_pct"] for k, v in procs.items() if k in ("m", "s1", "s2")]
    return {
        "p50_ms": float(np.median([v["p50"] for v in lat])),
        "p99_ms": float(max(v["p99"] for v in lat)),
        "robot_cpu_pct": float(np.mean(robots)),
        "router_cpu_pct": procs["router"]["cpu_pct"],
        "events": float(len(summary["events"])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--speed", type=float, default=1.0)
    args = ap.parse_args()
    from fdi.base.loader import load
    from fdi.diagnoser.calibration import calibrate_scenario

    results: dict[str, list[dict[str, float]]] = {"plain": [], "secure": []}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        th = tmp / "th.json"
        calibrate_scenario(load("paper"), fork=True).save(th)
        for i in range(args.pairs):
            for mode in ("plain", "secure"):
                results[mode].append(one(mode == "secure", args.speed, th, tmp, 2 * i + (mode == "secure")))
    mean = {m: {k: float(np.mean([r[k] for r in rs])) for k in rs[0]} for m, rs in results.items()}
    print(json.dumps(mean, indent=2))
    for k in ("p50_ms", "p99_ms", "robot_cpu_pct", "router_cpu_pct"):
        plain, secure = mean["plain"][k], mean["secure"][k]
        print(f"{k:16} plain {plain:8.3f}  secure {secure:8.3f}  ratio {secure / plain:.2f}")


if __name__ == "__main__":
    main()
