"""``fdi ros2``: the ROS 2 bridge, the diagnosis and poses on ROS 2 topics (a service ``fdi up --ros2`` starts)."""

from __future__ import annotations

import argparse

HELP = "(service) the ROS 2 bridge: /diagnostics, /fdi/events and each robot's poses, live"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_service

    add_service(p)
    p.add_argument("--thresholds", metavar="FILE", help="thresholds for the bands in the key-values (default: none)")
    p.add_argument("--t0", type=float, help="wall-clock start of a running run (a restart; not needed here)")


def main(args: argparse.Namespace) -> int:
    from fdi.cli.options import scenario_of, thresholds_of
    from fdi.foxglove_bridge.channels import bands_of
    from fdi.ros2.bridge import main as bridge_main

    scenario = scenario_of(args)
    bands = bands_of(thresholds_of(scenario, args.thresholds), scenario.diagnoser.sigma) if args.thresholds else None
    return bridge_main(args.router, args.fleet, scenario.ids, bands)
