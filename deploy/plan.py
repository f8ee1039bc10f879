"""Planning a deployment: which processes a run has, in which order, with which command lines.

Pure: it reads the scenario and the options and returns :class:`Service` values;
nothing is started here (``fdi.deploy.supervisor`` does that).
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

from fdi.base.scenario import Scenario
from fdi.protocol.messages import Clock

__all__ = ["KINDS", "Service", "UpOptions", "fleet_name", "plan"]

#: Service kinds, in start order (the router first, the robots last).
KINDS = ("router", "recorder", "diagnoser", "foxglove", "robot")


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

    def scenario_args(self) -> list[str]:
        """The scenario and its overrides, as every service's command line repeats them."""
        args = [str(self.scenario_path.resolve())]
        if self.seed is not None:
            args += ["--seed", str(self.seed)]
        if self.no_faults:
            args.append("--no-faults")
        elif self.fault_on:
            args += ["--fault-on", self.fault_on]
        return args


@dataclass(slots=True)
class Service:
    """One process of the deployment, as planned (and then started and restarted)."""

    name: str
    kind: str  # one of KINDS
    argv: list[str]
    restart: str = "no"
    max_restarts: int = 0
    restarts: int = 0
    exit_code: int | None = None
    history: list[int] = field(default_factory=list)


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
    """Every service of the run, in start order: router, recorder, diagnoser, Foxglove bridge, then one per robot.

    The Foxglove bridge (``fdi foxglove``) is there only with ``options.foxglove``,
    with the diagnoser's thresholds for its bands.

    The scenario's restart policy (``[deploy] restart``) applies to every service
    under the realtime clock only: a lockstep robot that rejoined would stall its
    out-neighbours, and a lockstep diagnoser could not take up where it was.
    """
    common = ["--router", endpoint, "--fleet", fleet]
    clock = ["--clock", options.clock, "--speed", f"{options.speed:g}"]
    restart = scenario.deploy.restart if options.clock == "realtime" else "no"
    args = options.scenario_args()
    most = scenario.deploy.max_restarts
    out = [
        Service(
            "router",
            "router",
            _fdi(
                "router",
                "--listen",
                endpoint,
                "--fleet",
                fleet,
                *(["--secure", str(secrets_dir(run_dir))] if options.secure else []),
            ),
            restart=restart,
            max_restarts=most,
        ),
        Service(
            "recorder",
            "recorder",
            _fdi("recorder", *args, *common, "-o", str(run_dir / "recording.mcap")),
            restart=restart,
            max_restarts=most,
        ),
        Service(
            "diagnoser",
            "diagnoser",
            _fdi(
                "diagnoser",
                *args,
                *common,
                *clock,
                "--thresholds",
                str(thresholds),
                "-o",
                str(run_dir / "summary.json"),
            ),
            restart=restart,
            max_restarts=most,
        ),
    ]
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
    for rid in scenario.ids:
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
