"""``fdi router``: the Zenoh router (a zenoh-python session in router mode; a service ``fdi up`` starts)."""

from __future__ import annotations

import argparse

HELP = "(service) the Zenoh router"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", required=True, metavar="ENDPOINT")
    p.add_argument("--fleet", required=True)
    p.add_argument("--secure", metavar="DIR", help="users.txt and acl.json: only those users, each with its rights")
    p.add_argument("--name", default="router", help="router, or router-2 meshed with it ([deploy] routers = 2)")
    p.add_argument("--mesh", metavar="ENDPOINT", help="the first router's endpoint, which this one connects to")
    p.add_argument("--fixed-id", action="store_true",
                   help="take the Zenoh id the second router's access control names this one by")  # fmt: skip


def main(args: argparse.Namespace) -> int:
    from pathlib import Path

    from fdi.deploy.router import main as router_main

    return router_main(
        args.listen, args.fleet, Path(args.secure) if args.secure else None, args.mesh, args.name, args.fixed_id
    )
