"""``fdi isolability``: which single faults of a scenario's fleet cannot be told apart, and how to fix the graph."""

from __future__ import annotations

import argparse

HELP = "which single faults cannot be told apart, structurally, and the fewest edges to change"
DESCRIPTION = (
    "From the scenario's adjacency matrix and coupling, derive each single fault's pattern over the residual "
    "families (reference residuals, innovations, each edge's staleness): a sensor and an actuator fault at every "
    "robot, and a link fault on every edge. Print the faults whose patterns coincide, and the fewest edges whose "
    "removal makes every one isolable (robots on a cycle reach each other, so their reference residuals fire "
    "together; no added edge can split a cycle). With -o, write that scenario. docs/detection.md says more."
)
EPILOG = (
    "example: fdi generate ring 5 -o ring5.toml; fdi isolability ring5.toml -o ring5-isolable.toml\n"
    "         fdi campaign --base ring5-isolable.toml --topologies own   (its confusion matrix, measured)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a scenario file or a shipped name")
    p.add_argument("-o", "--output", metavar="FILE", help="write the scenario with every single fault isolable here")
    p.add_argument("--json", action="store_true", help="print the analysis as one JSON object")


def main(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from fdi.api import isolability, load
    from fdi.cli.options import out
    from fdi.diagnoser.isolability import format_analysis

    scenario = load(args.scenario)
    analysis, fixed = isolability(scenario)
    if args.json:
        out(json.dumps(analysis.as_dict() | ({"written": args.output} if args.output else {})))
    else:
        out(format_analysis(scenario, analysis))
    if args.output:
        Path(args.output).write_text(fixed.to_toml())
        if not args.json:
            out(f"wrote {args.output}: {fixed.name}, {len(fixed.ids)} robots, "
                f"{len(fixed.edges)} edges")  # fmt: skip
    return 0
