"""``fdi report``: the standard experiments written up as markdown, each table beside its command."""

from __future__ import annotations

import argparse

HELP = "run the standard experiments and write report/index.md with their tables and figures"
DESCRIPTION = (
    "Run the delay sweep (real deployments; the simulator with --quick), the Monte-Carlo false alarms, the "
    "detector comparison, the fault-injection campaign and the delay margin, and write OUT/index.md (or --page): "
    "each number beside the command that produced it, the figures and raw results beside it."
)
EPILOG = (
    "examples: fdi report --quick   (a few minutes; the default takes about half an hour)\n"
    "          fdi report --page docs/results.md -o docs/results   (the project's docs/results.md: make results)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import SCENARIO_HELP

    p.add_argument("scenario", nargs="?", default="paper", help=SCENARIO_HELP + " (default: paper)")
    p.add_argument("--quick", action="store_true", help="smaller sizes and the simulator for the sweep")
    p.add_argument("-o", "--output", default="report", metavar="DIR", help="figures and raw results (default: report)")
    p.add_argument("--page", metavar="FILE", help="write the page here (default: OUT/index.md)")
    from fdi.cli.options import add_cluster

    add_cluster(p)


def main(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from fdi.api import report
    from fdi.cli.options import cluster_of, out

    def say(what: str) -> None:
        sys.stderr.write(f"fdi report: {what}\n")

    page = Path(args.page) if args.page else None
    size = "quick" if args.quick else "thorough"
    index = report(args.scenario, Path(args.output), size, page, say, cluster=cluster_of(args))
    out(f"wrote {index}")
    return 0
