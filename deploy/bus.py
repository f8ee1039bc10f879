"""What ``fdi up`` hears on the bus: who is alive, the start, the diagnosis, progress, reports and the summary.

:class:`BusView` declares deploy's subscriptions and keeps the newest of what they
bring. Zenoh calls its callbacks on Zenoh's own threads; every field they write is
guarded by :attr:`BusView.cond` (a re-entrant condition), which is notified on every
change, so the supervisor's loop waits on it instead of polling. Every payload goes
through :func:`fdi.protocol.receive.receive` (checked by form and meaning, refusals
counted in :attr:`BusView.rejects`).

A :class:`Listener` (the terminal view) is told of each change as it happens, from
the callback's thread, with the lock held.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import zenoh

from fdi.base.scenario import Scenario
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter
from fdi.protocol.meaning import FRESH_S, RunBounds
from fdi.protocol.messages import Event, HostSteps, Progress, Report, Start, Step, Steps, Summary, batches
from fdi.protocol.receive import receive

__all__ = ["BusView", "Listener"]

log = logging.getLogger("fdi.up")


class Listener(Protocol):
    """Who is told what the bus brings, as it comes (``fdi.deploy.console``)."""

    def alive(self, service: str, up: bool) -> None: ...

    def progress(self, service: str, t: float, k: int, late: int) -> None: ...

    def event(self, event: Event) -> None: ...

    def step(self, step: Step) -> None: ...


class BusView:
    """Deploy's view of one fleet's bus.

    Every attribute below but ``rejects`` is written by Zenoh's threads and guarded by
    ``cond``: read it with ``cond`` held.

    Attributes
    ----------
    alive : services whose liveliness token is on the bus (their readiness).
    t0 : the fleet's wall-clock origin, from the first ``Start`` (0 until one came).
    summary : the diagnoser's summary (the first one; None until it came).
    recorder_report : the recorder's newest report (its counts per key).
    progress, late_ticks : each service's newest heartbeat: scenario time and late ticks.
    alarms : alarm onsets seen; ``events`` every other diagnosis event, in arrival order.
    injected : per robot, the faults it confirmed injecting at run time.
    rejects : what was refused on arrival, per key (its own counter, not guarded by ``cond``).
    """

    def __init__(self, scenario: Scenario, fleet: str, listener: Listener | None = None) -> None:
        self.scenario = scenario
        self.fleet = fleet
        self.cond = threading.Condition()
        self.listener = listener
        self.rejects = RejectCounter(logger=log)
        self._bounds = RunBounds(scenario.te, scenario.steps, FRESH_S)
        self.alive: set[str] = set()
        self.t0 = 0.0
        self.summary: dict[str, Any] | None = None
        self.recorder_report: dict[str, Any] = {}
        self.progress: dict[str, float] = {}
        self.late_ticks: dict[str, int] = {}
        self.alarms = 0
        self.events: list[Event] = []
        self.injected: dict[str, list[dict[str, object]]] = {}

    def subscribe(self, session: zenoh.Session, steps: bool = False) -> list[Any]:
        """Declare deploy's subscriptions on ``session`` (every robot's steps too with ``steps``); return them."""
        f = self.fleet
        subs = [
            session.declare_subscriber(keys.start(f), self._on_start),
            session.liveliness().declare_subscriber(keys.alive_all(f), self._on_alive, history=True),
            *(session.declare_subscriber(key, self._on_message)
              for key in (keys.diagnosis(f), keys.summary(f), keys.progress(f), keys.report_all(f))),
        ]  # fmt: skip
        if steps:
            subs.append(session.declare_subscriber(keys.steps_all(f), self._on_message))
        return subs

    def wake(self) -> None:
        """Wake whoever waits on ``cond`` (a signal arrived)."""
        with self.cond:
            self.cond.notify_all()

    def wait_until(
        self, done: Callable[[], bool], timeout: float, tick: Callable[[], None] | None = None, every: float = 0.2
    ) -> bool:
        """Wait until ``done()`` (called with ``cond`` held) or ``timeout`` seconds; True if it is done.

        ``tick`` runs without the lock at least every ``every`` seconds and may raise
        to end the wait (an interrupt, a service that died).
        """
        deadline = time.monotonic() + timeout
        with self.cond:
            while not done():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                if tick is not None:
                    self.cond.release()
                    try:
                        tick()
                    finally:
                        self.cond.acquire()
                    if done():
                        break
                self.cond.wait(min(left, every))
        return True

    def scenario_time(self, speed: float) -> float:
        """Scenario seconds since the start (0 before it), at ``speed``."""
        with self.cond:
            t0 = self.t0
        return round(max(0.0, (time.time() - t0) * speed), 2) if t0 else 0.0

    # ------------------------------------------------------------------ Zenoh callbacks

    def _on_start(self, sample: zenoh.Sample) -> None:
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self._bounds)
        if env is None or not isinstance(msg := env.msg, Start):
            return
        with self.cond:
            if not self.t0:
                self.t0 = msg.t0
            self.cond.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        up = sample.kind == zenoh.SampleKind.PUT
        with self.cond:
            if up:
                self.alive.add(name)
            else:
                self.alive.discard(name)
            if self.listener is not None:
                self.listener.alive(name, up)
            self.cond.notify_all()

    def _on_message(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        env = receive(key, sample.payload.to_bytes(), self.rejects, self._bounds, self.scenario.ids)
        if env is None:
            return
        msg, listener = env.msg, self.listener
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
                if listener is not None:
                    listener.progress(msg.service, msg.t, msg.k, msg.late)
            elif isinstance(msg, Event):
                if msg.kind == "alarm":
                    self.alarms += 1
                else:
                    self.events.append(msg)
                if listener is not None:
                    listener.event(msg)
            elif isinstance(msg, Steps | HostSteps) and listener is not None:
                for batch in batches(msg):
                    listener.step(batch.steps[-1])
            self.cond.notify_all()
