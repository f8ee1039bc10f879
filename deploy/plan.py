"""Planning a deployment: which processes a run has, in which order, with which command lines.

Pure: it reads the scenario and the options and returns :class:`Service` values;
nothing is started here (``fdi.deploy.supervisor`` does that).

A fleet may be split over several ``fdi up``s, on one machine or several, joined
to one router (``--only``, ``--except``, ``--connect``): :func:`started_here` says
which services this one starts and refuses the splits that cannot work, before
anything starts.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from fdi.base.scenario import HOST_PREFIX, Scenario
from fdi.deploy.sizing import Estimate, Machine, estimate, refuse_if_too_big, warnings
from fdi.errors import UserError
from fdi.protocol.diagnosers import diagnoser_services
from fdi.protocol.messages import Clock
from fdi.protocol.security import VIEWERS

__all__ = [
    "HOST_PREFIX",
    "KINDS",
    "SERVICES",
    "Service",
    "UpOptions",
    "check_options",
    "fleet_name",
    "hosts",
    "plan",
    "plan_estimate",
    "plan_warnings",
    "robots_per_process",
    "router_names",
    "service_names",
    "started_here",
]

#: Service kinds, in start order (the router first, the robots or their hosts last).
KINDS = ("router", "recorder", "diagnoser", "foxglove", "ros2", "robot", "host")
#: The services of a fleet besides its robots, as ``--only`` and ``--except`` name them.
SERVICES = ("router", "recorder", "diagnoser", *VIEWERS)


@dataclass(frozen=True, slots=True)
class UpOptions:
    """What ``fdi up`` was asked for, passed on to every service."""

    scenario_path: Path
    seed: int | None = None
    fault_on: str | None = None
    no_faults: bool = False
    clock: Clock = "realtime"
    speed: float = 1.0
    thresholds: Path | None = None
    runs_dir: Path = Path("runs")
    run_dir: Path | None = None
    progress: bool = True
    plots: bool = True
    secure: bool = True
    #: The Foxglove bridge's WebSocket port (on 127.0.0.1); None: no bridge.
    foxglove: int | None = None
    #: ``--ros2``: the ROS 2 bridge (``fdi ros2``).
    ros2: bool = False
    #: Plain progress lines even on a terminal (no live dashboard).
    plain: bool = False
    #: The services ``--only`` names (None: every one) and those ``--except`` leaves out.
    only: tuple[str, ...] | None = None
    except_: tuple[str, ...] = ()
    #: ``--fleet``: the key expressions' fleet name, the same on every part of a split fleet (None: one per run).
    fleet: str | None = None
    #: ``--connect``: the router to join instead of starting one.
    connect: str | None = None
    #: ``--listen``: the endpoint of the router started here (None: a free port on 127.0.0.1).
    listen: str | None = None
    #: ``--zenoh-config``: a Zenoh JSON5 file that every session of the run starts from.
    zenoh_config: Path | None = None
    #: ``--secrets``: a secure fleet's users and passwords, one folder shared by its parts (None: the run's own).
    secrets: Path | None = None
    #: ``--robots-per-process``: robots per OS process (None: the scenario's ``[deploy] robots_per_process``).
    robots_per_process: int | None = None
    #: ``--recover``: the fleet acts on its diagnosis (``[recovery] enabled`` as well).
    recover: bool = False
    #: ``--diagnoser-shards``: the fleet over that many diagnosers (None: the scenario's ``[deploy]``'s).
    diagnoser_shards: int | None = None

    def scenario_args(self) -> list[str]:
        """The scenario and its overrides, as every service's command line repeats them."""
        args = [str(self.scenario_path.resolve())]
        if self.seed is not None:
            args += ["--seed", str(self.seed)]
        if self.no_faults:
            args.append("--no-faults")
        elif self.fault_on:
            args += ["--fault-on", self.fault_on]
        if self.recover:
            args.append("--recover")
        if self.diagnoser_shards is not None:
            args += ["--diagnoser-shards", str(self.diagnoser_shards)]
        return args

    def background_args(self, run_dir: Path) -> list[str]:
        """The ``fdi up`` arguments a background supervisor (``fdi up -d``) runs these options with, in ``run_dir``."""
        args = ["up", *self.scenario_args(), "--clock", self.clock, "--speed", f"{self.speed:g}"]
        args += ["--run-dir", str(run_dir), "--runs-dir", str(self.runs_dir)]
        if self.thresholds is not None:
            args += ["--thresholds", str(self.thresholds)]
        if not self.plots:
            args.append("--no-plots")
        args.append("--secure" if self.secure else "--no-secure")
        if self.foxglove is not None:
            args += ["--foxglove", str(self.foxglove)]
        if self.ros2:
            args.append("--ros2")
        if self.zenoh_config is not None:
            args += ["--zenoh-config", str(self.zenoh_config.resolve())]
        if self.robots_per_process is not None:
            args += ["--robots-per-process", str(self.robots_per_process)]
        return args


