"""``fdi ps``, ``fdi logs``, ``fdi down`` and ``fdi inject``: talking to a running deployment.

A deployment is found through its run folder's ``state.json`` (``runs/latest`` by
default), which the supervisor rewrites whenever a service starts or stops.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fdi.deploy.processes import pid_alive, wait_pid_exit
from fdi.deploy.state import STATE_FILE, read_state, write_state
from fdi.errors import ControlError


def find_run(run: str | None, runs_dir: Path = Path("runs")) -> Path:
    """The run folder named ``run`` (a path or a name under ``runs_dir``), or the latest one."""
    if run:
        p = Path(run)
        if not p.exists():
            p = runs_dir / run
    else:
        p = runs_dir / "latest"
    if not (p / STATE_FILE).exists():
        where = p if run else f"{runs_dir}/latest"
        raise ControlError(f"no deployment at {where} (no {STATE_FILE}); start one with `fdi up -d SCENARIO`")
    return p.resolve()


def ps(run_dir: Path) -> str:
    """A table of the run's services."""
    st = read_state(run_dir)
    sup = st["supervisor_pid"]
    sup_state = "running" if pid_alive(sup) else "gone"
    lines = [
        f"run {run_dir}  ({st['status']}, supervisor pid {sup} {sup_state}, router {st['router']}, "
        f"clock {st['clock']})",
        f"{'SERVICE':<12}{'KIND':<11}{'PID':>8}  {'STATUS':<14}{'RESTARTS':>8}  LOG",
    ]
    for s in st["services"]:
        pid = s["pid"]
        if pid is None:
            status = "not started"
        elif pid_alive(pid):
            status = "running"
        else:
            status = f"exited ({s['exit_code']})" if s["exit_code"] is not None else "exited"
        robots = s.get("robots") or []
        runs = f"  robots {robots[0]}..{robots[-1]} ({len(robots)})" if robots else ""
        lines.append(f"{s['name']:<12}{s['kind']:<11}{pid or '-':>8}  {status:<14}{s['restarts']:>8}  {s['log']}{runs}")
    return "\n".join(lines)


def _log_names(run_dir: Path, service: str | None) -> list[str]:
    """The services whose logs ``fdi logs [SERVICE]`` shows: ``service``, or deploy and every service."""
    services = read_state(run_dir)["services"]
    names = [s["name"] for s in services]
    extra = ["deploy"] if (run_dir / "logs" / "deploy.log").exists() else []
    host = next((s["name"] for s in services if service in s.get("robots", ())), None)
    if host is not None:  # a robot of a host logs in its host's log
        return [host]
    if service is not None and service not in names + extra:
        raise ControlError(f"unknown service {service!r}; this run has {', '.join(names + extra)}")
    return [service] if service else extra + names


def logs(run_dir: Path, service: str | None, tail: int | None = None) -> str:
    """The log of one service, or of all of them prefixed by service name."""
    out: list[str] = []
    for name in _log_names(run_dir, service):
        path = run_dir / "logs" / f"{name}.log"
        text = path.read_text(errors="replace").splitlines() if path.exists() else []
        if tail is not None:
            text = text[-tail:]
        out.extend(line if service else f"{name:<10}| {line}" for line in text)
    return "\n".join(out)


def follow(run_dir: Path, service: str | None, tail: int | None = 10, poll_s: float = 0.2) -> Iterator[str]:
    """``fdi logs -f``: the last ``tail`` lines, then every line written, until the run has stopped.

    Like ``tail -f`` on one service's log (or on all of them, prefixed by service). Each
    file is read from where the last read ended, so no line is lost or repeated; once
    ``state.json`` says the run stopped or failed, what is left is read and the
    iteration ends.
    """
    names = _log_names(run_dir, service)
    offsets = dict.fromkeys(names, 0)
    partial = dict.fromkeys(names, "")
    first = True
    while True:
        ended = read_state(run_dir).get("status") in ("stopped", "failed")
        out: list[str] = []  # a pass's lines, yielded after it: the tail is of what was there when it began
        for n in names:
            path = run_dir / "logs" / f"{n}.log"
            if not path.exists() or path.stat().st_size <= offsets[n]:
                continue
            with open(path, "rb") as f:
                f.seek(offsets[n])
                chunk = f.read()
            offsets[n] += len(chunk)
            *lines, partial[n] = (partial[n] + chunk.decode(errors="replace")).split("\n")
            if first and tail is not None:
                lines = lines[-tail:] if tail > 0 else []
            out.extend(line if service else f"{n:<10}| {line}" for line in lines)
        yield from out
        first = False
        if ended:
            for n, rest in partial.items():
                if rest:
                    yield rest if service else f"{n:<10}| {rest}"
            return
        time.sleep(poll_s)


def _supervisor_alive(pid: int) -> bool:
    """Whether ``pid`` is alive *and* still an ``fdi up`` supervisor (pids get reused)."""
    if not pid_alive(pid):
        return False
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return b"fdi.cli" in cmdline and b"up" in cmdline


