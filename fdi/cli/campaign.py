"""``fdi campaign``: every fault kind on every robot of several fleets; signature tables and confusion matrices."""

from __future__ import annotations

import argparse

HELP = "fault-injection campaign: measured signature tables and confusion matrices"
DESCRIPTION = (
    "Inject every fault kind (offset, drift, stuck, noise burst, actuator loss and bias, crash) into every robot "
    "of a chain of 3, a star of 4, a ring of 5 and a tree of 4 (generated from the base scenario), under sensed "
    "and communicated coupling; simulate and diagnose each. Prints the confusion matrix of each topology and "
    "coupling and where the measured signature table differs from the structural one; writes OUT/campaign.json."
)
EPILOG = (
    "example: fdi campaign --quick   (chain and star, one seed: a few minutes)\n"
    "         fdi campaign --base ring5-isolable.toml --topologies own   (a scenario's own fleet)\n"
    "         fdi campaign --quick --recover   (and with the recovery on: what it contains, per kind)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--base", default="paper", help="the scenario the fleets are generated from (default: paper)")
    p.add_argument(
        "--topologies",
        metavar="T,T",
        help="a subset of chain,star,ring,tree; own: the base scenario's own fleet and graph",
    )
    p.add_argument("--couplings", metavar="C,C", help="a subset of sensed,communicated (default both)")
    p.add_argument("--kinds", metavar="K,K", help="a subset of the fault kinds")
    p.add_argument("--seeds", type=int, default=2, help="seeds per fault (default 2)")
    p.add_argument("--quick", action="store_true", help="chain and star only, one seed")
    p.add_argument(
        "--recover",
        action="store_true",
        help="each run also with the recovery on: containment per kind, off against on (docs/recovery.md)",
    )
    p.add_argument("-o", "--output", metavar="DIR", help="default: RUNS_DIR/campaign")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    from fdi.cli.options import add_cluster, add_resume

    add_cluster(p)
    add_resume(p, "OUT/shards")


def main(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path
    from typing import Any

    from fdi.api import campaign, load
    from fdi.cli.options import cluster_of, out
    from fdi.experiments.campaign import format_campaign
    from fdi.experiments.progress import Progress

    options: dict[str, Any] = {"seeds": tuple(range(1, (1 if args.quick else args.seeds) + 1)), "recover": args.recover}
    if args.topologies or args.quick:
        options["topologies"] = tuple(args.topologies.split(",")) if args.topologies else ("chain", "star")
    if args.couplings:
        options["couplings"] = tuple(args.couplings.split(","))
    if args.kinds:
        options["kinds"] = tuple(args.kinds.split(","))
    folder = Path(args.output) if args.output else Path(args.runs_dir) / "campaign"
    with Progress(1, "cases") as bar:
        result = campaign(load(args.base), folder, bar, cluster=cluster_of(args, args.resume), **options)
    if args.json:
        out(json.dumps(result.to_dict()))
    else:
        out(format_campaign(result.to_dict()))
        out(f"results: {result.files[0]}")
    return 0
