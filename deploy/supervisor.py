"""``fdi up``'s supervisor: start every service of a run, watch it, stop it.

Order of start: the router (a zenoh-python session in router mode), the recorder
and the diagnoser (and the Foxglove bridge with ``--foxglove``), then one process
per robot (``fdi.deploy.plan``). Each is its own process group with its log under
``runs/<name>-<timestamp>/logs/``. Readiness is each process's Zenoh liveliness
token (declared after its subscriptions). Then one ``start`` message with a common
wall-clock origin, progress until the diagnoser's summary, and a shutdown in reverse
order (SIGINT, SIGTERM, SIGKILL), the recorder last but the router so the recording
is finished. The run folder's ``state.json`` (``fdi.deploy.state``) says at every
moment what runs.

A fleet split over several ``fdi up``s (``--only``, ``--except``, ``--connect``; on one
host or several, joined to one router and one ``--fleet``): each starts, waits for,
watches and stops only its own services, then waits until the other parts' services
have joined (their liveliness tokens). The part that runs the diagnoser sends the
``start``; the others take its origin from it, and end with the summary the
diagnoser publishes. The part that runs the router stops it last, once the other
parts' services have gone.
"""

from __future__ import annotations

import json
import logging
import os
import shlex
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from fdi.base.scenario import Fault, Scenario
from fdi.deploy import processes
from fdi.deploy.dashboard import Dashboard
from fdi.deploy.plan import KINDS, Service, UpOptions, fleet_name, plan, secrets_dir, started_here
from fdi.deploy.processes import Child
from fdi.deploy.state import new_run_dir, write_state
from fdi.diagnoser.summary import event_dict
from fdi.diagnoser.thresholds import load as load_thresholds
from fdi.errors import EXIT_CRASHED, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, DeployError, ThresholdsError, UserError
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.meaning import FRESH_S, RunBounds
from fdi.protocol.messages import Command, Event, Progress, Report, Start, Steps, Summary
from fdi.protocol.receive import receive
from fdi.protocol.security import DEPLOY_USER, access_control, load_credentials, make_credentials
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

#: Seconds a part of a split fleet waits for the other parts to join (they are started by hand, maybe elsewhere).
JOIN_TIMEOUT = 300.0
#: Seconds the diagnoser may be gone from the bus before a part without it stops waiting for its summary.
GONE_S = 10.0
#: Seconds the part that runs the router waits, at the end, for the other parts to stop their services.
LEAVE_S = 15.0


class Interrupted(Exception):
    """Ctrl-C or SIGTERM arrived: shut down cleanly, exit 130."""


