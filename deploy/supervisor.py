"""``fdi up``'s supervisor: the run's loop, its signals and its shutdown (as ros2 launch's launch service).

Order of start: the router (a zenoh-python session in router mode), the recorder
and the diagnoser (and the Foxglove bridge with ``--foxglove``), then one process
per robot, or per robot host (``fdi.deploy.plan``), each kind once the one before is ready. Readiness
is each process's Zenoh liveliness token (declared after its subscriptions). Then
one ``start`` message with a common wall-clock origin, the run until the diagnoser's
summary, and a shutdown in reverse order (SIGINT, SIGTERM, SIGKILL), the recorder
last but the router so the recording is finished.

:class:`Deployment` composes the collaborators that do each job and report back:

- ``fdi.deploy.services``: each process, its restart policy, the stop order;
  ``fdi.deploy.exits`` says what an exit means;
- ``fdi.deploy.bus``: what deploy hears (readiness, the start, events, progress,
  reports, the summary), guarded by its own lock;
- ``fdi.deploy.parts``: a fleet split over several ``fdi up``s;
- ``fdi.deploy.publish``: what deploy says (the start, reports for dead robots,
  faults owed to restarted robots);
- ``fdi.deploy.outcome``: ``state.json`` and ``summary.json``;
- ``fdi.deploy.console``: the dashboard or the plain lines;
- ``fdi.protocol.security``: the users, passwords and access control of secure mode.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from fdi.base.scenario import Scenario
from fdi.base.service import PARENT_ENV, PARENT_POLL_S
from fdi.deploy.bus import BusView
from fdi.deploy.console import Console
from fdi.deploy.outcome import fallback_summary, final_summary, save_state
from fdi.deploy.parts import Parts
from fdi.deploy.plan import (
    Service,
    UpOptions,
    fleet_name,
    listen_endpoints,
    plan,
    router_names,
    secrets_dir,
    started_here,
)
from fdi.deploy.publish import report_for_dead, send_fault, send_start
from fdi.deploy.services import Services
from fdi.deploy.state import new_run_dir
from fdi.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, DeployError, Interrupted, UserError
from fdi.protocol.security import DEPLOY_USER, fleet_credentials
from fdi.protocol.transport import (
    CONFIG_ENV,
    PASSWORD_ENV,
    USER_ENV,
    client_config,
    endpoint_address,
    error_text,
    free_endpoint,
    local_endpoint,
    open_session,
)

__all__ = ["Deployment", "up"]

log = logging.getLogger("fdi.up")


class Deployment:
    """One ``fdi up``: plan the run, start its services, wait for its end, stop everything.

    Everything but :attr:`bus` belongs to the main thread (the signal handler runs
    there too); the bus's fields are written by Zenoh's threads under ``bus.cond``.
    """

    def __init__(self, scenario: Scenario, options: UpOptions) -> None:
        self.scenario = scenario
        self.options = options
        #: The services this ``fdi up`` starts: the whole fleet, or its part of a split one.
        self.here = started_here(scenario, options)
        self.run_dir = options.run_dir or new_run_dir(options.runs_dir, scenario.name)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.fleet = options.fleet or fleet_name(scenario, self.run_dir)
        #: Where this host's sessions reach the router: the one started here, or the one ``--connect`` joins.
        self.endpoint = options.connect or self._router_endpoints(options)
        #: Set by Ctrl-C or SIGTERM: every wait ends, and the run shuts down.
        self.interrupted = threading.Event()
        self.console = Console(scenario, options.progress, options.plain)
        self.bus = BusView(scenario, self.fleet, self.console)
        #: The processes started here (planned in :meth:`run`).
        self.services = Services((), self.run_dir, self._env)
        self.parts = Parts(self.here, [], self.bus, self.interrupted)
        #: Secure mode: the Zenoh user and password of every service and of deploy.
        self.credentials: dict[str, str] = {}
        self.status = "starting"
        #: Why the run stopped early (a DeployError), for the summary deploy writes when none came.
        self.failure: str | None = None
        self._reported_dead: set[str] = set()
        #: Services of the other parts of the fleet seen on the bus (one of two routers may run there).
        self._seen: set[str] = set()
        self._shut = False
        #: When the first service started, and how long until every one here was ready (s).
        self._started_at = 0.0
        self.ready_s: float | None = None

    def _router_endpoints(self, options: UpOptions) -> str:
        """Where the clients reach the routers: each ``--listen`` endpoint (on loopback if it is this host's and
        everywhere), or free ports on loopback; ``router`` first."""
        listen = listen_endpoints(options)
        if not listen:
            return ",".join(free_endpoint() for _ in range(self.scenario.deploy.routers))
        names = router_names(self.scenario.deploy.routers)
        return ",".join(local_endpoint(at) if name in self.here else at for name, at in zip(names, listen, strict=True))

    # ------------------------------------------------------------------ the run

    def run(self) -> int:
        """Calibrate if needed, start every service, run to the summary; the exit code of ``fdi up``."""
        o = self.options
        thresholds = self._thresholds()
        if self.interrupted.is_set():
            log.warning("interrupted during calibration: nothing was started")
            self.write_state("stopped")
            return EXIT_INTERRUPTED
        fleet = plan(self.scenario, o, self.endpoint, self.fleet, self.run_dir, thresholds)
        self.services = Services([s for s in fleet if s.name in self.here], self.run_dir, self._env, self.write_state)
        self.parts = Parts(self.here, fleet, self.bus, self.interrupted)
        if o.secure:
            self.credentials = self._credentials(fleet)
            log.info("secure mode: %d Zenoh users, in %s", len(self.credentials), secrets_dir(self.run_dir).resolve())
        log.info("run %s: router %s, fleet %s", self.run_dir, self.endpoint, self.fleet)
        if len(self.services.by_name) < len(fleet):
            log.info("this fdi up starts %s of the fleet", ", ".join(self.services.names()))
        timeout = self.scenario.deploy.ready_timeout
        try:
            self._started_at = time.monotonic()
            for name in self.services.names("router"):
                self.services.start(name)
            self._wait_port(timeout)
            with self._open_session() as session:
                dashboard = self.console.open_dashboard(thresholds) if self.console.wants_dashboard else None
                subs = self.bus.subscribe(session, steps=dashboard is not None)
                try:
                    with dashboard if dashboard is not None else contextlib.nullcontext():
                        return self._run_session(session, timeout)
                finally:
                    self.console.close_dashboard()
                    for sub in subs:
                        sub.undeclare()
        except Interrupted:
            log.warning("interrupted during start-up: shutting down")
            return EXIT_INTERRUPTED
        except DeployError as e:
            self.failure = str(e)
            self.console.error(str(e))
            self.status = "failed"
            return EXIT_FAILED
        finally:
            self.shutdown()

    def _thresholds(self) -> Path:
        """The thresholds file every service reads: the one given, or one calibrated now (before anything starts)."""
        from fdi.diagnoser.calibration import calibrate_scenario

        if self.options.thresholds is not None:
            return self.options.thresholds
        path = self.run_dir / "thresholds.json"
        if self.here & {"diagnoser", "foxglove", "ros2"}:  # else nothing started here reads thresholds: none made
            log.info("calibrating thresholds on fault-free runs (once, before any process starts)")
            # No Zenoh session is open yet, so forked workers are safe here.
            calibrate_scenario(self.scenario, fork=True).save(path)
        return path

    def _run_session(self, session: zenoh.Session, timeout: float) -> int:
        self._start_part(session, timeout)
        self.write_state("running")
        limit = self.scenario.wall_limit(self.options.clock, self.options.speed) + 30

        def tick() -> None:
            if self.interrupted.is_set():
                raise Interrupted("interrupted")
            self._watch(session)

        bus = self.bus
        try:
            if not bus.wait_until(lambda: bus.summary is not None, limit, tick):
                raise DeployError(f"no diagnosis summary within {limit:.0f} s")
        except Interrupted:
            log.warning("interrupted: shutting down")
            return EXIT_INTERRUPTED
        self.console.finished()
        with bus.cond:  # the summary's spans: the events heard live may miss one that deploy's bus was late for
            heard = [e.t for e in bus.events if e.kind == "overload"]
            overloads = [span[0] for span in (bus.summary or {}).get("overloads", [])] or heard
        if overloads:
            self.console.note(
                f"the fleet did not keep real time on this machine (overload at t = {overloads[0]:.2f} s: its "
                "reference residuals were not judged meanwhile); give it more cores, fewer robots per core "
                "(--robots-per-process), or run it slower (--speed)"
            )
        self._await_recording(timeout=10.0)
        self.parts.let_others_leave()
        s = self.services
        if s.dead or s.lost:
            who = ", ".join([f"{r} (exit {code})" for r, code in s.dead] + [f"{n} (exit {c})" for n, c, _ in s.lost])
            self.console.error(f"the run went on without {who}; see the diagnosis")
            return EXIT_FAILED
        with bus.cond:
            summary = dict(bus.summary or {})
        if summary.get("complete") is False:
            self.console.error(f"the run did not complete: {summary.get('incomplete_reason')}")
            return EXIT_FAILED
        return EXIT_OK

    def _start_part(self, session: zenoh.Session, timeout: float) -> None:
        """Start this part's services, each kind once the one before is ready; then the fleet's start.

        The start (the common wall-clock origin) is sent by the part that runs the
        diagnoser, once the whole fleet is there; the other parts wait for it.
        """
        services = self.services
        if services.names("router"):
            self._wait_ready(services.names("router"), timeout)
        if "router" not in self.here:  # it joins the first router: another fdi up's
            self.parts.refuse_taken(session, self.endpoint)
        for group in (services.names("recorder", "diagnoser", "foxglove", "ros2"), services.names("robot", "host")):
            for name in group:
                services.start(name)
            self._wait_ready(group, timeout)
        self.ready_s = time.monotonic() - self._started_at
        pids = ", ".join(f"{c.name} {c.pid}" for c in services.children())
        log.info("all %d processes ready in %.1f s (%s)", len(services.by_name), self.ready_s, pids)
        self.parts.wait_others(lambda: services.check_running(services.names(), "before the start"), self.endpoint)
        if self.parts.starts:
            t0 = time.time() + 0.2
            with self.bus.cond:
                self.bus.t0 = t0
            send_start(session, self.fleet, t0, self.options.clock)

    def _watch(self, session: zenoh.Session) -> None:
        """One turn of the run's loop: exits and restarts, gaps, progress, faults owed, reports for the dead."""
        bus, services = self.bus, self.services
        t = bus.scenario_time(self.options.speed)
        with bus.cond:
            t0 = bus.t0
            self._seen |= bus.alive - self.here  # other parts' services that joined
        elsewhere = {s.kind for s in self.parts.fleet if s.name in self._seen}
        for name in services.watch(t, t0, elsewhere):
            self.console.restarted(name)
            with bus.cond:
                bus.alive.discard(name)
        self.parts.check(services.robots_finished())
        with bus.cond:
            alive, ready = set(bus.alive), {r for r in services.reinject if r in bus.alive}
            progress, late, alarms, events = dict(bus.progress), dict(bus.late_ticks), bus.alarms, len(bus.events)
            owed = [(r, dict(f)) for r in sorted(ready) for f in bus.injected.get(r, [])]
        services.close_gaps(alive, t)
        self.console.tick(progress, late, alarms, events)
        services.reinject -= ready
        for robot, fault in owed:
            log.warning("re-injecting %s into restarted %s", fault, robot)
            send_fault(session, self.fleet, robot, fault)
        for robot, code in services.dead:
            if robot not in self._reported_dead:
                self._reported_dead.add(robot)
                report_for_dead(session, self.fleet, robot, t, code)

    # ------------------------------------------------------------------ readiness

    def _wait_port(self, timeout: float) -> None:
        """Until the router's TCP port answers: the one started here, or the one ``--connect`` joins."""
        host, port = endpoint_address(self.endpoint.split(",")[0])  # the first router: the others mesh with it
        deadline = time.monotonic() + timeout
        started = "router" in self.here
        while True:
            if self.interrupted.is_set():
                raise Interrupted("interrupted while the router started")
            if started:
                self.services.check_running(["router"], "before listening")
            try:
                with socket.create_connection((host, port), timeout=0.2):
                    return
            except OSError as e:
                if time.monotonic() > deadline:
                    if not started:
                        raise DeployError(
                            f"--connect: no router answers on {self.endpoint} within {timeout:g} s "
                            f"({e.strerror or e}); start the fdi up that runs the router first, and open its TCP port"
                        ) from None
                    raise DeployError(f"router did not listen on {self.endpoint} within {timeout:g} s") from None
                time.sleep(0.05)  # a TCP connect probe: the router has no other way to say it listens

    def _wait_ready(self, names: list[str], timeout: float) -> None:
        """Until every one of ``names`` has its liveliness token on the bus."""

        def tick() -> None:
            if self.interrupted.is_set():
                raise Interrupted("interrupted during start-up")
            self.services.check_running(names, "before it was ready")

        bus = self.bus
        if not bus.wait_until(lambda: set(names) <= bus.alive, timeout, tick):
            with bus.cond:
                missing = sorted(set(names) - bus.alive)
            raise DeployError(f"not ready within {timeout:g} s: {', '.join(missing)} (logs in {self.run_dir / 'logs'})")

    def _await_recording(self, timeout: float) -> None:
        """Let the recorder catch up with every message the robots reported sending."""
        if any(name == "recorder" for name, _, _ in self.services.lost):
            return
        if (
            self.services.gaps
        ):  # what was sent during a gap never reached the recorder: wait only for what is on its way
            timeout = min(timeout, 2.0)
        bus = self.bus

        def recorded() -> tuple[int, int]:
            sent = sum(int(c.get("steps", 0)) for c in (bus.summary or {}).get("messages", {}).values())
            batches = bus.recorder_report.get("batches", {})  # per robot: its own batches or its host's
            return sum(int(n) for n in batches.values()), sent

        if not bus.wait_until(lambda: recorded()[0] >= recorded()[1], timeout):
            with bus.cond:
                got, sent = recorded()
            log.warning("recorder has %d of %d robot messages after %g s", got, sent, timeout)

    # ------------------------------------------------------------------ sessions and secrets

    def _env(self, name: str) -> dict[str, str]:
        """What a service gets in its environment: its Zenoh user and password, the Zenoh config to start from."""
        env = {USER_ENV: name, PASSWORD_ENV: self.credentials[name]} if name in self.credentials else {}
        if self.options.zenoh_config is not None:  # every session of the run starts from it (fdi.protocol.transport)
            env[CONFIG_ENV] = str(self.options.zenoh_config.resolve())
        return env

    def _open_session(self) -> zenoh.Session:
        """Deploy's own session on the router (as ``deploy`` in secure mode)."""
        me = self.credentials.get(DEPLOY_USER)
        conf = client_config(self.endpoint, DEPLOY_USER if me else None, me, self.options.zenoh_config)
        try:
            return open_session(conf)
        except zenoh.ZError as e:
            hint = " (secure mode: are its --secrets the router's?)" if me and "router" not in self.here else ""
            raise DeployError(f"cannot join the router at {self.endpoint}: {error_text(e)}{hint}") from None

    def _credentials(self, fleet: list[Service]) -> dict[str, str]:
        """Secure mode: every service's password and deploy's (``--secrets`` shares them between parts)."""
        shared = self.options.secrets.resolve() if self.options.secrets is not None else None
        names = [s.name for s in fleet]
        hosts = {s.name: s.robots for s in fleet if s.kind == "host"}
        diagnosers = tuple(s.name for s in fleet if s.kind == "diagnoser")
        routers = tuple(s.name for s in fleet if s.kind == "router")
        try:
            return fleet_credentials(secrets_dir(self.run_dir), names, self.fleet, self.scenario.ids, shared,
                                     router=bool(self.here & set(routers)), hosts=hosts, diagnosers=diagnosers,
                                     routers=routers)  # fmt: skip
        except UserError as e:
            raise e.prefixed("--secrets") from None

    # ------------------------------------------------------------------ the end

    def write_state(self, status: str | None = None) -> None:
        """Rewrite ``state.json`` (``fdi.deploy.outcome``)."""
        if status is not None:
            self.status = status
        save_state(self.run_dir, self.status, self.options, self.fleet, self.endpoint, self.services)

    def final_summary(self) -> dict[str, Any] | None:
        """The run's summary as written to ``summary.json``; None if the diagnoser sent none.

        Without one, and if the run had started and failed, deploy writes what it saw itself.
        """
        bus = self.bus
        with bus.cond:
            summary, recorder, t0 = bus.summary, dict(bus.recorder_report), bus.t0
            events, alarms = list(bus.events), bus.alarms
        if summary is None:
            if t0 and self.failure is not None:
                fallback_summary(self.run_dir, self.scenario, self.failure, self.services, events, alarms)
            return None
        return final_summary(self.run_dir, summary, self.services, recorder, bus.rejects.counts(), t0, self.ready_s)

    def shutdown(self) -> None:
        """Stop every service in order (``fdi.deploy.services``), once; ``state.json`` says how it ended."""
        if self._shut:
            return
        self._shut = True
        self.services.stop()
        self.write_state("failed" if self.status == "failed" else "stopped")


