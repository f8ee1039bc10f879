"""``fdi logs``: a deployment's logs, one service's or all, followed with ``-f``."""

from __future__ import annotations

import argparse

HELP = "print a deployment's logs"
DESCRIPTION = (
    "Print one service's log, or every log prefixed by its service name; -f follows them (as tail -f) until the "
    "run stops or Ctrl-C."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("service", nargs="?", help="router, recorder, diagnoser, a robot id or deploy")
    p.add_argument("--run", help="run folder or name (default: the latest)")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("-n", "--tail", type=int, help="only the last N lines (with -f: 10 unless given)")
    p.add_argument("-f", "--follow", action="store_true", help="keep printing new lines until the run stops")


def main(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from fdi.cli.options import out
    from fdi.deploy.control import find_run, follow, logs

    run_dir = find_run(args.run, Path(args.runs_dir))
    if not args.follow:
        out(logs(run_dir, args.service, args.tail))
        return 0
    try:
        for line in follow(run_dir, args.service, 10 if args.tail is None else args.tail):
            out(line)
            sys.stdout.flush()
    except KeyboardInterrupt:
        pass  # Ctrl-C ends following, as with tail -f; the run goes on
    return 0
