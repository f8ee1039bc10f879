"""``clock_skew`` on s1 of the paper, through ``fdi up``: what the diagnosis says of each skew.

    python benchmarks/clock_skew.py                       # the skews below, from t = 0 and from t = 10 s
    python benchmarks/clock_skew.py --skew 0.5 --skew -1.5 --speed 1

Each row is one realtime run of scenarios/paper.toml without its sensor fault, 20 s long,
s1's wall clock off by the skew (s, > 0 ahead) from ``start`` (for 5 s when it is 10 s).
The fleet's tolerance is 10 steps of wall time (0.05 s at speed 2): beyond it the
diagnoser should name ``clock s1``, and nothing should be isolated or called a link.
Prints, per run: the events (kind, robot, channel, t), the offset the diagnoser measured,
what was isolated, the false alarms, and the batches the diagnoser refused.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SKEWS = (0.02, 0.5, -0.5, 1.5, -1.5)


def run(skew: float, start: float, speed: float, work: Path) -> dict:
    """One ``fdi up --json`` with s1's clock ``skew`` s off from ``start``; its summary."""
    base = PAPER.read_text().split("[[faults]]")[0].replace("duration = 30.0", "duration = 20.0")
    end = "duration = 5.0\n" if start > 0 else ""
    fault = f'\n[[faults]]\nrobot = "s1"\nkind = "clock_skew"\nmagnitude = {skew}\nstart = {start}\n{end}'
    scenario = work / f"skew{skew:+g}-at{start:g}.toml"
    scenario.write_text(base + fault)
    out = subprocess.run(
        [sys.executable, "-m", "fdi.cli", "up", str(scenario), "--json", "--no-plots", "--speed", f"{speed:g}",
         "--runs-dir", str(work / "runs")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    if not out.stdout.strip():
        raise SystemExit(f"fdi up failed ({out.returncode}): {out.stderr[-2000:]}")
    return json.loads(out.stdout)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--skew", type=float, action="append", help=f"s1's clock offset, s (default {SKEWS})")
    p.add_argument("--start", type=float, action="append", help="when it begins, s (default 0 and 10)")
    p.add_argument("--speed", type=float, default=2.0)
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="fdi-clock-skew-"))
    print(f"speed {args.speed:g}: tolerance {10 * 0.01 / args.speed:.3f} s of wall time; runs in {work}")
    print(f"{'skew':>6} {'from':>5}  {'measured':>8}  {'isolated':<9} {'false':>5} {'refused':>7}  events")
    for start in args.start or (0.0, 10.0):
        for skew in args.skew or SKEWS:
            s = run(skew, start, args.speed, work)
            events = ", ".join(
                f"{e['kind']} {e.get('robot', '')} {e.get('channel', '')} {e['t']:.2f}".replace("  ", " ")
                for e in s["events"]
            )
            offset = s.get("clock_offsets_s", {}).get("s1")
            refused = sum(s["rejected_by"]["diagnoser"].values())
            measured = f"{offset:+.3f}" if offset is not None else "-"
            print(f"{skew:>+6g} {start:>5g}  {measured:>8}  {','.join(s['isolated']) or '-':<9} "
                  f"{len(s['false_alarms']):>5} {refused:>7}  {events or 'none'}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
