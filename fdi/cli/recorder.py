"""``fdi recorder``: the MCAP recorder's process (a service ``fdi up`` starts)."""

from __future__ import annotations

import argparse

HELP = "(service) the MCAP recorder process"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_service

    add_service(p)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--t0", type=float, help="wall-clock start of a running run: a restart, which takes over -o first")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.base.loader import loads, scenario_path
    from fdi.cli.options import scenario_of
    from fdi.recorder.process import main as recorder_main

    scenario = scenario_of(args)
    text = scenario_path(args.scenario).read_text()
    if scenario.recovery and not loads(text).recovery:  # --recover: the recording's scenario says it acted
        text = scenario.to_toml()
    return recorder_main(
        args.router, args.fleet, Path(args.output), text, scenario.seed, scenario.faults, resume=args.t0 is not None
    )
