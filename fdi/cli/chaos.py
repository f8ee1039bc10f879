"""``fdi chaos``: run a timed plan of kills, pauses, link and physical faults against a live deployment."""

from __future__ import annotations

import argparse

HELP = "kill, pause and fault a live deployment on a timed plan; report what was diagnosed and lost"
DESCRIPTION = (
    "Start SCENARIO in the background (its own faults left out), carry out PLAN.toml's [[chaos]] rows at their "
    "scenario times (kill = SERVICE, pause = SERVICE with duration, fault = a [[faults]] table), and report for "
    "each row what it should give, what was diagnosed, when it was detected and isolated, and what was lost. "
    'A plan\'s [scenario] table changes the scenario (e.g. duration, "deploy.diagnosers" = 2). See '
    "docs/reliability.md."
)
EPILOG = "example: fdi chaos scenarios/paper.toml --plan examples/chaos.toml --json"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_scenario

    add_scenario(p, faults=False)
    p.add_argument("--plan", required=True, metavar="PLAN.toml", help="the timed rows ([[chaos]])")
    p.add_argument("--speed", type=float, default=1.0, help="realtime speed (default 1)")
    p.add_argument("--thresholds", metavar="FILE", help="from fdi calibrate (default: calibrated first)")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--json", action="store_true", help="print the rows as one JSON array")
    p.add_argument("-o", "--output", metavar="FILE", help="also write the rows' JSON here")


def main(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from fdi.cli.options import optional_path, out, scenario_of
    from fdi.deploy.chaos import format_report, load_plan, report, run_plan, timeline

    plan_path = Path(args.plan)
    plan = load_plan(plan_path, scenario_of(args))
    run_dir = run_plan(plan, plan_path, Path(args.runs_dir), args.speed, optional_path(args.thresholds))
    rows = report(plan, run_dir)
    if args.output:
        Path(args.output).write_text(json.dumps(rows, indent=2) + "\n")
    if args.json:
        out(json.dumps(rows))
        return 0
    summary = json.loads((run_dir / "summary.json").read_text())
    out(format_report(rows))
    for line in timeline(summary):
        out(line)
    out(f"run {run_dir}: complete {summary.get('complete')}, isolated {summary.get('isolated')}, "
        f"links {summary.get('links', [])}")  # fmt: skip
    return 0
