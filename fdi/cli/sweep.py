"""``fdi sweep``: link delay against detection, isolation, false alarms and tracking."""

from __future__ import annotations

import argparse

HELP = "link delay against detection, isolation, false alarms and tracking (real processes or simulator)"
DESCRIPTION = (
    "Run the scenario for every combination of a link delay and a seed, with thresholds calibrated under each "
    "delay, and write one row per (delay, seed, robot): detection delay, isolation, false alarms, measured edge "
    "latency, tracking error. The deploy backend (default) runs real deployments (fdi up), the sim backend the "
    "in-process simulator. Finished points are kept in OUT/points.jsonl: --resume goes on after an interrupt. "
    "Writes OUT/rows.csv, OUT/rows.json, OUT/sweep.png."
)
EPILOG = "example: fdi sweep paper --delays 0,50,100,200 --seeds 3"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import SCENARIO_HELP

    p.add_argument("scenario", help=SCENARIO_HELP)
    p.add_argument("--delays", default="0,50,100,200", metavar="MS,MS,...", help="link delays in ms")
    p.add_argument("--seeds", type=int, default=3, metavar="N", help="seeds per delay: the scenario's and the N-1 next")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--edge", metavar="SRC->DST", help="the edge to delay (default: the graph's first, m->s1)")
    which.add_argument("--all-edges", action="store_true", help="delay every edge of the graph")
    p.add_argument("--jitter", type=float, default=0.0, metavar="MS", help="std of an extra half-normal delay")
    p.add_argument("--loss", type=float, default=0.0, metavar="P", help="probability a message is dropped")
    p.add_argument("--backend", choices=("deploy", "sim"), default="deploy")
    p.add_argument("--speed", type=float, default=1.0, help="realtime speed of the deploy backend")
    p.add_argument("-o", "--output", metavar="DIR", help="default: RUNS_DIR/sweep-<scenario>-<backend>")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--resume", action="store_true", help="go on with the finished points in the output folder")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]}, one row per (delay, seed, robot)')
    from fdi.cli.options import add_cluster

    add_cluster(p)


def main(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path
    from typing import Any

    from fdi.api import load, sweep
    from fdi.cli.options import cluster_of, out
    from fdi.experiments.progress import Progress
    from fdi.experiments.sweep import SweepSpec, table

    base = load(args.scenario)
    folder = Path(args.output) if args.output else Path(args.runs_dir) / f"sweep-{base.name}-{args.backend}"
    options = {"jitter_ms": args.jitter, "loss": args.loss, "backend": args.backend, "speed": args.speed}
    spec = SweepSpec.of(base, folder, args.delays, args.seeds, args.edge, args.all_edges, **options)  # checked first
    total = len(spec.delays_ms) * len(spec.seeds)
    shown = ", ".join(f"{a}->{b}" for a, b in spec.edges)
    sys.stderr.write(f"fdi sweep: {total} points ({args.backend} backend), delay on {shown}, into {folder}\n")
    with Progress(total, "points") as bar:

        def on_point(point: dict[str, Any], done: int, total: int) -> None:
            verdict = "+".join(point["rows"][0]["isolated"]) or "nothing"
            bar.advance(done, f"delay {point['delay_ms']:g} ms, seed {point['seed']}: isolated {verdict}")

        result = sweep(base, folder, args.delays, args.seeds, args.edge, args.all_edges, args.resume, on_point,
                       cluster=cluster_of(args), **options)  # fmt: skip
    if args.json:
        out(json.dumps(result.to_dict()))
    else:
        out(table(result["rows"], base.ids))
        out(f"tables: {result.files[0]}, {result.files[1]}; figure: {result.files[2]}")
    return 0
