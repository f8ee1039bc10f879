"""Measured against structural signature tables: sensed and communicated coupling.

For each fault location, the reference residuals that actually fired (the
decision's latched pattern, so under the ``table`` decision rule) over several
seeds, beside the table derived from the graph. Under ``communicated`` coupling a biased sensor barely moves the
published estimate, so the fault propagates much less.

    .venv/bin/python benchmarks/signatures.py [--seeds 5]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import run_all

from fdi.base.loader import load
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.diagnoser.signatures import reachability


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/paper.toml")
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    base = load(args.scenario)
    n = len(base.ids)
    for coupling in ("sensed", "communicated"):
        sc = replace(base, coupling=coupling).with_decision("table")
        th = calibrate_scenario(sc)
        print(f"\ncoupling {coupling}: fired reference residuals (structural in brackets), isolation outcome")
        print("  fault on" + "".join(f"{r:>9}" for r in base.ids) + "   outcome")
        structural = reachability(sc.adjacency)
        for j, robot in enumerate(base.ids):
            outs = run_all([(sc.with_faults_on(robot).with_seed(s), th) for s in range(5000, 5000 + args.seeds)])
            fired = [0] * n
            outcomes: dict[str, int] = {}
            for o in outs:
                decision = next((e for e in o["events"] if e["kind"] in ("isolated", "ambiguous")), None)
                if decision is None:
                    outcomes["not detected"] = outcomes.get("not detected", 0) + 1
                    continue
                for i in range(n):
                    fired[i] += decision["signature"][i]
                label = decision.get("robot") or "{" + ",".join(decision.get("candidates", [])) + "}"
                key = f"{decision['kind']} {label}"
                outcomes[key] = outcomes.get(key, 0) + 1
            row = "".join(f"{fired[i]}/{len(outs)}[{structural[j][i]}]".rjust(9) for i in range(n))
            print(f"  {robot:<8}{row}   " + ", ".join(f"{k} x{v}" for k, v in outcomes.items()))


if __name__ == "__main__":
    main()
