"""The one subprocess helper, for deploy and for tests.

Every child gets its own process group (``start_new_session``) so it and anything
it starts can be signalled together; stopping escalates SIGINT -> SIGTERM ->
SIGKILL with timeouts, and a child is always reaped: never an orphan.
"""

from __future__ import annotations

import logging
import os
import re
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from fdi.base.service import PARENT_ENV

log = logging.getLogger(__name__)


@dataclass(slots=True)
class Child:
    """A started process and where its output goes."""

    name: str
    argv: tuple[str, ...]
    popen: subprocess.Popen[bytes]
    log_path: Path | None = None
    started: float = field(default_factory=time.monotonic)
    restarts: int = 0

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def alive(self) -> bool:
        return self.popen.poll() is None


def start(
    name: str,
    argv: Sequence[str],
    log_path: Path | None = None,
    env: dict[str, str] | None = None,
    cwd: str | Path | None = None,
) -> Child:
    """Start ``argv`` in a new process group, stdout and stderr to ``log_path``."""
    out: IO[bytes] | int
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        out = open(log_path, "ab")  # noqa: SIM115 - the child owns it; closed below after fork
    else:
        out = subprocess.DEVNULL
    full_env = dict(os.environ)
    full_env.setdefault("PYTHONUNBUFFERED", "1")
    full_env[PARENT_ENV] = str(os.getpid())  # the service stops if this process dies (no orphans)
    if env:
        full_env.update(env)
    try:
        popen = subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env=full_env,
            cwd=cwd,
        )
    finally:
        if not isinstance(out, int):
            out.close()
    log.debug("started %s (pid %d): %s", name, popen.pid, " ".join(argv))
    return Child(name, tuple(argv), popen, log_path)


def _signal_group(child: Child, sig: signal.Signals) -> None:
    try:
        os.killpg(child.pid, sig)
    except ProcessLookupError:
        pass
    except PermissionError:  # the group is gone and the id reused: signal only our child
        child.popen.send_signal(sig)


def kill_group(child: Child) -> None:
    """SIGKILL the child's whole process group at once (no grace)."""
    _signal_group(child, signal.SIGKILL)


def stop(child: Child, timeouts: tuple[float, float, float] = (5.0, 3.0, 2.0)) -> int | None:
    """Stop a child and its group: SIGINT, then SIGTERM, then SIGKILL; return its exit code."""
    for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts, strict=True):
        if child.poll() is not None:
            break
        _signal_group(child, sig)
        try:
            child.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("%s (pid %d) ignored %s", child.name, child.pid, sig.name)
    # Whatever the leader did, leave nothing of its group behind.
    _signal_group(child, signal.SIGKILL)
    return child.poll()


def stop_all(children: Sequence[Child], timeouts: tuple[float, float, float] = (5.0, 3.0, 2.0)) -> None:
    """Stop several children at once: each escalation step is applied to all before waiting."""
    for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts, strict=True):
        running = [c for c in children if c.poll() is None]
        if not running:
            break
        for c in running:
            _signal_group(c, sig)
        deadline = time.monotonic() + timeout
        for c in running:
            try:
                c.popen.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("%s (pid %d) ignored %s", c.name, c.pid, sig.name)
    for c in children:
        _signal_group(c, signal.SIGKILL)
        c.poll()


def wait_pid_exit(pid: int, timeout: float) -> bool:
    """Wait until process ``pid`` (not necessarily our child) has exited; False on timeout.

    Uses a pidfd, which becomes readable when the process exits: no polling loop.
    """
    import select

    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    try:
        poller = select.poll()
        poller.register(fd, select.POLLIN)
        return bool(poller.poll(timeout * 1000.0))
    finally:
        os.close(fd)


def group_alive(pgid: int) -> bool:
    """Whether any process of group ``pgid`` still exists."""
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


_EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Interrupt): ")


def cause(log_path: Path, tail_bytes: int = 16_384) -> str | None:
    """Why a service failed, in one line from the end of its log, or None if it does not say (:func:`cause_in`)."""
    try:
        with open(log_path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - tail_bytes))
            return cause_in(f.read().decode(errors="replace"))
    except OSError:
        return None


def cause_in(text: str) -> str | None:
    """Why a process failed, in one line of its output, or None if it does not say.

    The last ``fdi: error: ...`` or ``fdi up: error: ...`` line (what ``fdi`` prints for
    errors it understands), else the last line of a traceback (``SomethingError: ...``).
    """
    lines = text.splitlines()
    for line in reversed(lines):
        for prefix in ("fdi: error: ", "fdi up: error: "):
            if line.startswith(prefix):
                return line.removeprefix(prefix).strip()
    for line in reversed(lines):
        if _EXCEPTION_LINE.match(line):
            return line.strip()
    return None


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # A zombie still answers kill(0); read its state.
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except OSError:
        return False
    return state != "Z"