@dataclass(frozen=True, slots=True)
class Service:
    """One process of the deployment, as planned (``fdi.deploy.services`` starts, watches and restarts it)."""

    name: str
    kind: str  # one of KINDS
    argv: list[str]
    restart: str = "no"
    max_restarts: int = 0
    #: The robots a host runs (kind ``host``); a robot's own service runs itself.
    robots: tuple[str, ...] = ()


def robots_per_process(scenario: Scenario, options: UpOptions) -> int:
    """How many robots share one process: ``--robots-per-process``, else the scenario's (``"auto"`` unresolved:
    1; ``fdi up`` resolves it into ``options`` first, ``fdi.deploy.sizing``)."""
    k = options.robots_per_process or scenario.deploy.robots_per_process
    return k if isinstance(k, int) else 1


def hosts(scenario: Scenario, k: int) -> list[tuple[str, tuple[str, ...]]]:
    """The robot hosts of a fleet at ``k`` robots per process: ``(name, robots)`` (:meth:`Scenario.hosts`)."""
    return list(scenario.hosts(k).items())


def diagnosers_of(scenario: Scenario) -> tuple[str, ...]:
    """The diagnoser services: each shard's (``[deploy] diagnoser_shards``, one shard by default), its first and its
    standbys (``[deploy] diagnosers``; ``fdi.protocol.diagnosers``)."""
    return diagnoser_services(scenario.deploy.diagnoser_shards, scenario.deploy.diagnosers)


def router_names(n: int) -> tuple[str, ...]:
    """The routers of a deployment that runs ``n`` (1 or 2): ``router``, then ``router-2``."""
    return ("router", *(f"router-{i}" for i in range(2, n + 1)))


def service_names(scenario: Scenario) -> tuple[str, ...]:
    """Every name ``--only`` and ``--except`` take: the services (each diagnoser and router), then the robots."""
    extra = (*router_names(scenario.deploy.routers)[1:], *diagnosers_of(scenario)[1:])
    return (*SERVICES, *extra, *scenario.ids)


#: What a ``--fleet`` name may hold: it is one level of every key expression.
_FLEET_NAME = re.compile(r"[A-Za-z0-9_-]+")


def _named(flag: str, given: tuple[str, ...], names: tuple[str, ...]) -> set[str]:
    for name in given:
        if name not in names:
            raise UserError(f"{flag}: unknown service {name!r}; the services are {', '.join(names)}")
    return set(given)


