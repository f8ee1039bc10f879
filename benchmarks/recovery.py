"""Containment with the recovery off and on, per fault kind, on the paper's chain (docs/recovery.md's table).

For each fault, ``fdi.api.containment`` (what ``fdi mc --recover`` prints) over ``--runs`` seeds:
each seed fault-free (its band), faulty, and faulty with ``[recovery] enabled``. Then
``--free-runs`` fault-free seeds with recovery on, counting actions and false alarms. Prints one
markdown row per fault; ``--json`` the whole results.

    .venv/bin/python benchmarks/recovery.py [--runs 20] [--free-runs 480] [--json]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

from fdi.api import calibrate, containment, load
from fdi.base.fault import Fault

#: The faults measured, each on the paper's master (and the paper's own on s1).
FAULTS = {
    "offset x 0.5 m on m (the paper's)": Fault("m", "offset", "x", 0.5, 15.0),
    "offset x 0.5 m on s1": Fault("s1", "offset", "x", 0.5, 15.0),
    "stuck x on m": Fault("m", "stuck", "x", 0.0, 15.0),
    "noise x 0.1 m on m": Fault("m", "noise", "x", 0.1, 15.0),
    "actuator_bias a 0.5 m/s² on m": Fault("m", "actuator_bias", "a", 0.5, 15.0),
    "actuator_bias ω 0.3 rad/s on m (from 12 s)": Fault("m", "actuator_bias", "omega", 0.3, 12.0),
    "drift x 0.05 m/s on m": Fault("m", "drift", "x", 0.05, 15.0),
    "actuator_loss a 0.5 on m": Fault("m", "actuator_loss", "a", 0.5, 15.0),
}


def _cell(side: dict[str, object]) -> str:
    back = f"{side['back_s_median']:.1f} s" if side["back_s_median"] is not None else "-"
    return f"{side['contained']:.0%} | {back} | {side['late_m_max']:.2f} m"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20, help="seeds per fault (default 20)")
    ap.add_argument("--free-runs", type=int, default=480, help="fault-free seeds with recovery on (default 480)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    paper = load("paper")
    th = calibrate(paper)
    results: dict[str, dict[str, object]] = {}
    for name, fault in FAULTS.items():
        t0 = time.perf_counter()
        r = containment(replace(paper, faults=(fault,)), args.runs, 10_000, th).to_dict()
        r["wall_s"] = round(time.perf_counter() - t0, 1)
        results[name] = r
    t0 = time.perf_counter()
    free = containment(paper.without_faults(), args.free_runs, 20_000, th).to_dict()
    free["wall_s"] = round(time.perf_counter() - t0, 1)
    results["fault-free"] = free
    if args.json:
        print(json.dumps(results))
        return
    print("| fault | actions (wrong robot, kind) | contained, off | back | worst from 7 s | contained, on | back "
          "| worst from 7 s |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in FAULTS:
        r = results[name]
        print(f"| {name} | {r['actions']} ({r['wrong_robot']}, {r['wrong_kind']}) | {_cell(r['off'])} | "
              f"{_cell(r['on'])} |")  # fmt: skip
    print(f"\nfault-free, recovery on: {free['runs']} runs, {free['actions']} actions, "
          f"{free['false_alarms']} false alarms ({free['wall_s']} s)")  # fmt: skip


if __name__ == "__main__":
    main()
