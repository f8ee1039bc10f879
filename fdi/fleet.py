"""A live deployment from Python: ``with fdi.up(scenario) as fleet:`` starts it, the block drives it, the end stops it.

The fleet runs as ``fdi up -d`` does: a supervisor process of its own (with the
router, the robots, the diagnoser and the recorder it starts), so the caller's
process (a notebook's kernel) only holds a Zenoh session on the fleet's router. The
session hears the start, progress and the diagnosis from the moment the fleet runs;
:meth:`Fleet.events` yields them, from the first, as they come. Leaving the block
stops the fleet (as ``fdi down``) whatever happened inside it, and waits until every
process it started is gone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import queue
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from fdi.base.scenario import Scenario
from fdi.results import Diagnosis

__all__ = ["Fleet", "up"]

#: Seconds after the warm-up that a fault injected "now" starts at the earliest (the warm-up is not judged).
AFTER_WARMUP_S = 1.0


class Fleet:
    """A running deployment, as :func:`up` yields it.

    Attributes
    ----------
    run_dir : the run folder (``state.json``, ``logs/``, then ``recording.mcap`` and ``summary.json``).
    scenario : the scenario it runs.
    """

    def __init__(self, run_dir: Path, scenario: Scenario) -> None:
        from fdi.deploy.state import read_state
        from fdi.protocol import keys
        from fdi.protocol.security import DEPLOY_USER, load_credentials
        from fdi.protocol.transport import client_config, open_session

        self.run_dir = run_dir
        self.scenario = scenario
        self._state = read_state(run_dir)
        from fdi.protocol.codec import RejectCounter
        from fdi.protocol.meaning import FRESH_S, RunBounds

        self._events: queue.Queue[dict[str, Any] | None] = queue.Queue()
        #: What arrives is checked by form and meaning, as every fdi process checks it; refusals are counted.
        self.rejects = RejectCounter()
        self._bounds = RunBounds(scenario.te, scenario.steps, FRESH_S)
        self._lock = threading.Lock()
        self._t0 = 0.0
        self._t = 0.0
        user = password = None
        if self._state.get("secure"):  # deploy's credentials, readable only by the user who started the run
            user, password = DEPLOY_USER, load_credentials(run_dir / "secrets")[DEPLOY_USER]
        self._session = open_session(client_config(self._state["router"], user, password))
        fleet = self._state["fleet"]
        self._subs: list[Any] = [
            self._session.declare_subscriber(keys.start(fleet), self._on_message),
            self._session.declare_subscriber(keys.progress(fleet), self._on_message),
            self._session.declare_subscriber(keys.diagnosis(fleet), self._on_message),
            self._session.declare_subscriber(keys.summary(fleet), self._on_message),
        ]

    # ------------------------------------------------------------------ what the bus says

    def _on_message(self, sample: Any) -> None:
        from fdi.diagnoser.summary import event_dict
        from fdi.protocol.messages import Event, Progress, Start, Summary
        from fdi.protocol.receive import receive

        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self._bounds, self.scenario.ids)
        if env is None:
            return
        msg = env.msg
        with self._lock:
            if isinstance(msg, Start) and not self._t0:
                self._t0 = msg.t0
            elif isinstance(msg, Progress):
                self._t = max(self._t, msg.t)
        if isinstance(msg, Event) and msg.kind != "alarm":
            self._events.put(event_dict(msg))
        elif isinstance(msg, Summary):
            self._events.put(None)  # the run is over: no event comes after its summary

    def time(self) -> float:
        """The fleet's scenario time (s): the slowest robot's newest heartbeat, or the wall clock since the start."""
        with self._lock:
            t0, t = self._t0, self._t
        speed = float(self._state.get("speed", 1.0))
        return max(t, (time.time() - t0) * speed) if t0 else t

    def events(self, timeout: float | None = None) -> Iterator[dict[str, Any]]:
        """The diagnosis events (``kind``, ``t``, ``robot`` or ``candidates``, ``channel``, ``wall``), from the first.

        Ends when the run ends (its summary came) or after ``timeout`` seconds without one.
        """
        while True:
            try:
                event = self._events.get(timeout=timeout)
            except queue.Empty:
                return
            if event is None:
                self._events.put(None)  # a later call ends at once too
                return
            yield event

    # ------------------------------------------------------------------ driving it

    def inject(self, robot: str, kind: str = "offset", start: float | None = None, **keys: Any) -> dict[str, Any]:
        """Inject a fault into ``robot`` (keys as a ``[[faults]]`` table: ``target``, ``magnitude``, ``end``, ...).

        ``start`` is the simulation time it starts at: by default now, or 1 s after the
        warm-up if the fleet is still in it (a fault during the warm-up is judged only by
        its aftermath). Returns the fault as sent.
        """
        from fdi.deploy.control import find_run, inject

        if start is None:
            start = max(self.time(), self.scenario.diagnoser.warmup + AFTER_WARMUP_S)
        fault = {"kind": kind, "start": round(start, 2), **keys}
        inject(find_run(str(self.run_dir)), robot, fault)
        return fault

    def wait_until(self, t: float, timeout: float | None = None) -> bool:
        """Block until the fleet's scenario time reaches ``t`` (False if the run ended first, or on timeout)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.time() < t:
            if self.done() or (deadline is not None and time.monotonic() > deadline):
                return False
            time.sleep(0.05)  # the heartbeats come every 0.1 s: nothing finer to wait on
        return True

    def done(self) -> bool:
        """Whether the run has ended (the supervisor wrote its final state)."""
        from fdi.deploy.state import read_state

        return str(read_state(self.run_dir).get("status")) in ("stopped", "failed")

    def summary(self, timeout: float | None = None) -> Diagnosis:
        """Wait for the run to end (at most ``timeout`` s) and return its diagnosis (``fdi up --json``'s summary)."""
        from fdi.errors import UserError

        path = self.run_dir / "summary.json"
        deadline = None if timeout is None else time.monotonic() + timeout
        while not (self.done() and path.exists()):
            if deadline is not None and time.monotonic() > deadline:
                raise UserError(f"{self.run_dir}: the run did not end within {timeout:g} s")
            time.sleep(0.1)  # the supervisor is another process: its files are how it says it is done
        return Diagnosis(json.loads(path.read_text()))

    def stop(self) -> str:
        """Stop the fleet now (as ``fdi down``); what ``fdi down`` says."""
        from fdi.deploy.control import down

        return down(self.run_dir)

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._session.close()