def started_here(scenario: Scenario, options: UpOptions) -> frozenset[str]:
    """The services this ``fdi up`` starts: the whole fleet, or the part ``--only`` or ``--except`` say.

    The router is started here exactly when ``--connect`` is not given (naming it must
    agree); with ``[deploy] routers = 2`` and ``--listen A,B`` (one endpoint per router,
    each on the host that runs it) a part starts the routers its ``--only`` names, or
    both. The Foxglove bridge runs only with ``--foxglove``. A part that leaves out any
    other service is a split fleet: every part needs the same ``--fleet`` and, in
    secure mode, the same ``--secrets`` folder (the passwords the router knows).

    Raises
    ------
    UserError
        An unknown name (listing the valid ones), nothing to start, or a combination
        that cannot work, with the option to fix.
    """
    grouped = _hosts_of(scenario, options)
    names = service_names(scenario)
    only = None if options.only is None else _named("--only", options.only, names)
    left_out = _named("--except", options.except_, names)
    here = set(names) - left_out if only is None else only
    if options.foxglove is None:
        if only is not None and "foxglove" in only:
            raise UserError("--only foxglove: the Foxglove bridge runs only with --foxglove PORT")
        here.discard("foxglove")
    if not options.ros2:
        if only is not None and "ros2" in only:
            raise UserError("--only ros2: the ROS 2 bridge runs only with --ros2")
        here.discard("ros2")
    routers = set(router_names(scenario.deploy.routers))
    if options.connect is not None:
        if only is not None and routers & only:
            raise UserError("--only router: with --connect this fdi up joins that router and starts none")
        if options.listen is not None:
            raise UserError("--listen: the router listens only where one is started, not with --connect")
        here -= routers
    elif routers & left_out:
        raise UserError("--except router: a fleet part without a router of its own needs --connect tcp/HOST:PORT")
    else:
        here |= _routers_here(router_names(scenario.deploy.routers), only, listen_endpoints(options))
    if not here:
        raise UserError("--only/--except: nothing left to start")
    split = bool(set(names) - {*routers, *VIEWERS} - here)
    if options.fleet is not None and not _FLEET_NAME.fullmatch(options.fleet):
        raise UserError(f"--fleet: expected letters, digits, '-' and '_', got {options.fleet!r}")
    if split and options.fleet is None:
        raise UserError(
            "--only/--except: a fleet split over several fdi up's needs --fleet NAME, the same on each of them"
        )
    if options.secrets is not None and not options.secure:
        raise UserError("--secrets: only in secure mode (it holds the fleet's passwords); drop --no-secure")
    if options.secure and (split or options.connect is not None) and options.secrets is None:
        raise UserError(
            "secure mode: the parts of a split fleet (or a fleet on a router it joins) must share one "
            "--secrets DIR (the first fdi up makes it; copy it to the other hosts), or all run with --no-secure"
        )
    if grouped:  # every robot (a split fleet of hosts is refused): the hosts run them
        here = (here - set(scenario.ids)) | {name for name, _ in grouped}
    return frozenset(here)


def listen_endpoints(options: UpOptions) -> list[str]:
    """``--listen``'s endpoints, one per router (none without it)."""
    return options.listen.split(",") if options.listen is not None else []


def _routers_here(routers: tuple[str, ...], only: set[str] | None, listen: list[str]) -> set[str]:
    """The routers a part that joins none starts: those ``--only`` names, if it names any, else every one."""
    named = set(routers) & only if only is not None else set()
    if len(routers) > 1 and len(listen) != len(routers) and (listen or named):
        raise UserError(
            "--listen: [deploy] routers = 2 listen on two endpoints, each on the host that runs it: "
            f"--listen tcp/A:P,tcp/B:Q (router, then router-2), the same on every part; got {len(listen)}"
        )
    if len(listen) > len(routers):
        raise UserError(f"--listen: {len(listen)} endpoints for {len(routers)} router; give one")
    from fdi.protocol.transport import local_endpoint

    started = named or set(routers)
    for name, at in zip(routers, listen, strict=False):
        if name not in started and local_endpoint(at) != at:  # every interface: reached on this host only
            raise UserError(f"--listen: {at} is {name}'s, which another host runs: give its address there")
    return started


def _hosts_of(scenario: Scenario, options: UpOptions) -> list[tuple[str, tuple[str, ...]]]:
    """The fleet's robot hosts as ``options`` ask (:func:`hosts`); refuses what cannot run with them."""
    if options.robots_per_process is not None and options.robots_per_process < 1:
        raise UserError(f"--robots-per-process: expected a whole number >= 1, got {options.robots_per_process}")
    k = robots_per_process(scenario, options)
    if k > 1:
        if options.only is not None or options.except_:
            raise UserError(
                f"{'--only' if options.only is not None else '--except'}: not with robot hosts yet "
                f"(robots_per_process = {k}); split a fleet of one process per robot"
            )
        taken = [name for name, _ in hosts(scenario, k) if name in scenario.ids]
        if taken:
            raise UserError(f"--robots-per-process: robot {taken[0]!r} has a host's name; rename the robot")
    return hosts(scenario, k)


