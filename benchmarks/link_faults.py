"""``link_down`` on edges of the paper chain and of a 10-robot star, over many seeds, in the simulator.

    python benchmarks/link_faults.py               # 20 seeds each
    python benchmarks/link_faults.py --seeds 5

For each edge, the edge goes down at t = 15 s for good; a seed counts as right when the
diagnosis has exactly one ``link`` event, naming that edge, within 2 s, no robot
isolated and no false alarm. Prints the count, how many seeds blamed a robot, and the
range of the link event's delay.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.fleets import fleet_toml
from fdi.base.loader import load, loads
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_batch, calibration_seeds
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.thresholds import Thresholds

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
START = 15.0


def _summary(args: tuple[Scenario, Thresholds, int]) -> dict[str, Any]:
    scenario, thresholds, seed = args
    scenario = scenario.with_seed(seed)
    return diagnose(scenario, simulate(scenario).residuals_in_order(), thresholds)[1]


def _measure(fleet: Scenario, thresholds: Thresholds, edge: tuple[str, str], seeds: int) -> str:
    src, dst = edge
    scenario = replace(fleet, faults=(Fault(dst, "link_down", start=START, source=src),))
    with ProcessPoolExecutor(2) as pool:
        summaries = list(pool.map(_summary, [(scenario, thresholds, s) for s in range(1, seeds + 1)]))
    right = blamed = 0
    delays = []
    for s in summaries:
        links = [e for e in s["events"] if e["kind"] == "link"]
        delays += [links[0]["t"] - START] if links else []
        named = [(e["candidates"], e["robot"]) for e in links] == [([src], dst)]
        right += named and links[0]["t"] - START <= 2.0 and not s["isolated"] and not s["false_alarms"]
        blamed += bool(s["isolated"])
    span = f"{min(delays):.2f}-{max(delays):.2f} s" if delays else "-"
    return f"{fleet.name:<8}{src}->{dst:<5}{right:>3}/{seeds} right, {blamed} blamed a robot, link after {span}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=20)
    args = p.parse_args()
    paper = load(PAPER)
    star = loads(fleet_toml(tomllib.loads(PAPER.read_text()), "star", 10))
    for fleet, edges in ((paper, [("m", "s1"), ("s1", "s2")]), (star, [("m", "r1"), ("m", "r5"), ("m", "r9")])):
        thresholds = calibrate_batch(fleet.without_faults(), calibration_seeds(fleet))
        for edge in edges:
            print(_measure(fleet, thresholds, edge, args.seeds), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
