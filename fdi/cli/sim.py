"""``fdi sim``: the whole fleet and the diagnoser in one process, the diagnosis printed."""

from __future__ import annotations

import argparse

HELP = "run the whole fleet and the diagnoser in one process"
DESCRIPTION = (
    "Run every robot and the diagnoser in one process (lockstep) and print the diagnosis. "
    "Without --thresholds it first calibrates on fault-free runs."
)
EPILOG = "example: fdi sim paper --fault-on s1 --json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_detector, add_scenario

    add_scenario(p, recover=True)
    p.add_argument("--thresholds", metavar="FILE", help="thresholds from `fdi calibrate`")
    add_detector(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.add_argument("--plots", metavar="DIR", help="also write the figures to DIR")


def main(args: argparse.Namespace) -> int:
    import json

    from fdi.api import diagnose, simulate
    from fdi.cli.options import announce_calibration, out, scenario_of
    from fdi.diagnoser.summary import format_summary

    scenario = scenario_of(args)
    if not args.thresholds:
        announce_calibration(scenario)
    run = simulate(scenario, thresholds=args.thresholds)
    summary = diagnose(run).to_dict() | {"messages": run.trace.counts(), "wall_s": round(run.wall_s, 3)}
    if args.plots:
        summary["plots"] = [str(f) for f in run.plot_files(args.plots)]
    out(json.dumps(summary) if args.json else format_summary(summary, scenario))
    return 0
