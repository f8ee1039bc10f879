"""The processes one ``fdi up`` runs: each started, watched, restarted under its policy, and stopped in order.

:class:`Services` owns the :class:`~fdi.deploy.processes.Child` of every planned
service (``fdi.deploy.plan``) and what became of it. A process exit is read once, by
:func:`fdi.deploy.exits.on_exit`, and acted on here: a restart into the running clock
(a restart ``gap`` opens, and closes once the service is back), a robot that is gone
for good (the run goes on; deploy reports for it), a recorder or a viewer lost, or a
:class:`~fdi.errors.DeployError` that ends the run.

Everything here runs on the supervisor's main thread (the signal handler too, which
runs there): nothing is shared with Zenoh's threads, and nothing needs a lock.
"""

from __future__ import annotations

import logging
import os
import shlex
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdi.deploy import processes
from fdi.deploy.exits import on_exit
from fdi.deploy.plan import Service
from fdi.deploy.processes import Child
from fdi.errors import DeployError
from fdi.protocol.diagnosers import shard_of

__all__ = ["Gap", "Running", "Services"]

log = logging.getLogger("fdi.up")


def _stands_in(dead: Service, other: Service) -> bool:
    """Whether ``other`` goes on in ``dead``'s place: another router, or a diagnoser of the same shard (a later
    shard's diagnoser judges other robots)."""
    return dead.kind == other.kind and (dead.kind != "diagnoser" or shard_of(dead.name) == shard_of(other.name))


@dataclass(slots=True)
class Running:
    """One planned service and what became of its process."""

    service: Service
    child: Child | None = None
    restarts: int = 0
    #: Its exit code once the exit was handled for good (None while it runs, or once restarted).
    exit_code: int | None = None
    #: The exit codes of the processes it was restarted from.
    history: list[int] = field(default_factory=list)


@dataclass(slots=True)
class Gap:
    """A restart mid-run: the service, the code it exited with, and the scenario times it was gone and back."""

    service: str
    exit_code: int
    start: float
    end: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"service": self.service, "exit_code": self.exit_code, "from": self.start, "to": self.end}


