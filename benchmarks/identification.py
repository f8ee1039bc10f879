"""What the diagnoser identifies, fault by fault: the paper chain's robots under nine faults and several seeds.

Each run is the paper scenario (30 s) with one fault from t = 15 s on one robot, simulated and
diagnosed as ``fdi sim`` does. It prints, per run, the injected kind and target, the last answer,
the magnitude's error, whether the 95 % interval holds the true size, and how long after the
isolation the first right answer came; then the totals. docs/detection.md quotes them.

    .venv/bin/python benchmarks/identification.py [--seeds 3] [--robots 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from typing import Any

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.loader import load
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.thresholds import Thresholds

#: name -> (kind, target, magnitude, end): an offset in x and in y, a small offset, and each other kind once.
FAULTS: dict[str, tuple[str, str, float, float]] = {
    "offset": ("offset", "x", 0.5, float("inf")),
    "offset_y": ("offset", "y", 0.2, float("inf")),
    "small": ("offset", "x", 0.1, float("inf")),
    "drift": ("drift", "x", 0.1, float("inf")),
    "stuck": ("stuck", "x", 0.0, float("inf")),
    "noise": ("noise", "x", 0.2, 20.0),
    "actuator_loss": ("actuator_loss", "a", 0.8, float("inf")),
    "actuator_bias": ("actuator_bias", "a", 0.3, float("inf")),
    "bias_omega": ("actuator_bias", "omega", 0.2, float("inf")),
}
#: Kinds whose size is compared (the ones the targets name: offsets and biases).
SIZED = ("offset", "actuator_bias")


def one(job: tuple[Scenario, Thresholds, str, str, int]) -> dict[str, Any]:
    """One faulty run: what it was identified as, against what was injected."""
    base, thresholds, name, robot, seed = job
    kind, target, magnitude, end = FAULTS[name]
    scenario = replace(base, faults=(Fault(robot, kind, target, magnitude, 15.0, end),), seed=seed)
    diagnosis, _ = diagnose(scenario, simulate(scenario).residuals_in_order(), thresholds)
    answers = [e for e in diagnosis.events if e.kind in ("identified", "unidentified") and e.robot == robot]
    isolated = next((e.t for e in diagnosis.events if e.kind == "isolated" and e.robot == robot), None)
    last = answers[-1] if answers else None
    got = "none" if last is None else last.channel if last.kind == "identified" else "unidentified"
    want = f"{kind}:{target}"
    first = next((e.t for e in answers if e.kind == "identified" and e.channel == want), None)
    size = tuple(last.size) if last is not None and last.size else None
    return {"name": name, "robot": robot, "seed": seed, "want": want, "got": got, "magnitude": magnitude,
            "size": size, "after": None if first is None or isolated is None else first - isolated}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/paper.toml")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per fault and robot (from 1)")
    ap.add_argument("--robots", type=int, default=3, help="the first this many robots of the fleet")
    args = ap.parse_args()
    base = replace(load(args.scenario), duration=30.0)
    thresholds = calibrate_scenario(base)
    jobs = [(base, thresholds, name, robot, seed) for name in FAULTS for robot in base.ids[: args.robots]
            for seed in range(1, args.seeds + 1)]  # fmt: skip
    with ProcessPoolExecutor(os.cpu_count() or 1, mp_context=get_context("fork")) as pool:
        rows = list(pool.map(one, jobs))
    errors, covered, sized = [], 0, 0
    for r in rows:
        right = r["want"] == r["got"]
        size, note = r["size"], ""
        if right and size is not None and r["magnitude"]:
            error = (size[0] - r["magnitude"]) / r["magnitude"]
            inside = size[1] <= r["magnitude"] <= size[2]
            covered, sized = covered + inside, sized + 1
            note = f"{error:+.0%} {'inside' if inside else 'outside'}"
            if r["want"].split(":")[0] in SIZED:
                errors.append(abs(error))
        after = f"{r['after']:.1f} s" if r["after"] is not None else ""
        print(f"{r['name']:14s} {r['robot']:4s} seed {r['seed']}  want {r['want']:20s} got {r['got']:22s} "
              f"{'right' if right else 'WRONG'}  {note:16s} {after}")  # fmt: skip
    right = sum(r["want"] == r["got"] for r in rows)
    print(f"\nkind and target right: {right} of {len(rows)}")
    if errors:
        print(f"magnitude error (median, offsets and biases named right): {statistics.median(errors):.1%}")
    print(f"true size inside the 95 % interval: {covered} of {sized}")


if __name__ == "__main__":
    main()
