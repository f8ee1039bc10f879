"""Minimum detectable fault: detection and isolation against the size of the paper's offset.

The offset on the master's x sensor (t = 15 s) is swept; for each size the
default detector's detection rate, median delay at the source, isolation outcome
and what isolated it (the reference pattern of a table decision, or the channel of
a local isolation) are printed over several seeds. ``fdi compare`` measures the
same curve over hundreds of batch runs.

    .venv/bin/python benchmarks/fault_size.py [--sizes 0.02 0.05 0.1 0.2 0.5] [--seeds 5]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import run_all

from fdi.base.loader import load
from fdi.diagnoser.calibration import calibrate_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/paper.toml")
    ap.add_argument("--sizes", type=float, nargs="+", default=[0.02, 0.05, 0.1, 0.2, 0.5])
    ap.add_argument("--seeds", type=int, default=5)
    args = ap.parse_args()
    base = load(args.scenario)
    th = calibrate_scenario(base)
    (fault,) = base.faults
    print(
        f"{fault.kind} on {fault.robot}.{fault.target} from t = {fault.start:g} s, "
        f"sensor noise {base.noise.measurement:g} m, {args.seeds} seeds each"
    )
    print(f"{'size (m)':>9}{'detected':>10}{'delay (s)':>11}{'isolated':>10}  what isolated it")
    for size in args.sizes:
        sc = replace(base, faults=(replace(fault, magnitude=size),))
        outs = run_all([(sc.with_seed(s), th) for s in range(6000, 6000 + args.seeds)])
        delays = [o["detection_delay_s"][fault.robot] for o in outs if o["detection_delay_s"][fault.robot] is not None]
        iso = sum(o["isolated"] == [fault.robot] for o in outs)
        patterns = sorted({_evidence(o, len(sc.ids)) for o in outs})
        delay = f"{statistics.median(delays):.3f}" if delays else "-"
        print(f"{size:>9.3f}{len(delays):>6}/{len(outs)}{delay:>11}{iso:>6}/{len(outs)}  {', '.join(patterns)}")


def _evidence(summary: dict[str, object], n: int) -> str:
    """The first decision's evidence: its channel (a local isolation) or its reference pattern."""
    events = summary["events"]
    assert isinstance(events, list)
    decision = next((e for e in events if e["kind"] in ("isolated", "ambiguous")), None)
    if decision is None:
        return "-"
    if "channel" in decision:
        return f"{decision['channel']} of {decision['robot']}"
    return f"reference {decision['signature'][:n]}"


if __name__ == "__main__":
    main()
