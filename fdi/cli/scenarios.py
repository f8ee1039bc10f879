"""``fdi scenarios``: the scenarios that ship with fdi, one line each."""

from __future__ import annotations

import argparse

HELP = "list the scenarios that ship with fdi (any command takes their names)"
DESCRIPTION = (
    "List the scenarios installed with the package: their name, robots and what each is for. Every command that "
    "takes a scenario file takes these names too: `fdi sim paper`, `fdi up star`, `fdi generate star 50 --from paper`."
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--paths", action="store_true", help="also print where each file is")


def main(args: argparse.Namespace) -> int:
    from fdi.base.loader import shipped_table
    from fdi.cli.options import out

    out(shipped_table(paths=args.paths))
    return 0
