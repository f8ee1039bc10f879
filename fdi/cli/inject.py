"""``fdi inject``: a fault sent to one robot of a running deployment."""

from __future__ import annotations

import argparse

HELP = "inject a fault into a running deployment"
DESCRIPTION = (
    "Send a fault to ROBOT over its command key, e.g. `fdi inject s1 --kind offset --target x --magnitude 0.5`. "
    "A link fault goes to the edge's receiving end: `fdi inject s1 --kind link_down --from m --duration 5` "
    "cuts m->s1 for 5 s; `fdi inject s1 --kind clock_skew --magnitude 0.5` puts s1's wall clock 0.5 s ahead. "
    "Without --start the fault starts at the robot's current time."
)
#: The fault's keys, as the command takes them (docs/scenario.md, [[faults]]).
FAULT_KEYS = ("target", "magnitude", "start", "end", "duration", "period", "duty")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("robot")
    p.add_argument("--kind", default="offset", help="fault kind (docs/scenario.md), default offset")
    p.add_argument("--target", help="x/y (sensor) or omega/a (actuator)")
    p.add_argument("--magnitude", type=float, help="m, m/s, rad/s or m/s^2; s for link_delay, clock_skew")
    p.add_argument("--start", type=float, help="simulation time (s); default: now")
    p.add_argument("--end", type=float)
    p.add_argument("--duration", type=float, help="seconds from --start (instead of --end)")
    p.add_argument("--from", dest="source", metavar="ROBOT", help="a link fault's sending end (ROBOT receives)")
    p.add_argument("--period", type=float)
    p.add_argument("--duty", type=float)
    p.add_argument("--clear", action="store_true", help="clear the robot's faults instead")
    p.add_argument("--run", help="run folder or name (default: the latest)")
    p.add_argument("--runs-dir", default="runs")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.cli.options import out
    from fdi.deploy.control import find_run, inject

    fault: dict[str, object] = {"kind": args.kind}
    fault |= {key: getattr(args, key) for key in FAULT_KEYS if getattr(args, key) is not None}
    if args.source is not None:
        fault["from"] = args.source
    out(inject(find_run(args.run, Path(args.runs_dir)), args.robot, fault, "clear" if args.clear else "inject"))
    return 0
