"""``fdi foxglove``: the Foxglove bridge, the fleet live on a WebSocket (a service ``fdi up --foxglove`` starts)."""

from __future__ import annotations

import argparse

HELP = "(service) the Foxglove bridge: the fleet live on a WebSocket"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_service

    add_service(p)
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: loopback only)")
    p.add_argument("--thresholds", metavar="FILE", help="thresholds for the bands (default: no bands)")
    p.add_argument("--t0", type=float, help="wall-clock start of a running run (a restart; not needed here)")


def main(args: argparse.Namespace) -> int:
    from fdi.cli.options import scenario_of, thresholds_of
    from fdi.foxglove_bridge.channels import bands_of
    from fdi.foxglove_bridge.live import main as foxglove_main

    scenario = scenario_of(args)
    sigma = scenario.diagnoser.sigma
    bands = bands_of(thresholds_of(scenario, args.thresholds), sigma) if args.thresholds else None
    return foxglove_main(args.router, args.fleet, scenario.ids, args.host, args.port, bands, sigma)
