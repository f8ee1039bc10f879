"""``fdi agent``: one robot's process (a service ``fdi up`` starts; runnable by hand for debugging)."""

from __future__ import annotations

import argparse

HELP = "(service) one robot process"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_clock, add_service

    add_service(p)
    add_clock(p)
    p.add_argument("--robot", required=True)
    p.add_argument("--t0", type=float, help="wall-clock start (restart of a realtime robot)")


def main(args: argparse.Namespace) -> int:
    from fdi.agents.process import main as agent_main
    from fdi.cli.options import flag, pace_of, scenario_of
    from fdi.errors import UserError

    scenario = scenario_of(args)
    clock, speed = pace_of(args, scenario)
    if args.t0 is not None and clock != "realtime":
        raise UserError("--t0: a robot can join a running clock only with --clock realtime")
    with flag("--robot"):
        return agent_main(scenario, args.robot, args.router, args.fleet, clock, speed, t0=args.t0)