class Services:
    """Start, watch, restart and stop the services of one ``fdi up``.

    Parameters
    ----------
    planned : the services this ``fdi up`` starts, in start order.
    run_dir : the run folder (each service logs to ``logs/<name>.log``).
    env : the environment each service gets on top of this process's (its credentials).
    on_change : called after every start (the supervisor rewrites ``state.json``).
    """

    def __init__(
        self,
        planned: Iterable[Service],
        run_dir: Path,
        env: Callable[[str], dict[str, str]],
        on_change: Callable[[], None] = lambda: None,
    ) -> None:
        self.run_dir = run_dir
        self._env = env
        self._on_change = on_change
        self.by_name = {s.name: Running(s) for s in planned}
        #: Restarts mid-run, in order.
        self.gaps: list[Gap] = []
        #: Robots that died for good mid-run, alone or with their host: (robot, exit code).
        self.dead: list[tuple[str, int]] = []
        #: Services other than robots that stopped for good while the run went on: (name, exit code, t).
        self.lost: list[tuple[str, int, float]] = []
        #: Diagnosers and routers that died while another of their kind ran on: (name, exit code, t).
        self.failovers: list[tuple[str, int, float]] = []
        #: Restarted robots (alone or in a host) that are to be sent, once ready, the faults injected at run time.
        self.reinject: set[str] = set()

    def __iter__(self) -> Iterator[Running]:
        return iter(self.by_name.values())

    def names(self, *kinds: str) -> list[str]:
        """The services of these kinds (every one without), in start order."""
        return [n for n, r in self.by_name.items() if not kinds or r.service.kind in kinds]

    def children(self) -> list[Child]:
        return [r.child for r in self.by_name.values() if r.child is not None]

    def log_path(self, name: str) -> Path:
        return self.run_dir / "logs" / f"{name}.log"

    def start(self, name: str, extra: list[str] | None = None) -> None:
        """Start (or restart) ``name`` in its own process group, its output to its log."""
        run = self.by_name[name]
        argv = run.service.argv + (extra or [])
        run.child = processes.start(name, argv, self.log_path(name), env=self._env(name) or None, cwd=os.getcwd())
        self._on_change()

    def failed(self, name: str, what: str) -> str:
        """One line for a service that failed: what happened, the cause its log gives, and where the log is."""
        why = processes.cause(self.log_path(name))
        return f"{name} {what}" + (f": {why}" if why else "") + f" (log: {self.log_path(name)})"

    def check_running(self, names: Iterable[str], when: str) -> None:
        """Raise :class:`DeployError` if any of ``names`` has exited (``when``: ``before it was ready``)."""
        for name in names:
            child = self.by_name[name].child if name in self.by_name else None
            if child is not None and (code := child.poll()) is not None:
                raise DeployError(self.failed(name, f"exited with code {code} {when}"))

    def robots_finished(self) -> bool:
        """Whether every robot (or robot host) started here has run to its end (exit 0)."""
        robots = [self.by_name[n].child for n in self.names("robot", "host")]
        return bool(robots) and all(c is not None and c.poll() == 0 for c in robots)

    def watch(self, t: float, t0: float, elsewhere: Collection[str] = ()) -> list[str]:
        """Act on every exit not handled yet, at scenario time ``t``; return the services restarted.

        A restarted service joins the running clock (``--t0``; the router has no clock).
        ``elsewhere``: the kinds of the services other parts of the fleet run, seen on the
        bus (a router of two, say, on another host): one of them stands by too.

        Raises
        ------
        DeployError
            A service whose exit ends the run (the router or the diagnoser, beyond its restarts).
        """
        restarted = []
        for name, run in self.by_name.items():
            child, svc = run.child, run.service
            if child is None or (code := child.poll()) is None or run.exit_code is not None:
                continue
            standby = svc.kind in ("diagnoser", "router") and (
                any(
                    o is not run and _stands_in(svc, o.service) and o.child is not None and o.child.poll() is None
                    for o in self.by_name.values()
                )
                or svc.kind in elsewhere
            )
            outcome = on_exit(svc.kind, code, svc.restart, run.restarts, svc.max_restarts, standby)
            where = self.log_path(name)
            if outcome == "finished":
                continue
            if outcome == "restart":
                run.restarts += 1
                run.history.append(code)
                log.warning("%s exited with code %d: restart %d/%d", name, code, run.restarts, svc.max_restarts)
                self.gaps.append(Gap(name, code, t))
                if svc.kind in ("robot", "host"):
                    self.reinject.update(svc.robots or (name,))
                self.start(name, [] if svc.kind == "router" else ["--t0", repr(t0)])
                restarted.append(name)
                continue
            run.exit_code = code
            if outcome == "crashed":
                log.warning("%s crashed as injected (exit %d)", name, code)
            elif outcome == "robot_lost":
                # A process fault is diagnosed, not fatal: the diagnoser declares the robot silent, then lost,
                # and its followers hold its last pose. Deploy reports for it (it cannot), so the run can end.
                log.error("%s (pid %d) exited with code %d; the run goes on without it (see %s)",
                          name, child.pid, code, where)  # fmt: skip
                self.dead += [(robot, code) for robot in svc.robots or (name,)]
            elif outcome == "viewer_lost":
                log.error("%s (pid %d) exited with code %d; the run goes on (see %s)", name, child.pid, code, where)
            elif outcome == "failed_over":
                log.error("%s (pid %d) exited with code %d; the run goes on, on the other %s (see %s)",
                          name, child.pid, code, svc.kind, where)  # fmt: skip
                self.failovers.append((name, code, t))
            elif outcome == "recorder_lost":
                log.error("%s (pid %d) exited with code %d; the run goes on unrecorded (see %s)",
                          name, child.pid, code, where)  # fmt: skip
                self.lost.append((name, code, t))
            else:
                raise DeployError(self.failed(name, f"(pid {child.pid}) exited with code {code}"))
        return restarted

    def close_gaps(self, alive: set[str], t: float) -> None:
        """A restart's gap ends once its service is back on the bus; the router's once every service is."""
        running = {n for n, r in self.by_name.items() if r.exit_code is None}
        for gap in self.gaps:
            if gap.end is None and (running if gap.service == "router" else {gap.service}) <= alive:
                gap.end = t
                log.warning("%s is back: gap t = %.2f-%.2f s", gap.service, gap.start, gap.end)

    def stop(self) -> None:
        """Stop everything: robots and hosts, diagnoser, viewer; then the recorder (its file finished), the router."""

        def of(*kinds: str) -> list[Child]:
            return [c for n in self.names(*kinds) if (c := self.by_name[n].child) is not None]

        processes.stop_all(of("robot", "host", "diagnoser", "foxglove", "ros2"))
        processes.stop_all(of("recorder"), timeouts=(15.0, 5.0, 2.0))
        processes.stop_all(of("router"))
        for run in self.by_name.values():
            if run.child is not None and run.exit_code is None:
                run.exit_code = run.child.poll()

    def kill(self) -> None:
        """SIGKILL every process group at once (a second Ctrl-C)."""
        for child in self.children():
            processes.kill_group(child)

    def table(self) -> list[dict[str, Any]]:
        """One row per service, as ``state.json`` lists them."""
        rows = []
        for name, run in self.by_name.items():
            child = run.child
            rows.append(
                {
                    "name": name,
                    "kind": run.service.kind,
                    "pid": child.pid if child else None,
                    "running": bool(child and child.alive()),
                    "exit_code": child.poll() if child else None,
                    "restarts": run.restarts,
                    **({"robots": list(run.service.robots)} if run.service.robots else {}),
                    "log": f"logs/{name}.log",
                    "command": shlex.join(run.service.argv),
                }
            )
        return rows
