"""``fdi router``: the Zenoh router (a zenoh-python session in router mode; a service ``fdi up`` starts)."""

from __future__ import annotations

import argparse

HELP = "(service) the Zenoh router"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", required=True, metavar="ENDPOINT")
    p.add_argument("--fleet", required=True)
    p.add_argument("--secure", metavar="DIR", help="users.txt and acl.json: only those users, each with its rights")


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.deploy.router import main as router_main

    return router_main(args.listen, args.fleet, Path(args.secure) if args.secure else None)
