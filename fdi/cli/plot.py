"""``fdi plot``: the paper's figures, from a scenario (simulated first) or a recording."""

from __future__ import annotations

import argparse

HELP = "draw the paper's figures from a scenario or a recording"
DESCRIPTION = (
    "Write trajectories.png, positions.png, controls.png and residuals.png. SOURCE is a scenario (simulated "
    "first) or an .mcap recording."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_faults

    p.add_argument("source", help="scenario (file or shipped name) or recording .mcap")
    p.add_argument("-o", "--output", default="plots", metavar="DIR", help="output folder (default: plots)")
    p.add_argument("--thresholds", metavar="FILE", help="thresholds for the bands (default: calibrate)")
    p.add_argument("--seed", type=int)
    add_faults(p)


def main(args: argparse.Namespace) -> int:
    from fdi.api import read_recording, recorded_run, simulate
    from fdi.cli.options import announce_calibration, out, scenario_of

    if args.source.endswith(".mcap"):
        rec = read_recording(args.source)
        if not args.thresholds:
            announce_calibration(rec.scenario)
        run = recorded_run(rec, args.thresholds)
    else:
        scenario = scenario_of(args, args.source)
        if not args.thresholds:
            announce_calibration(scenario)
        run = simulate(scenario, thresholds=args.thresholds)
    for f in run.plot_files(args.output):
        out(str(f))
    return 0
