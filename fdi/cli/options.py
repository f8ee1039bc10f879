"""What several commands share: the scenario argument and its overrides, the clock, the service options.

The scenario argument is a file or a shipped scenario's name (``fdi scenarios``).
:func:`scenario_of` builds the scenario a command's arguments ask for; an error
from an override is prefixed with the flag that set it (``--fault-on: ...``), since
the model's messages speak of scenario keys.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from fdi.base.scenario import CLOCKS, DECISIONS, DETECTORS
from fdi.errors import FdiError

if TYPE_CHECKING:
    from fdi.base.scenario import Scenario
    from fdi.diagnoser.thresholds import Thresholds
    from fdi.experiments.cluster import ClusterSpec
    from fdi.protocol.messages import Clock

__all__ = [
    "add_clock",
    "add_cluster",
    "add_detector",
    "add_faults",
    "add_resume",
    "add_scenario",
    "add_service",
    "cluster_of",
    "flag",
    "out",
    "scenario_of",
    "thresholds_of",
]

log = logging.getLogger("fdi")

SCENARIO_HELP = "a scenario file, or the name of a shipped one (`fdi scenarios` lists them)"


def out(text: str = "") -> None:
    """Print a result on stdout (progress and logs go to stderr)."""
    sys.stdout.write(text + "\n")


@contextlib.contextmanager
def flag(name: str | None) -> Iterator[None]:
    """Errors raised inside name the flag that set the value: ``--fault-on: faults.robot: ...``."""
    try:
        yield
    except FdiError as e:
        if name is None:
            raise
        raise e.prefixed(name) from None


def add_scenario(p: argparse.ArgumentParser, seed: bool = True, faults: bool = True, recover: bool = False) -> None:
    """The scenario argument, ``--seed``, the fault overrides and (``recover``: ``fdi sim``, ``fdi up`` and its
    services) ``--recover``."""
    p.add_argument("scenario", help=SCENARIO_HELP)
    if seed:
        p.add_argument("--seed", type=int, help="override the scenario's seed")
    if faults:
        add_faults(p)
    if recover:
        p.add_argument("--recover", action="store_true",
                       help="the fleet acts on its diagnosis ([recovery] enabled): docs/recovery.md")  # fmt: skip


def add_faults(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--fault-on", metavar="ROBOT", help="move the scenario's faults to ROBOT")
    g.add_argument("--no-faults", action="store_true", help="remove every fault")


def add_detector(p: argparse.ArgumentParser, detector: bool = True) -> None:
    if detector:
        p.add_argument("--detector", choices=DETECTORS, help="override [diagnoser] detector")
    p.add_argument("--decision", choices=DECISIONS, help="override [diagnoser] decision (local or table)")


def add_cluster(p: argparse.ArgumentParser) -> None:
    """``--workers N`` or ``--scheduler ADDRESS``: an experiment's shards on dask (docs/cluster.md)."""
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="run the shards on a local dask cluster of N worker processes (same numbers, to the bit)",
    )
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="run the shards on an existing dask cluster, e.g. tcp://HOST:8786 (dask scheduler, "
                       "dask worker)")  # fmt: skip


def cluster_of(args: argparse.Namespace, resume: bool = False) -> ClusterSpec | None:
    """The cluster ``--workers`` or ``--scheduler`` ask for; None: in this process.

    ``resume`` (``--resume`` of an experiment that keeps its shards) needs one of them.
    """
    from fdi.errors import UserError
    from fdi.experiments.cluster import ClusterSpec

    if args.workers is None and args.scheduler is None:
        if resume:
            raise UserError("--resume: goes on from a cluster run's shards; add --workers N or --scheduler ADDRESS")
        return None
    return ClusterSpec(args.workers, args.scheduler, resume)


def add_resume(p: argparse.ArgumentParser, where: str) -> None:
    """``--resume``: a cluster run goes on from the shards an interrupted one finished (kept in ``where``)."""
    p.add_argument("--resume", action="store_true",
                   help=f"on a cluster, go on from the shards an interrupted run finished (kept in {where} until "
                   "the run ends)")  # fmt: skip


def add_clock(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", choices=CLOCKS, help="override [deploy] clock")
    p.add_argument("--speed", type=float, help="realtime speed factor (override [deploy] speed)")


def add_service(p: argparse.ArgumentParser) -> None:
    """A service ``fdi up`` starts: its scenario (with the run's overrides), router and fleet."""
    add_scenario(p, recover=True)
    p.add_argument("--router", required=True, metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    p.add_argument("--fleet", required=True, help="fleet name of the key expressions")
    p.add_argument("--robots-per-process", type=int, metavar="K", help="the run's robot hosts (override [deploy])")
    p.add_argument("--diagnoser-shards", type=int, metavar="N", help="the run's diagnoser shards (override [deploy])")


def scenario_of(args: argparse.Namespace, source: str | None = None) -> Scenario:
    """The scenario the arguments ask for: the file or shipped name (``source``, else the ``scenario`` argument),
    with ``--seed``, faults, detector and decision."""
    from fdi.base.loader import load

    s = load(source or args.scenario)
    if getattr(args, "seed", None) is not None:
        s = s.with_seed(args.seed)
    if getattr(args, "no_faults", False):
        s = s.without_faults()
    elif getattr(args, "fault_on", None):
        with flag("--fault-on"):
            s = s.with_faults_on(args.fault_on)
    if getattr(args, "recover", False):
        s = replace(s, recovery=True)
    if isinstance(k := getattr(args, "robots_per_process", None), int) and k:  # fdi up and its services: the hosts
        with flag("--robots-per-process"):
            s = s.with_robots_per_process(args.robots_per_process)
    if isinstance(n := getattr(args, "diagnoser_shards", None), int):  # fdi up and its services
        with flag("--diagnoser-shards"):
            s = s.with_diagnoser_shards(n)
    if getattr(args, "detector", None):
        with flag("--detector"):
            s = s.with_detector(args.detector)
    if getattr(args, "decision", None):
        with flag("--decision"):
            s = s.with_decision(args.decision)
    if not hasattr(args, "router"):  # a command a user ran, not a service fdi up started (it said so already)
        for f in s.faults_after_end():
            log.warning("%s: the %s fault on %s starts at t = %g s, at or after the run's end (duration = %g s): "
                        "it never acts", s.source, f.kind, f.edge, f.start, s.duration)  # fmt: skip
    return s


def pace_of(args: argparse.Namespace, scenario: Scenario) -> tuple[Clock, float]:
    """``--clock`` and ``--speed`` (or ``[deploy]``'s), checked for the scenario."""
    with flag("--clock/--speed" if args.clock or args.speed is not None else None):
        return scenario.pace(args.clock, args.speed)


def thresholds_of(scenario: Scenario, path: str | None) -> Thresholds:
    """``--thresholds FILE``, or thresholds calibrated now (and said so: `fdi calibrate` saves them)."""
    from fdi.diagnoser import thresholds as th
    from fdi.diagnoser.calibration import calibrate_scenario

    if path:
        return th.load(path, scenario.ids)
    announce_calibration(scenario)
    return calibrate_scenario(scenario)


def announce_calibration(scenario: Scenario) -> None:
    from fdi.diagnoser.calibration import calibration_seeds

    seeds = calibration_seeds(scenario)
    log.warning(
        "no --thresholds given: calibrating on %d fault-free runs of %s (seeds %d-%d); "
        "`fdi calibrate` saves them for reuse",
        len(seeds),
        scenario.name,
        seeds[0],
        seeds[-1],
    )


def optional_path(text: str | None) -> Path | None:
    return Path(text) if text else None