def _our_service(pid: int, fleet: str) -> bool:
    """Whether ``pid`` is alive *and* still a service of ``fleet`` (not a reused pid)."""
    if not pid_alive(pid):
        return False
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return b"fdi.cli" in cmdline and fleet.encode() in cmdline


def _stop_orphans(st: dict[str, object], grace: float = 10.0) -> list[str]:
    """SIGTERM the process group of every service of the run still alive, SIGKILL it after ``grace``."""
    fleet = str(st["fleet"])
    alive: list[tuple[str, int]] = []
    for s in st["services"]:  # type: ignore[attr-defined]
        if s.get("pid") and _our_service(int(s["pid"]), fleet):
            alive.append((str(s["name"]), int(s["pid"])))
    for _, pid in alive:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for _, pid in alive:
        if not wait_pid_exit(pid, max(0.0, deadline - time.monotonic())):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(pid, signal.SIGKILL)
            wait_pid_exit(pid, 5.0)
    return [name for name, _ in alive]


def down(run_dir: Path, timeout: float = 90.0) -> str:
    """Ask the supervisor to shut the run down (SIGINT) and wait until it has.

    If the supervisor is gone (killed), stop the services ``state.json`` lists
    that are still running, and mark the run stopped.
    """
    st = read_state(run_dir)
    pid = int(st["supervisor_pid"])
    if not _supervisor_alive(pid):
        stopped = _stop_orphans(st)
        if st["status"] == "running":
            st["status"] = "stopped"
            write_state(run_dir, st)
        if stopped:
            return f"run {run_dir}: supervisor pid {pid} was gone; stopped {', '.join(stopped)}"
        return f"run {run_dir} is not running (status {st['status']})"
    os.kill(pid, signal.SIGINT)
    if not wait_pid_exit(pid, timeout):
        os.kill(pid, signal.SIGTERM)
        raise ControlError(f"supervisor pid {pid} still running after {timeout:g} s; sent SIGTERM")
    return f"run {run_dir} stopped (status {read_state(run_dir)['status']})"


def inject(run_dir: Path, robot: str, fault: dict[str, object], action: str = "inject") -> str:
    """Send a fault command to one robot of a running deployment over its command key."""
    import zenoh

    from fdi.base.fault import LINK_KINDS
    from fdi.base.loader import parse_fault
    from fdi.errors import ScenarioError
    from fdi.protocol import keys
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Command

    st = read_state(run_dir)
    if st["status"] != "running" or not _supervisor_alive(int(st["supervisor_pid"])):
        raise ControlError(f"run {run_dir} is not running (status {st['status']})")
    robots = [s["name"] for s in st["services"] if s["kind"] == "robot"]
    if robot not in robots:
        raise ControlError(f"unknown robot {robot!r}; the fleet is {', '.join(robots)}")
    if action == "inject":
        # Validate here, so a bad fault is an error for the user, not a line in the robot's log. A link
        # fault goes to the edge's receiving end, ROBOT, and must be an edge of the run's graph.
        named = {"to" if fault.get("kind") in LINK_KINDS else "robot": robot}
        try:
            parse_fault(named | {"start": 0.0, **fault}, tuple(robots), "fdi inject", _edges(st))
        except ScenarioError as e:
            raise ControlError(str(e).replace("fault.", "--", 1)) from None
    try:
        with run_session(st) as session:
            pub = session.declare_publisher(
                keys.command(st["fleet"], robot), congestion_control=zenoh.CongestionControl.BLOCK
            )
            pub.put(encode(Command(robot, action, fault), 0, time.time()))  # type: ignore[arg-type]
            pub.undeclare()
    except zenoh.ZError as e:
        raise ControlError(f"cannot reach the deployment's router {st['router']}: {e}") from e
    return f"sent {action} {fault} to {robot} on {keys.command(st['fleet'], robot)}"


def _edges(st: dict[str, Any]) -> frozenset[tuple[str, str]] | None:
    """The edges of a running deployment's graph, from its scenario file (None if it cannot be read)."""
    from fdi.base.loader import load
    from fdi.errors import ScenarioError

    try:
        scenario = load(st["scenario"])
    except (KeyError, OSError, ScenarioError):
        return None
    return frozenset(scenario.edges)


def run_session(st: dict[str, Any]) -> Any:
    """A Zenoh session on a running deployment's router (``st``: its ``state.json``), as deploy in secure mode."""
    from fdi.protocol.transport import client_config, open_session

    user = password = None
    if st.get("secure"):  # deploy's own credentials, readable only by the user who started the run
        from fdi.deploy.plan import secrets_dir
        from fdi.protocol.security import DEPLOY_USER, load_credentials

        user, password = DEPLOY_USER, load_credentials(secrets_dir(Path(st["run_dir"])))[DEPLOY_USER]
    return open_session(client_config(st["router"], user, password))
