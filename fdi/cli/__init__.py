"""The ``fdi`` command line: one module per command, each with ``add_arguments`` and ``main`` (as ros2cli).

A command parses its arguments and hands them to the package that does the work
(``fdi.api``, ``fdi.deploy``, ``fdi.experiments``, ...), then prints what that
returns; the checks and the texts live with the work, so a library caller gets the
same ones. Every command module imports the heavy packages inside ``main``, so
``fdi --help`` and the light services (router, recorder) start without them.

Errors: an :class:`~fdi.errors.FdiError` ends the command with its message after
``fdi: error:`` and its class's exit code (no traceback).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from types import ModuleType

from fdi.errors import EXIT_BROKEN_PIPE, EXIT_INTERRUPTED, FdiError

__all__ = ["COMMANDS", "build_parser", "main"]

#: The commands, in ``fdi --help`` order: user commands, then the services ``fdi up`` starts.
COMMANDS = (
    "scenarios", "sim", "calibrate", "generate", "plot", "up", "ps", "logs", "inject", "down", "chaos",
    "diagnose", "export", "recover", "sweep", "mc", "compare", "campaign", "isolability", "margin", "report", "bench",
    "agent", "host", "diagnoser", "recorder", "foxglove", "ros2", "router",
)  # fmt: skip

EPILOG = """\
examples:
  fdi scenarios                                # the scenarios that ship with fdi
  fdi sim paper                                # the paper's run in one process, diagnosis printed
  fdi sim paper --fault-on s1                  # same fault, moved to the first slave
  fdi sim scenarios/paper.toml --json          # a scenario file; one JSON object (docs/cli.md)
  fdi calibrate paper -o paper.thresholds.json
  fdi generate star 50 -o star50.toml          # a 50-robot star from the paper's settings
  fdi plot paper -o plots/                     # the paper's figures as PNGs
  fdi up paper                                 # distributed: router, 3 robot processes, diagnoser, recorder
  fdi up paper --ros2                          # also on ROS 2: /diagnostics, poses (docs/ros2.md)
  fdi up paper --clock lockstep                # deterministic, equal to `fdi sim`
  fdi up -d paper --no-faults                  # in the background; then:
  fdi ps; fdi inject s1 --kind offset --magnitude 0.5; fdi logs diagnoser; fdi down
  fdi chaos paper --plan examples/chaos.toml   # kill a router, a diagnoser, cut a link, on a timed plan
  fdi diagnose runs/latest/recording.mcap --detector paper
  fdi sweep paper --delays 0,50,100,200 --seeds 3   # real deployments per delay
  fdi mc paper --no-faults --runs 1200         # false alarms over 25 robot-hours, in seconds
  fdi compare paper --quick                    # the five detectors on the same runs
  fdi campaign --quick                         # fault kinds x robots x topologies: confusion matrices
  fdi isolability ring5.toml -o fixed.toml     # faults a graph cannot tell apart, and the fewest edges to drop
  fdi margin --deploy-at 200                   # tracking error against delay, with the theory
  fdi report --quick                           # all of the above, written to report/index.md
  fdi bench --quick                            # speed, cost and scale against same-run baselines
"""


def _command(name: str) -> ModuleType:
    return importlib.import_module(f"fdi.cli.{name}")


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command (each module adds its own arguments)."""
    p = argparse.ArgumentParser(
        prog="fdi",
        description="Fault detection and isolation for a master-slave fleet of unicycle robots: "
        "in one process (sim) or as one OS process per robot over Zenoh (up).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        mod = _command(name)
        sp = sub.add_parser(
            name,
            help=mod.HELP,
            description=getattr(mod, "DESCRIPTION", mod.HELP),
            epilog=getattr(mod, "EPILOG", None),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(sp)
        sp.set_defaults(func=mod.main)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``fdi``: parse, run the command, map its errors to their exit codes."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args))
    except FdiError as e:
        sys.stderr.write(f"fdi: error: {e}\n")
        return e.exit_code
    except KeyboardInterrupt:
        sys.stderr.write("fdi: interrupted\n")
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (`fdi calibrate ... | head`): stop quietly, as a Unix tool does.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
