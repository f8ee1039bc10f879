"""``fdi down``: stop a background deployment cleanly."""

from __future__ import annotations

import argparse

HELP = "stop a detached deployment cleanly"
DESCRIPTION = (
    "Stop a detached deployment (default: runs/latest) as Ctrl-C would; if its supervisor is gone, stop the "
    "services it left."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run", nargs="?", help="run folder or name (default: the latest)")
    p.add_argument("--runs-dir", default="runs")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.cli.options import out
    from fdi.deploy.control import down, find_run

    out(down(find_run(args.run, Path(args.runs_dir))))
    return 0
