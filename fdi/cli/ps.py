"""``fdi ps``: the services of a deployment, their state and pids."""

from __future__ import annotations

import argparse

HELP = "list the services of a deployment"
DESCRIPTION = "List the services of a deployment (default: runs/latest): kind, pid, status, restarts, log."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", help="run folder or name (default: the latest)")
    p.add_argument("--runs-dir", default="runs")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.cli.options import out
    from fdi.deploy.control import find_run, ps

    out(ps(find_run(args.run, Path(args.runs_dir))))
    return 0
