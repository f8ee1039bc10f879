"""Lorden's bound for sensor offsets at a false-alarm target: what no detector can beat on these residuals.

    python benchmarks/bound.py                       # the paper, the offset moved to s1, none in 100 robot-hours
    python benchmarks/bound.py --robot m --robot-hours 25 --runs 32

Measures the noise of the residuals on ``--runs`` fault-free batch runs and the
response of an offset on the robot's x sensor from paired runs
(``fdi.experiments.bound``), then prints, per offset: the divergence ``K`` the
fault gives within 1, 3 and 10 s (nats), against ``log(ARL)`` for no false alarm in
``--robot-hours``; Lorden's delay (when ``K`` reaches it); and the best fraction of
runs any detector finds the offset within each horizon. Two residual families: the
robot's own innovation, and with the reference residuals of the robots downstream.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

from fdi.base.loader import load
from fdi.experiments.bound import arl_samples, bounds

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"
SIZES = (0.02, 0.05, 0.1, 0.2)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default=str(PAPER))
    p.add_argument("--robot", default="s1", help="the robot whose x sensor is offset (default s1)")
    p.add_argument("--robot-hours", type=float, default=100.0, help="no false alarm in this long (default 100)")
    p.add_argument("--runs", type=int, default=16, help="fault-free batch runs the noise is measured on")
    args = p.parse_args()
    scenario = load(args.scenario)
    fault = replace(scenario.faults[0], robot=args.robot, kind="offset", target="x")
    gamma = arl_samples(0, args.robot_hours, len(scenario.ids), scenario.te)
    began = time.perf_counter()
    b = bounds(scenario, fault, SIZES, {"target": gamma}, runs=args.runs)
    print(f"{scenario.name}: offset on {args.robot}.x at t = {fault.start:g} s; no false alarm in "
          f"{args.robot_hours:g} robot-hours: log ARL = {math.log(gamma):.1f} nats; "
          f"noise of {args.runs} runs, VAR({b['order']}), {time.perf_counter() - began:.0f} s")  # fmt: skip
    horizons = [f"{h:g}" for h in b["horizons_s"]]
    for family, what in (("robot", f"{args.robot}'s innovation"), ("fleet", "with the followers' reference")):
        f = b[family]
        print(f"{what} ({f['channels']} channels)")
        print(
            f"  {'offset':>7}  {'K within ' + '/'.join(horizons) + ' s (nats)':>28}  {'Lorden':>7}  best found within"
        )
        for j, size in enumerate(SIZES):
            k = "/".join(f"{f['kl_nats'][h][j]:.1f}" for h in horizons)
            delay = f["delay_s"]["target"][j]
            best = "  ".join(f"{h} s {f['detected_within'][h]['target'][j]:.0%}" for h in horizons)
            print(f"  {size:>5g} m  {k:>28}  {f'{delay:.2f} s' if delay is not None else 'never':>7}  {best}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
