"""Detectors compared on the paper scenario: false alarms, detection delay, isolation.

Thresholds are calibrated once (seeds 1000..1004); every evaluation seed differs.
For each detector it prints the false-alarm onsets per robot-hour on fault-free
runs, the detection delay at the source of the paper's fault, and the isolation
outcome with the fault on each robot.

    .venv/bin/python benchmarks/false_alarms.py [--seeds 20]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import run_all

from fdi.base.loader import load
from fdi.diagnoser.calibration import calibrate_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/paper.toml")
    ap.add_argument("--seeds", type=int, default=20, help="fault-free seeds per detector (and faulty seeds / 4)")
    args = ap.parse_args()
    base = load(args.scenario)
    started = time.perf_counter()
    th = calibrate_scenario(base)
    clean_seeds = range(2000, 2000 + args.seeds)
    fault_seeds = range(3000, 3000 + max(3, args.seeds // 4))
    hours = len(clean_seeds) * len(base.ids) * (base.duration - base.diagnoser.warmup) / 3600
    print(
        f"scenario {base.name}: thresholds from {th.runs} runs; {len(clean_seeds)} fault-free seeds "
        f"({hours * 60:.1f} robot-minutes after warmup), {len(fault_seeds)} faulty seeds per location\n"
    )
    print(
        f"{'detector':<12}{'false alarms':>13}{'per robot-h':>13}{'runs w/ FA':>12}"
        f"{'delay at m (s)':>16}{'isolated m/s1/s2':>18}"
    )
    for det in ("paper", "persistence", "cusum"):
        sc = replace(base, diagnoser=replace(base.diagnoser, detector=det))
        clean = run_all([(sc.without_faults().with_seed(s), th) for s in clean_seeds])
        onsets = [len(o["alarms"]) for o in clean]
        hit = []
        delays = []
        for robot in sc.ids:
            outs = run_all([(sc.with_faults_on(robot).with_seed(s), th) for s in fault_seeds])
            hit.append(sum(o["isolated"] == [robot] for o in outs))
            if robot == sc.ids[0]:
                delays = [o["detection_delay_s"][robot] for o in outs if o["detection_delay_s"][robot] is not None]
        delay = f"{statistics.median(delays):.3f}" if delays else "-"
        iso = " ".join(f"{h}/{len(fault_seeds)}" for h in hit)
        print(
            f"{det:<12}{sum(onsets):>13}{sum(onsets) / hours:>13.0f}{sum(1 for n in onsets if n):>12}"
            f"{delay:>16}{iso:>18}"
        )
    print(f"\n({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
