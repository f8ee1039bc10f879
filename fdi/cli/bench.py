"""``fdi bench``: speed, cost and scale, each figure against a baseline measured in the same run."""

from __future__ import annotations

import argparse

HELP = "measure speed, cost and scale, each against a baseline measured in the same run"
DESCRIPTION = (
    "The core step against a bare filterpy EKF, robot -> diagnoser latency against a raw zenoh pair, the largest "
    "real-time star and chain, per-process CPU and RSS against a zenoh skeleton, diagnoser and recorder throughput, "
    "the simulator's speed. Prints a table and writes bench-results.json (or -o). Progress goes to stderr."
)
EPILOG = "example: fdi bench --quick   (under 5 minutes on a 2-core machine; the whole run about 15)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="shorter runs: under 5 minutes on a 2-core machine")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    p.add_argument("--only", metavar="NAMES", help="comma-separated subset of the figures (docs/scale.md)")
    p.add_argument("-o", "--output", metavar="FILE", help="write the results here (default: bench-results.json)")


def main(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from fdi.bench import RESULTS, measure, table
    from fdi.cli.options import out

    output = Path(args.output) if args.output else RESULTS
    results, meta = measure(args.quick, args.only.split(",") if args.only else None, output)
    out(
        json.dumps(results, indent=2) if args.json else table(results) + f"\n\nwrote {output} ({meta['seconds']:.0f} s)"
    )
    return 0
