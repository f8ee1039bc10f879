"""``fdi host``: a robot host, several robots of a fleet in one process (a service ``fdi up`` starts)."""

from __future__ import annotations

import argparse

HELP = "(service) several robots in one process"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_clock, add_service

    add_service(p)
    add_clock(p)
    p.add_argument("--name", required=True, help="the host's name (its liveliness token and its log)")
    p.add_argument("--robots", required=True, metavar="IDS", help="the robots it runs, comma-separated")
    p.add_argument("--t0", type=float, help="wall-clock start (restart of a realtime host)")


def main(args: argparse.Namespace) -> int:
    from fdi.agents.host import main as host_main
    from fdi.cli.options import flag, pace_of, scenario_of
    from fdi.errors import UserError

    scenario = scenario_of(args)
    clock, speed = pace_of(args, scenario)
    if args.t0 is not None and clock != "realtime":
        raise UserError("--t0: a host can join a running clock only with --clock realtime")
    robots = tuple(r.strip() for r in args.robots.split(",") if r.strip())
    with flag("--robots"):
        return host_main(scenario, args.name, robots, args.router, args.fleet, clock, speed, t0=args.t0)
