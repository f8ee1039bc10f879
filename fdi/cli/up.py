"""``fdi up``: the scenario deployed: router, one process per robot, diagnoser, recorder; the diagnosis at the end."""

from __future__ import annotations

import argparse

HELP = "deploy the scenario: router, one process per robot, diagnoser, recorder"
DESCRIPTION = (
    "Start a Zenoh router, the recorder, the diagnoser and one OS process per robot; wait until all are ready, run "
    "to the scenario's end, print the diagnosis, write runs/<name>-<timestamp>/ (recording.mcap, summary.json, "
    "logs/, plots/) and shut everything down. Ctrl-C at any time shuts down cleanly. Exit 0 on a completed run."
)
EPILOG = "examples: fdi up paper; fdi up paper --clock lockstep; fdi up -d paper --no-faults (then fdi ps, fdi down)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import add_clock, add_scenario

    add_scenario(p, recover=True)
    add_clock(p)
    p.add_argument("--thresholds", metavar="FILE", help="thresholds (default: calibrate first)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument(
        "--plain",
        action="store_true",
        help="plain progress lines instead of the live dashboard (the default off a terminal)",
    )
    p.add_argument("-d", "--detach", action="store_true", help="run in the background (see ps, logs, down)")
    p.add_argument("--no-plots", dest="plots", action="store_false", help="do not draw plots from the recording")
    p.add_argument(
        "--secure",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a Zenoh user and password per process, and a router that lets each publish only its own keys "
        "(default; --no-secure: plain TCP, any local process may publish, messages are still checked by meaning)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=8765,
        metavar="PORT",
        help="also serve the fleet live to the Foxglove app on ws://127.0.0.1:PORT (default port 8765): "
        "poses, residuals, bands, diagnosis (docs/foxglove.md)",
    )
    p.add_argument(
        "--ros2",
        action="store_true",
        help="also publish the fleet on ROS 2: /diagnostics (one status per robot), /fdi/events and each robot's "
        "/<r>/pose and /<r>/estimate (needs the ros2 extra; docs/ros2.md)",
    )
    part = p.add_mutually_exclusive_group()
    part.add_argument(
        "--only",
        metavar="SERVICES",
        help="start only these (comma-separated: router, recorder, diagnoser, foxglove, ros2, robot ids); the rest "
        "of the fleet is started by other fdi up's joined to the same router and --fleet (docs/multihost.md)",
    )
    part.add_argument("--except", dest="except_", metavar="SERVICES", help="start all but these (as --only)")
    p.add_argument(
        "--fleet",
        metavar="NAME",
        help="the fleet's name in every key expression (default: one per run); a split fleet needs the same on "
        "every fdi up",
    )
    router = p.add_mutually_exclusive_group()
    router.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="join the router at tcp/HOST:PORT (a zenohd, or another fdi up's) instead of starting one",
    )
    router.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="the router started here listens on tcp/HOST:PORT (default: a free port on 127.0.0.1; "
        "tcp/0.0.0.0:PORT for every interface); with [deploy] routers = 2, one endpoint per router, "
        "tcp/A:P,tcp/B:Q, the same on every part: each part starts the router its --only names",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh JSON5 config every session starts from (TLS, timeouts); fdi sets the mode, endpoints, "
        "scouting and credentials over it",
    )
    p.add_argument(
        "--secrets",
        metavar="DIR",
        help="secure mode of a split fleet: the users and passwords, one folder for every fdi up of the fleet "
        "(the first makes it; copy it to the other hosts)",
    )
    p.add_argument(
        "--robots-per-process",
        type=_robots_per_process,
        metavar="K",
        help="run up to K robots in one process, a robot host (default: [deploy] robots_per_process, 1); each "
        "robot keeps its keys, faults and events. For fleets of hundreds (docs/scale.md). 'auto': the K this "
        "machine runs best, from measured costs (printed). A plan whose memory cannot fit is refused before it "
        "starts, one that will not keep real time is warned of",
    )
    p.add_argument(
        "--diagnoser-shards",
        type=int,
        metavar="N",
        help="split the fleet over N diagnosers along its graph, each judging its part and telling the others its "
        "verdicts; the first merges the fleet's diagnosis (default: [deploy] diagnoser_shards, 1; docs/scale.md)",
    )
    p.add_argument("--runs-dir", default="runs", help="where run folders go (default: runs)")
    p.add_argument("--run-dir", help=argparse.SUPPRESS)