def up(scenario: Scenario, options: UpOptions) -> tuple[int, Deployment]:
    """Run one deployment in the foreground; Ctrl-C (or SIGTERM) shuts it down cleanly, a second one kills it."""
    dep = Deployment(scenario, options)

    def on_signal(signum: int, frame: object) -> None:
        if dep.interrupted.is_set():
            # A second Ctrl-C: the user will not wait for the graceful path.
            sys.stderr.write("fdi up: second interrupt, killing every service\n")
            dep.services.kill()
            return
        dep.interrupted.set()
        dep.bus.wake()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    parent = os.environ.get(PARENT_ENV, "")
    if parent.isdigit() and int(parent) > 1:
        _stop_when_orphaned(dep, int(parent))
    try:
        code = dep.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return code, dep


def _stop_when_orphaned(dep: Deployment, parent: int) -> None:
    """A deployment an experiment started (``fdi.deploy.child``) shuts down, as on Ctrl-C, once ``parent`` is gone.

    A sweep's shard runs ``fdi up`` on a dask worker: a worker killed mid-deployment
    must not leave it running beside the deployment dask starts again elsewhere.
    """

    def watch() -> None:
        while not dep.interrupted.wait(PARENT_POLL_S):
            if os.getppid() != parent:
                log.warning("parent pid %d is gone: stopping the deployment", parent)
                dep.interrupted.set()
                dep.bus.wake()
                return

    threading.Thread(target=watch, name="fdi-parent-watch", daemon=True).start()
