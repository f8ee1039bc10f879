"""``fdi calibrate``: thresholds from fault-free runs, saved for reuse."""

from __future__ import annotations

import argparse

HELP = "compute 3-sigma thresholds from fault-free runs"
DESCRIPTION = (
    "Run the scenario without faults (seeds calibration_seed + i), skip the warmup and write each residual's "
    "mean and sigma to a JSON file."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import SCENARIO_HELP

    p.add_argument("scenario", help=SCENARIO_HELP)
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="thresholds file to write")
    p.add_argument("--runs", type=int, help="number of fault-free runs (default: [diagnoser] calibration_runs)")


def main(args: argparse.Namespace) -> int:
    from fdi.api import calibrate, load
    from fdi.cli.options import out
    from fdi.diagnoser.calibration import format_calibration

    th = calibrate(load(args.scenario), runs=args.runs)
    th.save(args.output)
    out(format_calibration(th, args.output))
    return 0