class Deployment:
    """Starts, watches and stops every service of one run."""

    def __init__(self, scenario: Scenario, options: UpOptions) -> None:
        self.scenario = scenario
        self.options = options
        #: The services this ``fdi up`` starts: the whole fleet, or its part of a split one.
        self.here = started_here(scenario, options)
        self.run_dir = options.run_dir or new_run_dir(options.runs_dir, scenario.name)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.fleet = options.fleet or fleet_name(scenario, self.run_dir)
        #: Where this host's sessions reach the router: the one started here, or the one ``--connect`` joins.
        self.endpoint = options.connect or (local_endpoint(options.listen) if options.listen else free_endpoint())
        #: Every service of the fleet, this part's and the other parts'; ``services`` are the ones started here.
        self.fleet_services: list[Service] = []
        self.services: list[Service] = []
        #: Since when (monotonic) the diagnoser of another part has been gone from the bus.
        self._gone_since: float | None = None
        self.children: dict[str, Child] = {}
        self.rejects = RejectCounter(logger=log)
        self.interrupted = threading.Event()
        self.alive: set[str] = set()
        self.cond = threading.Condition()
        self.summary: dict[str, Any] | None = None
        self.recorder_report: dict[str, Any] = {}
        self.progress: dict[str, float] = {}
        self.late_ticks: dict[str, int] = {}
        self.alarms = 0
        self.events: list[Event] = []
        self._last_line = 0.0
        self.status = "starting"
        self.injected: dict[str, list[dict[str, object]]] = {}
        self.reinject: set[str] = set()
        #: Robots that died for good mid-run: (name, exit code), and those deploy has reported for.
        self.dead: list[tuple[str, int]] = []
        #: Secure mode: the Zenoh user and password of every service and of deploy.
        self.credentials: dict[str, str] = {}
        self._dead_reported: set[str] = set()
        #: Restarts mid-run: {"service", "exit_code", "from", "to"} in scenario seconds ("to" once it is back).
        self.gaps: list[dict[str, Any]] = []
        #: Services other than robots that stopped for good while the run went on: (name, exit code, t).
        self.lost_services: list[tuple[str, int, float]] = []
        #: Why the run stopped early (a DeployError), for the summary deploy writes when none came.
        self.failure: str | None = None
        self._shut = False
        self._t0 = 0.0
        #: The live terminal view (``fdi.deploy.dashboard``), while one is shown.
        self.dashboard: Dashboard | None = None

    # ------------------------------------------------------------------ services

    def _start(self, svc: Service, extra: list[str] | None = None) -> None:
        argv = svc.argv + (extra or [])
        log_path = self.run_dir / "logs" / f"{svc.name}.log"
        env = {USER_ENV: svc.name, PASSWORD_ENV: self.credentials[svc.name]} if svc.name in self.credentials else {}
        if self.options.zenoh_config is not None:  # every session of the run starts from it (fdi.protocol.transport)
            env[CONFIG_ENV] = str(self.options.zenoh_config.resolve())
        self.children[svc.name] = processes.start(svc.name, argv, log_path, env=env or None, cwd=os.getcwd())
        self.write_state()

    def write_state(self, status: str | None = None) -> None:
        """Rewrite ``state.json``: ``starting``, ``running``, then ``stopped`` or ``failed``."""
        if status is not None:
            self.status = status
        services = []
        for s in self.services:
            child = self.children.get(s.name)
            services.append(
                {
                    "name": s.name,
                    "kind": s.kind,
                    "pid": child.pid if child else None,
                    "running": bool(child and child.alive()),
                    "exit_code": child.poll() if child else None,
                    "restarts": s.restarts,
                    "log": f"logs/{s.name}.log",
                    "command": shlex.join(s.argv),
                }
            )
        write_state(
            self.run_dir,
            {
                "status": self.status,
                "supervisor_pid": os.getpid(),
                "scenario": str(self.options.scenario_path),
                "fleet": self.fleet,
                "router": self.endpoint,
                "run_dir": str(self.run_dir),
                "clock": self.options.clock,
                "secure": self.options.secure,
                "speed": self.options.speed,
                "services": services,
            },
        )

    def _failed(self, name: str, what: str) -> str:
        """One line for a service that failed: what happened, the cause its log gives, and where the log is."""
        log_path = self.run_dir / "logs" / f"{name}.log"
        why = processes.cause(log_path)
        return f"{name} {what}" + (f": {why}" if why else "") + f" (log: {log_path})"

    # ------------------------------------------------------------------ readiness

    def _wait_port(self, timeout: float) -> None:
        """Until the router's TCP port answers: the one started here, or the one ``--connect`` joins."""
        host, port = endpoint_address(self.endpoint)
        deadline = time.monotonic() + timeout
        router = self.children.get("router")
        while True:
            if self.interrupted.is_set():
                raise Interrupted
            if router is not None and router.poll() is not None:
                raise DeployError(self._failed("router", f"exited with code {router.poll()} before listening"))
            try:
                with socket.create_connection((host, port), timeout=0.2):
                    return
            except OSError as e:
                if time.monotonic() > deadline:
                    if router is None:
                        raise DeployError(
                            f"--connect: no router answers on {self.endpoint} within {timeout:g} s "
                            f"({e.strerror or e}); start the fdi up that runs the router first, and open its TCP port"
                        ) from None
                    raise DeployError(f"router did not listen on {self.endpoint} within {timeout:g} s") from None
                time.sleep(0.05)  # a TCP connect probe: the router has no other way to say it listens

    def _wait_ready(self, names: list[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not set(names) <= self.alive:
                if self.interrupted.is_set():
                    raise Interrupted
                for name in names:
                    child = self.children.get(name)
                    if child is not None and child.poll() is not None:
                        raise DeployError(self._failed(name, f"exited with code {child.poll()} before it was ready"))
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(names) - self.alive)
                    raise DeployError(
                        f"not ready within {timeout:g} s: {', '.join(missing)} (logs in {self.run_dir / 'logs'})"
                    )
                self.cond.wait(min(left, 0.2))

    def _refuse_taken(self, session: zenoh.Session) -> None:
        """A part joining a router: none of its services may run in the fleet already (two m's would both step)."""
        replies = session.liveliness().get(keys.alive_all(self.fleet), timeout=2.0)
        alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
        taken = sorted(alive & (self.here - {"router"}))
        if taken:
            raise DeployError(
                f"{', '.join(taken)} already running in fleet {self.fleet} at {self.endpoint} (another fdi up "
                "started them): leave them out of this one (--only/--except), or pick another --fleet"
            )

    def _wait_others(self) -> None:
        """Until the services of the other parts of a split fleet have joined and, without the diagnoser, the start.

        Their liveliness tokens say they are there; a local service that exits meanwhile
        fails the run. The part that runs the diagnoser sends the start once this returns.
        """
        needed = ("recorder", "diagnoser", "robot")  # not a router (a zenohd has no token), nor a viewer
        others = [s.name for s in self.fleet_services if s.name not in self.here and s.kind in needed]
        starts = "diagnoser" in self.here
        if not others:
            return
        log.info("waiting up to %g s for %s (another fdi up's) to join fleet %s at %s",
                 JOIN_TIMEOUT, ", ".join(others), self.fleet, self.endpoint)  # fmt: skip
        deadline = time.monotonic() + JOIN_TIMEOUT
        with self.cond:
            while not (set(others) <= self.alive and (starts or self._t0)):
                if self.interrupted.is_set():
                    raise Interrupted
                for svc in self.services:
                    child = self.children.get(svc.name)
                    if child is not None and child.poll() is not None:
                        raise DeployError(self._failed(svc.name, f"exited with code {child.poll()} before the start"))
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(others) - self.alive) or ["the start (sent by the fdi up with the diagnoser)"]
                    raise DeployError(
                        f"fleet {self.fleet}: {', '.join(missing)} did not come within {JOIN_TIMEOUT:g} s; start the "
                        f"other parts with fdi up --fleet {self.fleet} --connect and --only/--except"
                    )
                self.cond.wait(min(left, 0.2))
        log.info("fleet %s complete: %s joined", self.fleet, ", ".join(others))

    def _check_parts(self) -> None:
        """A part without the diagnoser: stop waiting for the summary once it cannot come.

        It cannot once the diagnoser (another part's) has been gone from the bus for
        :data:`GONE_S`, or once every robot of this part has finished and left without
        it (a robot waits 60 s for its stop). A robot that died is the diagnoser's to
        judge: its summary is still to come.
        """
        if "diagnoser" in self.here or self.summary is not None:
            return
        with self.cond:
            gone = "diagnoser" not in self.alive
        now = time.monotonic()
        self._gone_since = (self._gone_since or now) if gone else None
        if self._gone_since is not None and now - self._gone_since > GONE_S:
            raise DeployError(f"the diagnoser (another fdi up's) has been gone for {GONE_S:g} s: no summary will come")
        robots = [self.children[s.name] for s in self.services if s.kind == "robot" and s.name in self.children]
        if robots and all(c.poll() == 0 for c in robots):
            raise DeployError("every robot of this part has finished, and no summary came from the diagnoser")

    def _let_others_leave(self) -> None:
        """The part that runs the router stops it last: once the other parts' services have gone (at most LEAVE_S)."""
        if "router" not in self.here:
            return
        others = {s.name for s in self.fleet_services if s.name not in self.here and s.kind != "router"}
        deadline = time.monotonic() + LEAVE_S
        with self.cond:
            while others & self.alive and not self.interrupted.is_set():
                left = deadline - time.monotonic()
                if left <= 0:
                    log.warning("%s still on the bus after %g s; stopping the router anyway",
                                ", ".join(sorted(others & self.alive)), LEAVE_S)  # fmt: skip
                    return
                self.cond.wait(min(left, 0.2))

    # ------------------------------------------------------------------ Zenoh callbacks

    def _on_start(self, sample: zenoh.Sample) -> None:
        """The fleet's start, from the part that runs the diagnoser (or this one): its wall-clock origin."""
        bounds = RunBounds(self.scenario.te, self.scenario.steps, FRESH_S)
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, bounds)
        if env is None or not isinstance(msg := env.msg, Start):
            return
        with self.cond:
            if not self._t0:
                self._t0 = msg.t0
            self.cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            if self.dashboard is not None:
                self.dashboard.alive(name, sample.kind == zenoh.SampleKind.PUT)
            self.cond.notify_all()

    def _on_message(self, sample: zenoh.Sample) -> None:
        bounds = RunBounds(self.scenario.te, self.scenario.steps, FRESH_S)
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, bounds, self.scenario.ids)
        if env is None:
            return
        msg = env.msg
        with self.cond:
            if isinstance(msg, Summary):
                if self.summary is None:  # the diagnoser sends one; anything after it is not
                    self.summary = dict(msg.data)
            elif isinstance(msg, Report) and msg.service == "recorder":
                self.recorder_report = dict(msg.data)
            elif isinstance(msg, Report) and isinstance(fault := msg.data.get("injected"), dict):
                self.injected.setdefault(msg.service, []).append(dict(fault))
            elif isinstance(msg, Progress):
                self.progress[msg.service] = msg.t
                self.late_ticks[msg.service] = msg.late
                if self.dashboard is not None:
                    self.dashboard.progress(msg.service, msg.t, msg.k, msg.late)
            elif isinstance(msg, Event):
                if self.dashboard is not None:
                    self.dashboard.event(msg)
                if msg.kind == "alarm":
                    self.alarms += 1
                else:
                    self.events.append(msg)
                    self._print_event(msg)
            elif isinstance(msg, Steps) and self.dashboard is not None and msg.steps:
                self.dashboard.step(msg.steps[-1])
            self.cond.notify_all()

    def _print_event(self, e: Event) -> None:
        if self.dashboard is not None:
            return  # the dashboard shows it
        who = e.robot or "{" + ", ".join(e.candidates) + "}"
        sys.stderr.write(
            f"\r\x1b[K[t = {e.t:7.3f} s] {e.kind} {who}\n"
            if sys.stderr.isatty()
            else f"[t = {e.t:7.3f} s] {e.kind} {who}\n"
        )

    def _show_progress(self) -> None:
        if not self.options.progress or not self.progress or self.dashboard is not None:
            return
        t = min(self.progress.values())
        line = (
            f"t = {t:6.2f} / {self.scenario.duration:g} s  robots {len(self.progress)}  "
            f"late ticks {sum(self.late_ticks.values())}  alarms {self.alarms}  events {len(self.events)}"
        )
        if sys.stderr.isatty():
            sys.stderr.write("\r\x1b[K" + line)
            sys.stderr.flush()
        elif time.monotonic() - self._last_line > 5.0:
            sys.stderr.write(line + "\n")
            self._last_line = time.monotonic()

    # ------------------------------------------------------------------ lifecycle

    def _scenario_time(self) -> float:
        """Scenario seconds since the start (0 before it)."""
        return round(max(0.0, (time.time() - self._t0) * self.options.speed), 2) if self._t0 else 0.0

    def _check_children(self) -> None:
        for svc in self.services:
            c = self.children.get(svc.name)
            if c is None or c.poll() is None:
                continue
            code = c.poll()
            assert code is not None
            if svc.kind == "robot" and code == 0:
                continue
            if svc.kind == "robot" and code == EXIT_CRASHED:  # the scenario's crash fault
                if svc.exit_code is None:
                    log.warning("%s crashed as injected (exit %d)", svc.name, code)
                    svc.exit_code = code
                continue
            if svc.exit_code is not None:
                continue
            where = self.run_dir / "logs" / (svc.name + ".log")
            if svc.restart == "on-failure" and svc.restarts < svc.max_restarts:
                svc.restarts += 1
                if self.dashboard is not None:
                    self.dashboard.restarted(svc.name)
                svc.history.append(code)
                log.warning("%s exited with code %d: restart %d/%d", svc.name, code, svc.restarts, svc.max_restarts)
                self.gaps.append({"service": svc.name, "exit_code": code, "from": self._scenario_time(), "to": None})
                with self.cond:
                    self.alive.discard(svc.name)
                    if svc.kind == "robot":
                        self.reinject.add(svc.name)
                # A restarted service joins the running clock (the router has no clock).
                self._start(svc, [] if svc.kind == "router" else ["--t0", repr(self._t0)])
                continue
            svc.exit_code = code
            if svc.kind == "robot":
                # A process fault is diagnosed, not fatal: the diagnoser declares the robot silent, then lost,
                # and its followers hold its last pose. Deploy reports for it (it cannot), so the run can end.
                log.error("%s (pid %d) exited with code %d; the run goes on without it (see %s)",
                          svc.name, c.pid, code, where)  # fmt: skip
                self.dead.append((svc.name, code))
                continue
            if svc.kind == "foxglove":  # a viewer's bridge: the run goes on, recorded and diagnosed, without it
                log.error("foxglove bridge (pid %d) exited with code %d; the run goes on (see %s)", c.pid, code, where)
                continue
            if svc.kind == "recorder":
                log.error(
                    "recorder (pid %d) exited with code %d; the run goes on unrecorded (see %s)", c.pid, code, where
                )
                self.lost_services.append((svc.name, code, self._scenario_time()))
                continue
            raise DeployError(self._failed(svc.name, f"(pid {c.pid}) exited with code {code}"))
        self._check_parts()

    def _close_gaps(self) -> None:
        """A restart's gap ends once the service is back; the router's, once every service is back."""
        with self.cond:
            running = {s.name for s in self.services if s.exit_code is None}
            for gap in self.gaps:
                if gap["to"] is not None:
                    continue
                needed = running if gap["service"] == "router" else {gap["service"]}
                if needed <= self.alive:
                    gap["to"] = self._scenario_time()
                    log.warning("%s is back: gap t = %.2f-%.2f s", gap["service"], gap["from"], gap["to"])

    def run(self) -> int:
        from fdi.diagnoser.calibration import calibrate_scenario

        o = self.options
        if o.thresholds is not None:
            thresholds = o.thresholds
        elif not self.here & {"diagnoser", "foxglove"}:
            thresholds = self.run_dir / "thresholds.json"  # nothing started here reads thresholds: none made
        else:
            log.info("calibrating thresholds on fault-free runs (once, before any process starts)")
            thresholds = self.run_dir / "thresholds.json"
            # No Zenoh session is open yet, so forked workers are safe here.
            calibrate_scenario(self.scenario, fork=True).save(thresholds)
        if self.interrupted.is_set():
            log.warning("interrupted during calibration: nothing was started")
            self.write_state("stopped")
            return EXIT_INTERRUPTED
        self.fleet_services = plan(self.scenario, o, self.endpoint, self.fleet, self.run_dir, thresholds)
        self.services = [s for s in self.fleet_services if s.name in self.here]
        if o.secure:
            self.credentials = self._credentials()
            log.info("secure mode: %d Zenoh users, in %s", len(self.credentials), secrets_dir(self.run_dir).resolve())
        timeout = self.scenario.deploy.ready_timeout
        log.info("run %s: router %s, fleet %s", self.run_dir, self.endpoint, self.fleet)
        if len(self.services) < len(self.fleet_services):
            log.info("this fdi up starts %s of the fleet", ", ".join(s.name for s in self.services))
        try:
            if "router" in self.here:
                self._start(self.services[0])
            self._wait_port(timeout)
            with self._open_session() as session:
                subs = [
                    session.declare_subscriber(keys.start(self.fleet), self._on_start),
                    session.liveliness().declare_subscriber(keys.alive_all(self.fleet), self._on_alive, history=True),
                    session.declare_subscriber(keys.diagnosis(self.fleet), self._on_message),
                    session.declare_subscriber(keys.summary(self.fleet), self._on_message),
                    session.declare_subscriber(keys.progress(self.fleet), self._on_message),
                    session.declare_subscriber(keys.report_all(self.fleet), self._on_message),
                ]
                if self._wants_dashboard():
                    self.dashboard = self._dashboard(thresholds)
                    subs.append(session.declare_subscriber(keys.steps_all(self.fleet), self._on_message))
                try:
                    if self.dashboard is None:
                        return self._run_session(session, timeout)
                    with self.dashboard:
                        return self._run_session(session, timeout)
                finally:
                    self.dashboard = None
                    for sub in subs:
                        sub.undeclare()
        except Interrupted:
            log.warning("interrupted during start-up: shutting down")
            return EXIT_INTERRUPTED
        except DeployError as e:
            self.failure = str(e)
            sys.stderr.write(f"fdi up: error: {e}\n")
            self.status = "failed"
            self.shutdown()
            return EXIT_FAILED
        finally:
            self.shutdown()

    def _wants_dashboard(self) -> bool:
        """The live view: progress on, not ``--plain``, and stderr a terminal."""
        return self.options.progress and not self.options.plain and sys.stderr.isatty()

    def _dashboard(self, thresholds: Path) -> Dashboard:
        try:
            bands = load_thresholds(thresholds, self.scenario.ids)
        except ThresholdsError as e:  # the diagnoser will say so too; the view goes on without bands
            log.warning("dashboard without bands: %s", e)
            bands = None
        return Dashboard(self.scenario.ids, self.scenario.duration, bands, self.scenario.diagnoser.sigma)

    def _open_session(self) -> zenoh.Session:
        """Deploy's own session on the router (as ``deploy`` in secure mode)."""
        me = self.credentials.get(DEPLOY_USER)
        conf = client_config(self.endpoint, DEPLOY_USER if me else None, me, self.options.zenoh_config)
        try:
            return open_session(conf)
        except zenoh.ZError as e:
            hint = " (secure mode: are its --secrets the router's?)" if me and "router" not in self.here else ""
            raise DeployError(f"cannot join the router at {self.endpoint}: {error_text(e)}{hint}") from None

    def _credentials(self) -> dict[str, str]:
        """Secure mode: the password of every service of the fleet and deploy's; the router's access control.

        A whole fleet makes them in its run folder's ``secrets/``. The parts of a split
        fleet share ``--secrets DIR``: the first ``fdi up`` makes it (for every service,
        the Foxglove bridge's too), the others read it, and each run folder's
        ``secrets`` links to it (where the router and ``fdi inject`` look).
        """
        folder = secrets_dir(self.run_dir)
        names = [s.name for s in self.fleet_services]
        if self.options.secrets is None:
            creds = make_credentials(names, folder)
        else:
            shared = self.options.secrets.resolve()
            names += [] if "foxglove" in names else ["foxglove"]
            exists = (shared / "users.json").exists()
            creds = _shared_credentials(shared, names) if exists else make_credentials(names, shared)
            folder.symlink_to(shared, target_is_directory=True)
        if "router" in self.here:  # only the router reads it, when it starts
            acl = access_control(self.fleet, self.scenario.ids)
            for viewer in (n for n in names if n == "foxglove"):
                acl = _with_viewer(acl, self.fleet, viewer)
            (folder / "acl.json").write_text(json.dumps(acl, indent=2))
        return creds

    def _start_part(self, session: zenoh.Session, timeout: float) -> None:
        """Start this part's services, each kind once the one before is ready; then the fleet's start.

        The start (the common wall-clock origin) is sent by the part that runs the
        diagnoser, once the whole fleet is there; the other parts wait for it.
        """
        if "router" in self.here:
            self._wait_ready(["router"], timeout)
        else:
            self._refuse_taken(session)
        middle = [s.name for s in self.services if s.kind in ("recorder", "diagnoser", "foxglove")]
        for svc in self.services:
            if svc.name in middle:
                self._start(svc)
        self._wait_ready(middle, timeout)
        robots = [s for s in self.services if s.kind == "robot"]
        for svc in robots:
            self._start(svc)
        self._wait_ready([s.name for s in robots], timeout)
        pids = ", ".join(f"{name} {c.pid}" for name, c in self.children.items())
        log.info("all %d processes ready (%s)", len(self.services), pids)
        self._wait_others()
        if "diagnoser" in self.here:
            self._t0 = time.time() + 0.2
            session.put(keys.start(self.fleet), encode(Start(self._t0, self.options.clock), 0, time.time()))

    def _run_session(self, session: zenoh.Session, timeout: float) -> int:
        self._start_part(session, timeout)
        self.write_state("running")
        limit = self.scenario.wall_limit(self.options.clock, self.options.speed) + 30
        deadline = time.monotonic() + limit
        with self.cond:
            while self.summary is None:
                if self.interrupted.is_set():
                    log.warning("interrupted: shutting down")
                    return EXIT_INTERRUPTED
                if time.monotonic() > deadline:
                    raise DeployError(f"no diagnosis summary within {limit:.0f} s")
                self.cond.release()
                try:
                    self._check_children()
                    self._close_gaps()
                    self._show_progress()
                    self._reinject(session)
                    self._report_dead(session)
                finally:
                    self.cond.acquire()
                self.cond.wait(0.2)
        if self.dashboard is not None:
            self.dashboard.finished()
        elif sys.stderr.isatty() and self.options.progress:
            sys.stderr.write("\n")
        self._await_recording(timeout=10.0)
        self._let_others_leave()
        if self.dead or self.lost_services:
            who = ", ".join(f"{r} (exit {code})" for r, code in self.dead)
            who = ", ".join(filter(None, [who, *(f"{n} (exit {code})" for n, code, _ in self.lost_services)]))
            sys.stderr.write(f"fdi up: error: the run went on without {who}; see the diagnosis\n")
            return EXIT_FAILED
        if self.summary.get("complete") is False:
            sys.stderr.write(f"fdi up: error: the run did not complete: {self.summary.get('incomplete_reason')}\n")
            return EXIT_FAILED
        return EXIT_OK

    def final_summary(self) -> dict[str, Any] | None:
        """The diagnoser's summary with what only the supervisor knows, written to ``summary.json``.

        Adds ``run_dir``, ``services`` (pid, exit code and restarts of each) and
        ``recorded`` (the recorder's count per key). None if no summary came.
        """
        if self.summary is None:
            self._write_fallback_summary()
            return None
        summary = dict(self.summary)
        summary["run_dir"] = str(self.run_dir)
        summary["services"] = {
            s.name: {
                "pid": self.children[s.name].pid if s.name in self.children else None,
                "exit_code": s.exit_code,
                "restarts": s.restarts,
            }
            for s in self.services
        }
        summary["recorded"] = self.recorder_report.get("counts", {})
        # The rejections of every process: the diagnoser's and the robots' (in its summary), the recorder's, deploy's.
        by = dict(summary.get("rejected_by", {}))
        by["recorder"] = dict(self.recorder_report.get("rejected", {}))
        by["deploy"] = self.rejects.counts()
        summary["rejected_by"] = by
        summary["gaps"] = [dict(g) for g in self.gaps]
        died = [f"{r} exited with code {code}" for r, code in self.dead]
        died += [f"{name} exited with code {code} at t = {t:g} s" for name, code, t in self.lost_services]
        if died:
            summary["complete"] = False
            summary["incomplete_reason"] = "; ".join(filter(None, [summary.get("incomplete_reason"), *died]))
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        return summary

    def _write_fallback_summary(self) -> None:
        """No diagnoser summary came (it or the router died for good): write what deploy itself knows."""
        if not self._t0 or self.failure is None:
            return
        summary = {
            "complete": False,
            "incomplete_reason": "; ".join(
                [f"{self.failure}; no diagnosis summary"]
                + [f"{name} exited with code {code} at t = {t:g} s" for name, code, t in self.lost_services]
            ),
            "scenario": self.scenario.name,
            "robots": list(self.scenario.ids),
            "events": [event_dict(e) for e in self.events],
            "alarms_seen": self.alarms,
            "gaps": [dict(g) for g in self.gaps],
            "services": {s.name: {"exit_code": s.exit_code, "restarts": s.restarts} for s in self.services},
            "run_dir": str(self.run_dir),
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    def _report_dead(self, session: zenoh.Session) -> None:
        """Publish, for each robot that died, the report it could not send: nothing more will come."""
        for robot, code in self.dead:
            if robot in self._dead_reported:
                continue
            self._dead_reported.add(robot)
            # Ground truth: the robot crashed about now (to within the 0.2 s this loop polls).
            t = self._scenario_time()
            truth = Report(robot, {"injected": Fault(robot, "crash", start=t).as_dict()})
            session.put(keys.report(self.fleet, robot), encode(truth, 0, time.time()))
            data = {"sent": {}, "residuals": 0, "edges": {}, "timing": {}, "rejected": {}, "crashed": True,
                    "killed": code, "by": "deploy"}  # fmt: skip
            session.put(keys.report(self.fleet, robot), encode(Report(robot, data), 0, time.time()))

    def _reinject(self, session: zenoh.Session) -> None:
        """Send a restarted robot, once it is ready again, the faults injected into it at run time."""
        with self.cond:
            ready = {r for r in self.reinject if r in self.alive}
            self.reinject -= ready
            todo = [(r, f) for r in sorted(ready) for f in self.injected.get(r, [])]
        for robot, fault in todo:
            log.warning("re-injecting %s into restarted %s", fault, robot)
            session.put(keys.command(self.fleet, robot), encode(Command(robot, "inject", fault), 0, time.time()))

    def _await_recording(self, timeout: float) -> None:
        """Let the recorder catch up with every message the robots reported sending."""
        assert self.summary is not None
        if any(name == "recorder" for name, _, _ in self.lost_services):
            return
        if self.gaps:  # what was sent during a gap never reached the recorder: wait only for what is on its way
            timeout = min(timeout, 2.0)
        sent = sum(int(counts.get("steps", 0)) for counts in self.summary.get("messages", {}).values())
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                counts = self.recorder_report.get("counts", {})
                got = sum(int(n) for k, n in counts.items() if k.rsplit("/", 1)[-1] == "steps")
                if got >= sent or time.monotonic() > deadline:
                    if got < sent:
                        log.warning("recorder has %d of %d robot messages after %g s", got, sent, timeout)
                    return
                self.cond.wait(0.2)

    def shutdown(self) -> None:
        """Stop everything: robots and diagnoser, then the recorder (file finished), then the router."""
        if self._shut:
            return
        self._shut = True
        by_kind = {
            k: [self.children[s.name] for s in self.services if s.kind == k and s.name in self.children] for k in KINDS
        }
        processes.stop_all(by_kind["robot"] + by_kind["diagnoser"] + by_kind["foxglove"])
        processes.stop_all(by_kind["recorder"], timeouts=(15.0, 5.0, 2.0))
        processes.stop_all(by_kind["router"])
        for svc in self.services:
            child = self.children.get(svc.name)
            if child is not None and svc.exit_code is None:
                svc.exit_code = child.poll()
        self.write_state("failed" if self.status == "failed" else "stopped")


def _with_viewer(acl: dict[str, Any], fleet: str, name: str) -> dict[str, Any]:
    """``acl`` (:func:`access_control`) with one more user that may only read: the Foxglove bridge.

    It joins the policy that subscribes and receives, and may declare its own
    liveliness token (its readiness); it may publish nothing.
    """
    rule = f"{name}-alive"
    acl["rules"].append(
        {"id": rule, "messages": ["liveliness_token"], "flows": ["ingress"], "permission": "allow",
         "key_exprs": [keys.liveliness(fleet, name)]}
    )  # fmt: skip
    reading = next(p for p in acl["policies"] if "read" in p["rules"])
    reading["subjects"].append(name)
    acl["policies"].append({"rules": [rule], "subjects": [name]})
    acl["subjects"].append({"id": name, "usernames": [name]})
    return acl


def _shared_credentials(folder: Path, names: list[str]) -> dict[str, str]:
    """The passwords another part of the fleet made in ``folder``; every service of this fleet must have one."""
    try:
        creds = load_credentials(folder)
    except (OSError, ValueError) as e:
        raise UserError(f"--secrets: {folder / 'users.json'}: cannot read it: {e}") from None
    missing = [n for n in [*names, DEPLOY_USER] if n not in creds]
    if missing:
        raise UserError(
            f"--secrets: {folder / 'users.json'} has no password for {', '.join(missing)}: made for another "
            "fleet? Give every part a copy of the same folder, or remove it to make a new one"
        )
    return creds


def up(scenario: Scenario, options: UpOptions) -> tuple[int, Deployment]:
    """Run one deployment in the foreground; Ctrl-C (or SIGTERM) shuts it down cleanly."""
    dep = Deployment(scenario, options)

    def on_signal(signum: int, frame: object) -> None:
        if dep.interrupted.is_set():
            # A second Ctrl-C: the user will not wait for the graceful path.
            sys.stderr.write("fdi up: second interrupt, killing every service\n")
            for child in dep.children.values():
                processes.kill_group(child)
            return
        dep.interrupted.set()
        with dep.cond:
            dep.cond.notify_all()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = dep.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    return code, dep
