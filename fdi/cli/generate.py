"""``fdi generate``: a scenario with a generated fleet (chain, star, tree or ring of N robots)."""

from __future__ import annotations

import argparse

from fdi.base.fleets import TOPOLOGIES

HELP = "write a scenario with a generated fleet: chain, star, tree or ring of N robots"
DESCRIPTION = (
    "Take a base scenario (noise, tuning, faults, diagnoser and deploy settings) and replace its robots and graph "
    "with N robots on a chain, a star, a binary tree or a ring. Robot m leads, r1 ... r<N-1> follow."
)
EPILOG = "example: fdi generate star 50 -o star50.toml   (then fdi up star50.toml)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("topology", choices=TOPOLOGIES)
    p.add_argument("robots", type=int, help="number of robots, the leader included")
    p.add_argument("--from", dest="base", default="paper", help="base scenario, a file or a shipped name (paper)")
    p.add_argument("--name", help="scenario name (default: <topology><N>)")
    p.add_argument("-o", "--output", metavar="FILE", help="write here (default: stdout)")


def main(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from fdi.api import generate
    from fdi.cli.options import out

    text, scenario = generate(args.topology, args.robots, base=args.base, name=args.name)
    if args.output:
        Path(args.output).write_text(text)
        out(f"wrote {args.output}: {scenario.name}, {len(scenario.ids)} robots ({args.topology})")
    else:
        sys.stdout.write(text)
    return 0
