"""``fdi margin``: consensus under delay; the delay at which the followers stop tracking."""

from __future__ import annotations

import argparse

HELP = "consensus under delay: tracking error against delay, simulated, predicted and real; the delay margin"
DESCRIPTION = (
    "Put the same delay on every edge of a chain of 3 and a star of 4 (generated from the base scenario, "
    "fault-free) and measure each follower's RMS distance from its place on the path, in the simulator and, at "
    "--deploy-at, in real deployments, beside the theory for this controller (the follower runs its depth times a "
    "message's age late). The delay margin is the delay at which the deepest follower exceeds --criterion."
)
EPILOG = "example: fdi margin --deploy-at 200,600"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--base", default="paper", help="the scenario the fleets are generated from (default: paper)")
    p.add_argument("--topologies", metavar="T,T", help="a subset of chain,star")
    p.add_argument("--delays", metavar="MS,MS,...", help="default 0,100,200,300,400,600,800,1000,1500")
    p.add_argument("--deploy-at", metavar="MS,MS", help="also run real deployments at these delays")
    p.add_argument("--criterion", type=float, default=0.5, metavar="M", help="tracking RMS that means lost (m)")
    p.add_argument("--speed", type=float, default=1.0, help="realtime speed of the deployments")
    p.add_argument("-o", "--output", metavar="FILE", help="write the results as JSON here")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")


def main(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path
    from typing import Any

    from fdi.api import load, margin
    from fdi.cli.options import out
    from fdi.experiments.margin import format_margin
    from fdi.experiments.sweep import parse_delays

    options: dict[str, Any] = {"criterion": args.criterion, "speed": args.speed}
    if args.topologies:
        options["topologies"] = tuple(args.topologies.split(","))
    if args.delays:
        options["delays_ms"] = parse_delays(args.delays)
    if args.deploy_at:
        options["deploy_at"] = parse_delays(args.deploy_at)
    deploy_at = options.get("deploy_at", ())

    def on_point(topology: str, delay: float) -> None:
        real = " (and a real deployment)" if delay in deploy_at else ""
        sys.stderr.write(f"fdi margin: {topology}, {delay:g} ms on every edge{real}\n")

    result = margin(load(args.base), on_point, **options)
    if args.output:
        Path(args.output).write_text(json.dumps(result.to_dict(), indent=1) + "\n")
    out(json.dumps(result.to_dict()) if args.json else format_margin(result.to_dict()))
    return 0
