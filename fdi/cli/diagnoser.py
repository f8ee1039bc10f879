"""``fdi diagnoser``: the central diagnoser's process (a service ``fdi up`` starts)."""

from __future__ import annotations

import argparse

HELP = "(service) the central diagnoser process"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_clock, add_service

    add_service(p)
    add_clock(p)
    p.add_argument("--thresholds", metavar="FILE")
    p.add_argument("-o", "--output", help="write the summary JSON here")
    p.add_argument("--t0", type=float, help="wall-clock start of a running run: a restart, which asks the recorder")
    p.add_argument("--name", default="diagnoser",
                   help="diagnoser, or diagnoser-N beside it: a standby ([deploy] diagnosers); diagnoser-sS: the Sth "
                   "shard's ([deploy] diagnoser_shards), diagnoser-sS-N its standby")  # fmt: skip


def main(args: argparse.Namespace) -> int:
    from fdi.cli.options import optional_path, pace_of, scenario_of, thresholds_of
    from fdi.diagnoser.process import main as diagnoser_main
    from fdi.errors import UserError
    from fdi.protocol.diagnosers import diagnoser_role, shard_names

    scenario = scenario_of(args)
    clock, speed = pace_of(args, scenario)
    thresholds = thresholds_of(scenario, args.thresholds)
    if args.t0 is not None and clock != "realtime":
        raise UserError("--t0: the diagnoser can join a running clock only with --clock realtime")
    shards = shard_names(scenario.deploy.diagnoser_shards)
    if (role := diagnoser_role(args.name)) is None or role[0] not in shards:
        standby = "diagnoser-N (N >= 2)" if len(shards) == 1 else "any of them with -N (N >= 2): a standby"
        raise UserError(f"--name: expected {', '.join(shards)} or {standby}; got {args.name!r}")
    output = optional_path(args.output)
    return diagnoser_main(scenario, thresholds, args.router, args.fleet, clock, speed, output, t0=args.t0,
                          name=args.name)  # fmt: skip
