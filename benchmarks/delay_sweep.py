"""How a delay on the m -> s1 link shifts the downstream alarms (in-process simulator).

For each delay the thresholds are recalibrated under that delay (as DESIGN.md
asks: delay changes the nominal residuals), then the paper fault is diagnosed
over several seeds. Prints the median detection delay at each robot.

    .venv/bin/python benchmarks/delay_sweep.py [--delays 0 0.05 0.1 0.2] [--seeds 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import run_all

from fdi.base.loader import load
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.protocol.links import LinkSpec


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/paper.toml")
    ap.add_argument("--delays", type=float, nargs="+", default=[0.0, 0.05, 0.1, 0.2])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    base = load(args.scenario)
    print(
        f"{'delay m->s1 (ms)':>17}"
        + "".join(f"{'alarm ' + r + ' (s)':>14}" for r in base.ids)
        + f"{'isolated':>10}{'false alarms':>14}"
    )
    for d in args.delays:
        sc = base.with_link(LinkSpec(base.ids[0], base.ids[1], delay=d)) if d > 0 else base
        th = calibrate_scenario(sc)
        outs = run_all([(sc.with_seed(s), th) for s in range(4000, 4000 + args.seeds)])
        cols = []
        for r in base.ids:
            vals = [o["detection_delay_s"][r] for o in outs if o["detection_delay_s"][r] is not None]
            cols.append(f"{statistics.median(vals):.3f}" if vals else "-")
        iso = sum(o["isolated"] == [base.faults[0].robot] for o in outs)
        fa = sum(len(o["false_alarms"]) for o in outs)
        print(f"{d * 1000:>17.0f}" + "".join(f"{c:>14}" for c in cols) + f"{iso:>6}/{len(outs)}{fa:>14}")


if __name__ == "__main__":
    main()
