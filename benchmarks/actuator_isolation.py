"""Actuator faults isolated at their source: chain, star and tree, every robot, with the Monte-Carlo batch.

For each graph (the paper chain of 3, a star of 4 and a binary tree of 4, made by
``fdi generate`` from the paper scenario), each actuator fault (loss of 50 % and
80 % of the acceleration, a bias of 0.2 m/s^2 on it, a bias of 0.2 rad/s on the turn
rate), each robot, ``--runs`` batch runs (fault at t = 15 s) are judged with the
scenario's detector and decision rule (the defaults unless ``--detector`` or
``--decision``). It prints the fraction of runs whose verdict is exactly the
faulty robot, and the median detection delay at it.

    .venv/bin/python benchmarks/actuator_isolation.py [--runs 200] [--detector isum] [--decision local]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
import tomllib
from dataclasses import replace
from pathlib import Path

from fdi.base.fault import Fault
from fdi.base.fleets import fleet_toml
from fdi.base.loader import load, loads
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_batch, calibration_seeds
from fdi.experiments.mc import run_batch

ROOT = Path(__file__).resolve().parent.parent
FAULTS = (
    ("actuator_loss", "a", 0.5),
    ("actuator_loss", "a", 0.8),
    ("actuator_bias", "a", 0.2),
    ("actuator_bias", "omega", 0.2),
)


def graphs() -> dict[str, Scenario]:
    paper = ROOT / "scenarios" / "paper.toml"
    base = tomllib.loads(paper.read_text())
    return {
        "chain 3": load(paper),
        "star 4": loads(fleet_toml(base, "star", 4), "star 4"),
        "tree 4": loads(fleet_toml(base, "tree", 4), "tree 4"),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--detector")
    ap.add_argument("--decision")
    ap.add_argument("--json", metavar="FILE", help="also write the rows here")
    args = ap.parse_args()
    rows = []
    t0 = time.perf_counter()
    for graph, scenario in graphs().items():
        if args.detector:
            scenario = scenario.with_detector(args.detector)
        if args.decision:
            scenario = scenario.with_decision(args.decision)
        thresholds = calibrate_batch(scenario, calibration_seeds(scenario))
        d = scenario.diagnoser
        print(f"{graph}: detector {d.detector}, decision {d.decision}, {args.runs} runs per case", flush=True)
        print(f"  {'fault':<28}" + "".join(f"{r:>16}" for r in scenario.ids))
        for kind, target, size in FAULTS:
            cells = []
            for robot in scenario.ids:
                faulty = replace(scenario, faults=(Fault(robot, kind, target, size, 15.0),))
                result = run_batch(faulty, thresholds, args.runs, first_seed=50_000, scalar=1.0)
                delays = result.detection_delays[robot]
                delay = statistics.median(delays) if delays else None
                isolated = result.isolated / result.runs
                rows.append({"graph": graph, "fault": f"{kind} {target} {size:g}", "robot": robot,
                             "isolated": isolated, "delay_s": delay, "runs": result.runs})  # fmt: skip
                cells.append(f"{isolated:>7.1%} " + (f"{delay:>5.2f} s" if delay is not None else "      -"))
            print(f"  {kind + ' ' + target + ' ' + format(size, 'g'):<28}" + "".join(f"{c:>16}" for c in cells),
                  flush=True)  # fmt: skip
    worst = min(rows, key=lambda r: r["isolated"])
    print(f"worst: {worst['isolated']:.1%} ({worst['graph']}, {worst['fault']} on {worst['robot']}); "
          f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