def check_options(scenario: Scenario, options: UpOptions, detach: bool = False, machine: Machine | None = None) -> None:
    """Every refusal ``fdi up`` makes before it starts anything; each error names its option.

    The router and fleet options (:func:`started_here`), the endpoints, Zenoh's own
    check of ``--zenoh-config`` and fdi's settings over it, the Foxglove port, the
    thresholds file, the options a background run (``-d``) cannot take, and, given the
    ``machine``, a plan whose memory cannot fit there (``fdi.deploy.sizing``; its CPU is
    warned of, with the plan's other warnings, by :func:`plan_warnings`).
    """
    from fdi.diagnoser.thresholds import load as load_thresholds
    from fdi.protocol.transport import client_config, endpoint_address, router_config

    for flag, endpoints in (("--connect", options.connect), ("--listen", options.listen)):
        for endpoint in endpoints.split(",") if endpoints is not None else ():  # --connect may list two routers
            try:
                endpoint_address(endpoint)
            except ValueError as e:
                raise UserError(f"{flag}: {e}") from None
    started_here(scenario, options)
    skewed = [f.robot for f in scenario.faults if f.is_clock]
    if skewed and robots_per_process(scenario, options) > 1:
        raise UserError(f"--robots-per-process: clock_skew on {skewed[0]}, whose host's robots would share one clock")
    if options.zenoh_config is not None:  # Zenoh's own check of the file, then of fdi's settings over it
        endpoint = options.connect or options.listen or "tcp/127.0.0.1:7447"
        router_config(endpoint.split(",")[0], base=options.zenoh_config)
        client_config(endpoint, "user", "password", base=options.zenoh_config)
    split = {"--only": options.only, "--except": options.except_ or None, "--fleet": options.fleet,
             "--connect": options.connect, "--listen": options.listen, "--secrets": options.secrets}  # fmt: skip
    given = [flag for flag, value in split.items() if value is not None]
    if detach and given:
        raise UserError(
            f"{given[0]}: not with -d yet (a part of a split fleet waits in front for the others); run it in front"
        )
    if options.foxglove is not None and not 0 < options.foxglove < 65536:
        raise UserError(f"--foxglove: expected a TCP port 1-65535, got {options.foxglove}")
    if scenario.ros2_robots() and (options.clock != "realtime" or options.speed != 1.0):  # installed or not
        raise UserError(
            f"--clock {options.clock} --speed {options.speed:g}: robot {scenario.ros2_robots()[0]} is a ROS 2 robot "
            '(plant = "ros2"), which runs on the wall clock at speed 1 (--clock realtime --speed 1)'
        )
    if options.ros2 or scenario.ros2_robots():
        from fdi.plants.ros2.extra import require

        require("--ros2" if options.ros2 else f'robot {scenario.ros2_robots()[0]} (plant = "ros2")')
    if options.thresholds is not None:
        load_thresholds(options.thresholds, robots=scenario.ids)  # a bad file is named here, not in a log
    if machine is not None:
        refuse_if_too_big(plan_estimate(scenario, options), machine, options.speed)


def plan_estimate(scenario: Scenario, options: UpOptions) -> Estimate:
    """What the services this ``fdi up`` starts cost (``fdi.deploy.sizing``), at the run's speed."""
    here = started_here(scenario, options)
    k = robots_per_process(scenario, options)
    robots = len(scenario.ids) if k > 1 else sum(1 for r in scenario.ids if r in here)
    speed = options.speed if options.clock == "realtime" else 1.0
    diagnosers = sum(1 for d in diagnosers_of(scenario) if d in here)
    return estimate(max(robots, 1), k, speed, diagnosers, scenario.deploy.routers)


def plan_warnings(scenario: Scenario, options: UpOptions, machine: Machine) -> list[str]:
    """What ``fdi up`` tells before it starts a plan that will not keep real time on ``machine``."""
    if options.clock != "realtime":
        return []
    return warnings(plan_estimate(scenario, options), machine, options.speed)


def fleet_name(scenario: Scenario, run_dir: Path, pid: int | None = None) -> str:
    """A fleet name unique to the run, so two deployments never share keys."""
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in scenario.name)
    return f"{safe}-{run_dir.name.rsplit('-', 1)[-1]}-{os.getpid() if pid is None else pid}"


def _fdi(*args: str) -> list[str]:
    return [sys.executable, "-m", "fdi.cli", *args]


def secrets_dir(run_dir: Path) -> Path:
    """Where a secure run keeps its users, passwords and access control (mode 0700)."""
    return run_dir / "secrets"


