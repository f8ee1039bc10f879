"""``fdi isolability``: which single faults of a scenario's fleet cannot be told apart, and how to fix the graph."""

from __future__ import annotations

import argparse

HELP = "which single faults cannot be told apart, structurally, and the fewest edges to change"
DESCRIPTION = (
    "From the scenario's adjacency matrix and coupling, derive each single fault's pattern over the residual "
    "families (reference residuals, innovations, each edge's staleness): a sensor and an actuator fault at every "
    "robot, and a link fault on every edge. Print the faults whose patterns coincide, and the fewest edges whose "
    "removal makes every one isolable (robots on a cycle reach each other, so their reference residuals fire "
    "together; no added edge can split a cycle). With -o, write that scenario. With --model, set the fleet's "
    "structural model (the Fault Diagnosis Toolbox's) beside fdi's residuals: what the model permits and fdi does "
    "not achieve. docs/detection.md and docs/cli.md say more."
)
EPILOG = (
    "example: fdi generate ring 5 -o ring5.toml; fdi isolability ring5.toml -o ring5-isolable.toml\n"
    "         fdi campaign --base ring5-isolable.toml --topologies own   (its confusion matrix, measured)\n"
    "         fdi isolability paper --model   (the structural model: every pair of the 12 faults isolable)"
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a scenario file or a shipped name")
    p.add_argument("-o", "--output", metavar="FILE", help="write the scenario with every single fault isolable here")
    p.add_argument("--json", action="store_true", help="print the analysis as one JSON object")
    p.add_argument(
        "--model", action="store_true",
        help="instead, build the fleet's structural model in the Fault Diagnosis Toolbox (each robot's kinematics, "
        "x and y sensors, actuators, and each follower's commands from its neighbours) and print its isolability "
        "matrix beside the one fdi's residuals achieve (1: the row's fault cannot be isolated from the column's), "
        "then each pair of faults the model separates and fdi does not; with --json, under the key model. Small "
        "fleets only: the analysis grows fast, and a fleet past its limit is refused with the limit named. Needs "
        "the analysis extra: pip install 'fdi-fleet[analysis]'",
    )  # fmt: skip


def main(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from fdi.api import isolability, load
    from fdi.cli.options import out
    from fdi.diagnoser.isolability import format_analysis
    from fdi.diagnoser.structural import compare, format_comparison, require

    if args.model:
        require("--model")
    scenario = load(args.scenario)
    analysis, fixed = isolability(scenario)
    model = compare(scenario) if args.model else None
    if args.json:
        extra = ({"model": model.as_dict()} if model else {}) | ({"written": args.output} if args.output else {})
        out(json.dumps(analysis.as_dict() | extra))
    else:
        out(format_comparison(model) if model else format_analysis(scenario, analysis))
    if args.output:
        Path(args.output).write_text(fixed.to_toml())
        if not args.json:
            out(f"wrote {args.output}: {fixed.name}, {len(fixed.ids)} robots, "
                f"{len(fixed.edges)} edges")  # fmt: skip
    return 0
