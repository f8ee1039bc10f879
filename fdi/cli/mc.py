"""``fdi mc``: many runs at once, vectorised over runs; false alarms per robot-hour, isolation."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fdi.base.scenario import Scenario

HELP = "Monte-Carlo: many runs at once, vectorised over runs; false alarms per robot-hour, isolation"
DESCRIPTION = (
    "Simulate RUNS runs of the scenario at once (numpy over the runs; each run follows the scalar simulator with "
    "its seed), judge them with the default detector, and report false alarms per robot-hour, isolation and "
    "detection delays, and the speed against the scalar simulator measured in the same run. Thresholds: "
    "calibrated on batch runs (the scalar calibration's seeds) unless given."
)
EPILOG = """examples:
  fdi mc paper --no-faults --runs 1200              # 25 robot-hours
  fdi mc paper --no-faults --runs 4800 --workers 2  # 100 robot-hours on 2 local dask workers, same numbers
  fdi mc paper --no-faults --runs 4800 --workers 2 --resume   # after an interrupt: the shards left only
  fdi mc paper --recover --runs 20                  # containment, recovery off and on (docs/recovery.md)"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_cluster, add_detector, add_resume, add_scenario

    add_scenario(p, seed=False)
    p.add_argument("--runs", type=int, default=400, help="runs to simulate (default 400)")
    add_detector(p)
    p.add_argument("--first-seed", type=int, default=10_000, help="seed of the first run (default 10000)")
    p.add_argument("--thresholds", metavar="FILE", help="thresholds (default: calibrate on batch runs)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    add_cluster(p)
    add_resume(p, "OUT/shards")
    p.add_argument("-o", "--output", metavar="OUT",
                   help="where a cluster run keeps its finished shards (default: RUNS_DIR/mc-<scenario>)")  # fmt: skip
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--recover", action="store_true",
                   help="containment: each run with the recovery off and on, the diagnoser stepped with it (the "
                        "scalar simulator on every core, not the batch; docs/recovery.md)")  # fmt: skip
    p.add_argument("--wmsr", action="store_true",
                   help="with --recover: each run under W-MSR resilient consensus too ([graph] f; the graph must be "
                        "(2f+1)-robust: fdi generate robust N)")  # fmt: skip


def main(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    from fdi.api import mc
    from fdi.cli.options import cluster_of, out, scenario_of
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.mc import format_mc
    from fdi.experiments.progress import Progress

    scenario = scenario_of(args)
    if args.recover:
        return _contain(args, scenario)
    if args.wmsr:
        from fdi.errors import UserError

        raise UserError("--wmsr: a comparison with the recovery; add --recover")
    cluster = cluster_of(args, args.resume)
    folder = Path(args.output) if args.output else Path(args.runs_dir) / f"mc-{scenario.name}"
    if not args.thresholds:
        seeds = calibration_seeds(scenario)
        sys.stderr.write(f"fdi mc: calibrating on {len(seeds)} fault-free batch runs (seeds {seeds[0]}-{seeds[-1]})\n")
    with Progress(max(args.runs, 1), "runs") as bar:
        result = mc(scenario, args.runs, args.first_seed, args.thresholds, bar, cluster=cluster,
                    shards=folder / "shards")  # fmt: skip
    out(json.dumps(result.to_dict()) if args.json else format_mc(result.to_dict()))
    return 0


def _contain(args: argparse.Namespace, scenario: Scenario) -> int:
    import json

    from fdi.api import containment
    from fdi.cli.options import out
    from fdi.errors import UserError
    from fdi.experiments.containment import format_containment

    if args.workers or args.scheduler or args.resume:
        raise UserError("--recover: runs on this machine's cores; --workers, --scheduler and --resume are the batch's")
    result = containment(scenario, args.runs, args.first_seed, args.thresholds, wmsr=args.wmsr)
    out(json.dumps(result.to_dict()) if args.json else format_containment(result.to_dict()))
    return 0