@contextlib.contextmanager
def up(
    scenario: Scenario,
    speed: float | None = None,
    clock: str | None = None,
    thresholds: str | Path | None = None,
    secure: bool = True,
    runs_dir: str | Path = "runs",
    foxglove: int | None = None,
) -> Iterator[Fleet]:
    """Deploy ``scenario`` (router, one process per robot, diagnoser, recorder) and yield its :class:`Fleet`.

    The fleet runs in the background until the scenario ends or the block does; leaving
    the block stops it and every process it started. ``speed`` and ``clock`` default to
    the scenario's ``[deploy]``; without ``thresholds`` the fleet calibrates first.

    Examples
    --------
    >>> with fdi.up(fdi.load("paper").without_faults()) as fleet:  # doctest: +SKIP
    ...     fleet.inject("s1", kind="offset", target="x", magnitude=0.3)
    ...     next(e for e in fleet.events() if e["kind"] == "isolated")["robot"]
    's1'
    """
    from fdi.deploy.control import down
    from fdi.deploy.detach import up_detached
    from fdi.deploy.plan import UpOptions, check_options
    from fdi.deploy.state import new_run_dir

    pace_clock, pace_speed = scenario.pace(clock, speed)
    run_dir = new_run_dir(Path(runs_dir), scenario.name)
    path = run_dir / "scenario.toml"  # what every service reads: the scenario as given, changes included
    path.write_text(scenario.to_toml())
    th = Path(thresholds) if thresholds is not None else None
    options = UpOptions(path, clock=pace_clock, speed=pace_speed, thresholds=th, runs_dir=Path(runs_dir),
                        run_dir=run_dir, secure=secure, foxglove=foxglove, progress=False, plots=False)  # fmt: skip
    check_options(scenario, options, detach=True)
    run_dir, _ = up_detached(scenario, options)
    fleet = Fleet(run_dir, dataclasses.replace(scenario, source=str(path)))
    try:
        yield fleet
    finally:
        fleet.close()
        if not fleet.done():
            down(run_dir)
