"""``fdi up``: a compose-like deployment of one scenario as separate OS processes.

Order of start: the router (a zenoh-python session in router mode), the recorder
and the diagnoser, then one process per robot. Each is its own process group with
its log under ``runs/<name>-<timestamp>/logs/``. Readiness is each process's Zenoh
liveliness token (declared after its subscriptions). Then one ``start`` message
with a common wall-clock origin, progress until the diagnoser's summary, and a
shutdown in reverse order (SIGINT, SIGTERM, SIGKILL), the recorder last but the
router so the recording is finished.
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
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import zenoh

from deploy import processes
from deploy.processes import Child
from fdi.scenario import Scenario
from protocol import keys
from protocol.codec import ProtocolError, decode, encode
from protocol.messages import Command, Event, Progress, Report, Start, Summary
from protocol.transport import client_config, endpoint_address, free_endpoint, open_session

log = logging.getLogger("fdi.up")

STATE_FILE = "state.json"
#: Exit codes of ``fdi up``.
EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130


class DeployError(RuntimeError):
    """A service failed to start, to become ready, or died beyond its restart policy."""


class Interrupted(Exception):
    """Ctrl-C or SIGTERM arrived: shut down cleanly, exit 130."""


@dataclass(frozen=True, slots=True)
class UpOptions:
    """What ``fdi up`` was asked for, passed on to every service."""

    scenario_path: Path
    seed: int | None = None
    fault_on: str | None = None
    no_faults: bool = False
    clock: str = "realtime"
    speed: float = 1.0
    thresholds: Path | None = None
    runs_dir: Path = Path("runs")
    run_dir: Path | None = None
    progress: bool = True

    def scenario_args(self) -> list[str]:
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
    """One process of the deployment, as started and restarted."""

    name: str
    kind: str  # router | recorder | diagnoser | robot
    argv: list[str]
    restart: str = "no"
    max_restarts: int = 0
    child: Child | None = None
    restarts: int = 0
    exit_code: int | None = None
    history: list[int] = field(default_factory=list)


def new_run_dir(runs_dir: Path, name: str) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = runs_dir / f"{name}-{stamp}"
    path, i = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{i}")
        i += 1
    (path / "logs").mkdir(parents=True)
    latest = runs_dir / "latest"
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink()
        latest.symlink_to(path.name)
    except OSError:
        pass
    return path


def fleet_name(scenario: Scenario, run_dir: Path) -> str:
    """A fleet name unique to the run, so two deployments never share keys."""
    safe = "".join(c if c.isalnum() or c in "-_" else "-" for c in scenario.name)
    return f"{safe}-{run_dir.name.rsplit('-', 1)[-1]}-{os.getpid()}"


class Deployment:
    """Starts, watches and stops every service of one run."""

    def __init__(self, scenario: Scenario, options: UpOptions) -> None:
        self.scenario = scenario
        self.options = options
        self.run_dir = options.run_dir or new_run_dir(options.runs_dir, scenario.name)
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.fleet = fleet_name(scenario, self.run_dir)
        self.endpoint = free_endpoint()
        self.services: list[Service] = []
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
        self._shut = False
        self._t0 = 0.0

    # ------------------------------------------------------------------ services

    def _fdi(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "fdi.cli", *args]

    def plan(self, thresholds: Path) -> list[Service]:
        o = self.options
        common = ["--router", self.endpoint, "--fleet", self.fleet]
        clock = ["--clock", o.clock, "--speed", f"{o.speed:g}"]
        restart = self.scenario.deploy.restart if o.clock == "realtime" else "no"
        out = [
            Service("router", "router", self._fdi("router", "--listen", self.endpoint, "--fleet", self.fleet)),
            Service(
                "recorder",
                "recorder",
                self._fdi("recorder", *o.scenario_args(), *common, "-o", str(self.run_dir / "recording.mcap")),
            ),
            Service(
                "diagnoser",
                "diagnoser",
                self._fdi(
                    "diagnoser",
                    *o.scenario_args(),
                    *common,
                    *clock,
                    "--thresholds",
                    str(thresholds),
                    "-o",
                    str(self.run_dir / "summary.json"),
                ),
            ),
        ]
        for rid in self.scenario.ids:
            out.append(
                Service(
                    rid,
                    "robot",
                    self._fdi("agent", *o.scenario_args(), *common, *clock, "--robot", rid),
                    restart=restart,
                    max_restarts=self.scenario.deploy.max_restarts,
                )
            )
        return out

    def _start(self, svc: Service, extra: list[str] | None = None) -> None:
        argv = svc.argv + (extra or [])
        svc.child = processes.start(svc.name, argv, self.run_dir / "logs" / f"{svc.name}.log", cwd=os.getcwd())
        self.write_state()

    def write_state(self, status: str | None = None) -> None:
        """Rewrite ``state.json``: ``starting``, ``running``, then ``stopped`` or ``failed``."""
        if status is not None:
            self.status = status
        status = self.status
        state = {
            "status": status,
            "supervisor_pid": os.getpid(),
            "scenario": str(self.options.scenario_path),
            "fleet": self.fleet,
            "router": self.endpoint,
            "run_dir": str(self.run_dir),
            "clock": self.options.clock,
            "speed": self.options.speed,
            "services": [
                {
                    "name": s.name,
                    "kind": s.kind,
                    "pid": s.child.pid if s.child else None,
                    "running": bool(s.child and s.child.alive()),
                    "exit_code": s.child.poll() if s.child else None,
                    "restarts": s.restarts,
                    "log": f"logs/{s.name}.log",
                    "command": shlex.join(s.argv),
                }
                for s in self.services
            ],
        }
        tmp = self.run_dir / (STATE_FILE + ".tmp")
        tmp.write_text(json.dumps(state, indent=2) + "\n")
        tmp.replace(self.run_dir / STATE_FILE)

    # ------------------------------------------------------------------ readiness

    def _wait_port(self, timeout: float) -> None:
        host, port = endpoint_address(self.endpoint)
        deadline = time.monotonic() + timeout
        router = self.services[0]
        while True:
            if self.interrupted.is_set():
                raise Interrupted
            if router.child is not None and router.child.poll() is not None:
                raise DeployError(
                    f"router exited with code {router.child.poll()} before listening; "
                    f"see {self.run_dir / 'logs' / 'router.log'}"
                )
            try:
                with socket.create_connection((host, port), timeout=0.2):
                    return
            except OSError:
                if time.monotonic() > deadline:
                    raise DeployError(f"router did not listen on {self.endpoint} within {timeout:g} s") from None
                time.sleep(0.05)  # a TCP connect probe: the router has no other way to say it listens

    def _wait_ready(self, names: list[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not set(names) <= self.alive:
                if self.interrupted.is_set():
                    raise Interrupted
                for s in self.services:
                    if s.name in names and s.child is not None and s.child.poll() is not None:
                        raise DeployError(
                            f"{s.name} exited with code {s.child.poll()} before it was ready; "
                            f"see {self.run_dir / 'logs' / (s.name + '.log')}"
                        )
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = sorted(set(names) - self.alive)
                    raise DeployError(
                        f"not ready within {timeout:g} s: {', '.join(missing)} (logs in {self.run_dir / 'logs'})"
                    )
                self.cond.wait(min(left, 0.2))

    # ------------------------------------------------------------------ Zenoh callbacks

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            self.cond.notify_all()

    def _on_message(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes()).msg
        except ProtocolError:
            return
        with self.cond:
            if isinstance(msg, Summary):
                self.summary = dict(msg.data)
            elif isinstance(msg, Report) and msg.service == "recorder":
                self.recorder_report = dict(msg.data)
            elif isinstance(msg, Report) and isinstance(fault := msg.data.get("injected"), dict):
                self.injected.setdefault(msg.service, []).append(dict(fault))
            elif isinstance(msg, Progress):
                self.progress[msg.service] = msg.t
                self.late_ticks[msg.service] = msg.late
            elif isinstance(msg, Event):
                if msg.kind == "alarm":
                    self.alarms += 1
                else:
                    self.events.append(msg)
                    self._print_event(msg)
            self.cond.notify_all()

    def _print_event(self, e: Event) -> None:
        who = e.robot or "{" + ", ".join(e.candidates) + "}"
        sys.stderr.write(
            f"\r\x1b[K[t = {e.t:7.3f} s] {e.kind} {who}\n"
            if sys.stderr.isatty()
            else f"[t = {e.t:7.3f} s] {e.kind} {who}\n"
        )

    def _show_progress(self) -> None:
        if not self.options.progress or not self.progress:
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

    def _check_children(self) -> None:
        for svc in self.services:
            c = svc.child
            if c is None or c.poll() is None:
                continue
            code = c.poll()
            assert code is not None
            if svc.kind == "robot" and code == 0:
                continue
            if svc.kind == "robot" and code == 70:  # agents.process.CRASH_EXIT: the injected crash
                if svc.exit_code is None:
                    log.warning("%s crashed as injected (exit 70)", svc.name)
                    svc.exit_code = code
                continue
            if svc.exit_code is not None:
                continue
            if svc.restart == "on-failure" and svc.restarts < svc.max_restarts:
                svc.restarts += 1
                svc.history.append(code)
                log.warning("%s exited with code %d: restart %d/%d", svc.name, code, svc.restarts, svc.max_restarts)
                self._start(svc, ["--t0", repr(self._t0)])
                with self.cond:
                    self.alive.discard(svc.name)
                    self.reinject.add(svc.name)
                continue
            svc.exit_code = code
            raise DeployError(
                f"{svc.name} (pid {c.pid}) exited with code {code}; see {self.run_dir / 'logs' / (svc.name + '.log')}"
            )

    def run(self) -> int:
        from fdi.calibration import calibrate_scenario

        o = self.options
        if o.thresholds is not None:
            thresholds = o.thresholds
        else:
            log.info("calibrating thresholds on fault-free runs (once, before any process starts)")
            thresholds = self.run_dir / "thresholds.json"
            # No Zenoh session is open yet, so forked workers are safe here.
            calibrate_scenario(self.scenario, fork=True).save(thresholds)
        if self.interrupted.is_set():
            log.warning("interrupted during calibration: nothing was started")
            self.write_state("stopped")
            return EXIT_INTERRUPTED
        self.services = self.plan(thresholds)
        timeout = self.scenario.deploy.ready_timeout
        log.info("run %s: router %s, fleet %s", self.run_dir, self.endpoint, self.fleet)
        try:
            self._start(self.services[0])
            self._wait_port(timeout)
            with open_session(client_config(self.endpoint)) as session:
                subs = [
                    session.liveliness().declare_subscriber(keys.alive_all(self.fleet), self._on_alive, history=True),
                    session.declare_subscriber(keys.diagnosis(self.fleet), self._on_message),
                    session.declare_subscriber(keys.summary(self.fleet), self._on_message),
                    session.declare_subscriber(keys.progress(self.fleet), self._on_message),
                    session.declare_subscriber(keys.report_all(self.fleet), self._on_message),
                ]
                try:
                    return self._run_session(session, timeout)
                finally:
                    for sub in subs:
                        sub.undeclare()
        except Interrupted:
            log.warning("interrupted during start-up: shutting down")
            return EXIT_INTERRUPTED
        except DeployError as e:
            sys.stderr.write(f"fdi up: error: {e}\n")
            self.status = "failed"
            self.shutdown()
            return EXIT_FAILED
        finally:
            self.shutdown()

    def _run_session(self, session: zenoh.Session, timeout: float) -> int:
        self._wait_ready(["router"], timeout)
        for svc in self.services[1:3]:
            self._start(svc)
        self._wait_ready(["recorder", "diagnoser"], timeout)
        robots = [s for s in self.services if s.kind == "robot"]
        for svc in robots:
            self._start(svc)
        self._wait_ready([s.name for s in robots], timeout)
        pids = ", ".join(f"{s.name} {s.child.pid}" for s in self.services if s.child)
        log.info("all %d processes ready (%s)", len(self.services), pids)
        self._t0 = time.time() + 0.2
        session.put(keys.start(self.fleet), encode(Start(self._t0, self.options.clock), 0, time.time()))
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
                    self._show_progress()
                    self._reinject(session)
                finally:
                    self.cond.acquire()
                self.cond.wait(0.2)
        if sys.stderr.isatty() and self.options.progress:
            sys.stderr.write("\n")
        self._await_recording(timeout=10.0)
        if self.summary.get("complete") is False:
            sys.stderr.write(f"fdi up: error: the run did not complete: {self.summary.get('incomplete_reason')}\n")
            return EXIT_FAILED
        return EXIT_OK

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
        sent = sum(int(n) for counts in self.summary.get("messages", {}).values() for n in counts.values())
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                counts = self.recorder_report.get("counts", {})
                got = sum(int(n) for k, n in counts.items() if k.rsplit("/", 1)[-1] in ("truth", "state", "residual"))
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
            k: [s.child for s in self.services if s.kind == k and s.child]
            for k in ("robot", "diagnoser", "recorder", "router")
        }
        processes.stop_all([c for c in by_kind["robot"] + by_kind["diagnoser"] if c])
        processes.stop_all([c for c in by_kind["recorder"] if c], timeouts=(15.0, 5.0, 2.0))
        processes.stop_all([c for c in by_kind["router"] if c])
        for svc in self.services:
            if svc.child is not None and svc.exit_code is None:
                svc.exit_code = svc.child.poll()
        self.write_state("failed" if self.status == "failed" else "stopped")


def up(scenario: Scenario, options: UpOptions) -> tuple[int, Deployment]:
    """Run one deployment in the foreground; Ctrl-C (or SIGTERM) shuts it down cleanly."""
    dep = Deployment(scenario, options)

    def on_signal(signum: int, frame: object) -> None:
        if dep.interrupted.is_set():
            # A second Ctrl-C: the user will not wait for the graceful path.
            sys.stderr.write("fdi up: second interrupt, killing every service\n")
            for svc in dep.services:
                if svc.child is not None:
                    processes.kill_group(svc.child)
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