def plan(
    scenario: Scenario, options: UpOptions, endpoint: str, fleet: str, run_dir: Path, thresholds: Path
) -> list[Service]:
    """Every service of the fleet, in start order: router, recorder, diagnoser, the viewers, then the robots.

    The robots run one per process, or ``robots_per_process`` to a host (``fdi host``,
    :func:`hosts`).

    ``endpoint`` is where the services reach the router (:func:`started_here` says
    which of them this ``fdi up`` starts).

    The Foxglove bridge (``fdi foxglove``) is there only with ``options.foxglove``,
    with the diagnoser's thresholds for its bands; the ROS 2 bridge (``fdi ros2``) only with
    ``options.ros2``.

    The scenario's restart policy (``[deploy] restart``) applies to every service
    under the realtime clock only: a lockstep robot that rejoined would stall its
    out-neighbours, and a lockstep diagnoser could not take up where it was.
    """
    common = ["--router", endpoint, "--fleet", fleet]
    if (k := robots_per_process(scenario, options)) > 1:  # the services check a host's batch against its robots
        common += ["--robots-per-process", str(k)]
    clock = ["--clock", options.clock, "--speed", f"{options.speed:g}"]
    restart = scenario.deploy.restart if options.clock == "realtime" else "no"
    args = options.scenario_args()
    most = scenario.deploy.max_restarts
    # Two routers (``[deploy] routers = 2``, ``endpoint`` lists both): the second meshes with the first, and
    # neither is restarted (the other is the recovery).
    routers = endpoint.split(",")
    listen = listen_endpoints(options) or routers  # where each listens (0.0.0.0: everywhere), clients reach them
    secure = ["--secure", str(secrets_dir(run_dir))] if options.secure else []
    out = [
        Service(
            name,
            "router",
            _fdi(
                "router",
                "--listen",
                at,
                "--fleet",
                fleet,
                *secure,
                *(["--fixed-id"] if i == 0 and len(routers) > 1 else []),
                *(["--name", name, "--mesh", routers[0]] if i > 0 else []),
            ),
            restart=restart if len(routers) == 1 else "no",
            max_restarts=most,
        )
        for i, (name, at) in enumerate(zip(router_names(len(routers)), listen, strict=True))
    ]
    out += [
        Service(
            "recorder",
            "recorder",
            _fdi("recorder", *args, *common, "-o", str(run_dir / "recording.mcap")),
            restart=restart,
            max_restarts=most,
        ),
    ]
    # Several diagnosers (``[deploy] diagnosers``): a standby is the first's recovery, so none is restarted (a
    # restarted first would take the role back with its statistics started afresh).
    # Shards (``[deploy] diagnoser_shards``): the first merges and writes the summary; none is restarted yet.
    names = diagnosers_of(scenario)
    for name in names:
        summary = ["-o", str(run_dir / "summary.json")] if name == names[0] else []
        argv = _fdi("diagnoser", *args, *common, *clock, "--thresholds", str(thresholds), *summary,
                    *(["--name", name] if len(names) > 1 else []))  # fmt: skip
        out.append(Service(name, "diagnoser", argv, restart=restart if len(names) == 1 else "no", max_restarts=most))
    if options.foxglove is not None:
        out.append(
            Service(
                "foxglove",
                "foxglove",
                _fdi("foxglove", *args, *common, "--port", str(options.foxglove), "--thresholds", str(thresholds)),
                restart=restart,
                max_restarts=most,
            )
        )
    if options.ros2:
        out.append(
            Service(
                "ros2",
                "ros2",
                _fdi("ros2", *args, *common, "--thresholds", str(thresholds)),
                restart=restart,
                max_restarts=most,
            )
        )
    grouped = hosts(scenario, k)
    for name, robots in grouped:
        argv = _fdi("host", *args, *common, *clock, "--name", name, "--robots", ",".join(robots))
        out.append(Service(name, "host", argv, restart=restart, max_restarts=most, robots=robots))
    for rid in scenario.ids if not grouped else ():
        out.append(
            Service(
                rid,
                "robot",
                _fdi("agent", *args, *common, *clock, "--robot", rid),
                restart=restart,
                max_restarts=most,
            )
        )
    return out