def _robots_per_process(text: str) -> int | str:
    """``--robots-per-process``: a whole number, or ``auto``."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1 or 'auto', got {text!r}") from None


def _services(text: str | None) -> tuple[str, ...] | None:
    """``--only``/``--except``: comma-separated service names (None when the option was not given)."""
    return None if text is None else tuple(n.strip() for n in text.split(",") if n.strip())


def main(args: argparse.Namespace) -> int:
    import json
    import logging
    from pathlib import Path

    from fdi.base.loader import scenario_path
    from fdi.cli.options import optional_path, out, pace_of, scenario_of
    from fdi.deploy.plan import UpOptions, check_options, plan_warnings
    from fdi.deploy.sizing import AUTO, Machine, auto_k, estimate

    sizing_log = logging.getLogger("fdi.up")

    scenario = scenario_of(args)
    clock, speed = pace_of(args, scenario)
    machine = Machine.here()
    k = args.robots_per_process
    if k == AUTO or (k is None and scenario.deploy.robots_per_process == AUTO):
        k = 1 if scenario.ros2_robots() else auto_k(len(scenario.ids), machine, speed if clock == "realtime" else 1)
        sizing_log.warning(
            "--robots-per-process auto: %d for %d robots on this machine (%s): %s",
            k,
            len(scenario.ids),
            machine.describe(),
            estimate(len(scenario.ids), k, speed).describe(),
        )
        scenario = scenario.with_robots_per_process(k)
    options = UpOptions(
        scenario_path=scenario_path(args.scenario),
        seed=args.seed,
        fault_on=args.fault_on,
        no_faults=args.no_faults,
        clock=clock,
        speed=speed,
        thresholds=optional_path(args.thresholds),
        runs_dir=Path(args.runs_dir),
        run_dir=optional_path(args.run_dir),
        progress=not args.json,
        plots=args.plots,
        secure=args.secure,
        foxglove=args.foxglove,
        ros2=args.ros2,
        plain=args.plain,
        only=_services(args.only),
        except_=_services(args.except_) or (),
        fleet=args.fleet,
        connect=args.connect,
        listen=args.listen,
        zenoh_config=optional_path(args.zenoh_config),
        secrets=optional_path(args.secrets),
        robots_per_process=k if isinstance(k, int) else None,
        recover=args.recover,
        diagnoser_shards=args.diagnoser_shards,
    )
    check_options(scenario, options, detach=args.detach, machine=machine)
    for warning in plan_warnings(scenario, options, machine):
        sizing_log.warning("%s", warning)
    if args.detach:
        from fdi.deploy.detach import up_detached

        run_dir, pid = up_detached(scenario, options)
        out(f"started {scenario.name} in the background (supervisor pid {pid})")
        out(f"run folder: {run_dir}")
        out("see it with `fdi ps`, `fdi logs [SERVICE]`; stop it with `fdi down`")
        return 0
    from fdi.deploy.supervisor import up
    from fdi.diagnoser.summary import format_summary

    code, dep = up(scenario, options)
    summary = dep.final_summary()
    recorded = (dep.run_dir / "recording.mcap").exists()  # not in a part of a split fleet without the recorder
    if summary is not None:
        if args.plots and recorded:
            from fdi.plots import plot_run

            plot_run(dep.run_dir)
        if args.json:
            out(json.dumps(summary))
        else:
            out(format_summary(summary, scenario))
            out(f"run folder: {dep.run_dir} ({'recording.mcap, ' if recorded else ''}summary.json, logs/)")
    return code
