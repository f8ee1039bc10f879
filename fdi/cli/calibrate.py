"""``fdi calibrate``: thresholds from fault-free runs, saved for reuse."""

from __future__ import annotations

import argparse

HELP = "compute 3-sigma thresholds from fault-free runs"
DESCRIPTION = (
    "Run the scenario without faults (seeds calibration_seed + i), skip the warmup and write each residual's "
    "mean and sigma to a JSON file. With --recordings, take them from recorded fault-free runs of the real fleet "
    "instead (fdi up --no-faults; its runs/<run>/recording.mcap): what a robot fdi does not simulate "
    '(plant = "ros2") really does, with the timing it really has.'
)
EPILOG = (
    "examples: fdi calibrate paper -o paper.json\n"
    "          fdi calibrate ros2.toml --recordings runs/a/recording.mcap runs/b/recording.mcap -o ros2.json "
    "(docs/ros2.md)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import SCENARIO_HELP

    p.add_argument("scenario", help=SCENARIO_HELP)
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="thresholds file to write")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--runs", type=int, help="number of fault-free runs (default: [diagnoser] calibration_runs)")
    how.add_argument(
        "--recordings", nargs="+", metavar="MCAP", help="recorded fault-free runs of this fleet to calibrate from"
    )


def main(args: argparse.Namespace) -> int:
    from fdi.api import calibrate, load
    from fdi.cli.options import out
    from fdi.diagnoser.calibration import format_calibration

    th = calibrate(load(args.scenario), runs=args.runs, recordings=args.recordings or ())
    th.save(args.output)
    out(format_calibration(th, args.output))
    return 0
