"""What ``fdi up`` shows on the terminal while a run goes: the live dashboard, or plain lines.

On a terminal (and without ``--plain``) the rich dashboard of ``fdi.deploy.dashboard``
draws the fleet; off a terminal (CI, a pipe) or with ``--plain`` a progress line
(rewritten in place on a terminal, every 5 s otherwise) and one line per diagnosis
event. With ``progress`` off (``fdi up --json``) nothing but errors is written.

It is the bus's :class:`~fdi.deploy.bus.Listener`: the bus calls it from Zenoh's
threads with the bus lock held, and the supervisor's loop calls :meth:`Console.tick`
from the main thread; the dashboard draws from its own thread.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import TextIO

from fdi.base.scenario import Scenario
from fdi.deploy.dashboard import Dashboard
from fdi.diagnoser.thresholds import load as load_thresholds
from fdi.errors import ThresholdsError
from fdi.protocol.messages import Event, Step

__all__ = ["Console"]

log = logging.getLogger("fdi.up")

#: Seconds between plain progress lines off a terminal.
PLAIN_EVERY_S = 5.0


class Console:
    """The run's terminal view: a dashboard or plain lines on ``stream`` (stderr)."""

    def __init__(self, scenario: Scenario, progress: bool, plain: bool, stream: TextIO | None = None) -> None:
        self.scenario = scenario
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.progress_on = progress
        #: The live view: only with progress on, not --plain, on a terminal.
        self.wants_dashboard = progress and not plain and self.tty
        self.dashboard: Dashboard | None = None
        self._last_line = 0.0

    def open_dashboard(self, thresholds: Path) -> Dashboard:
        """Start the live view, with the bands of ``thresholds`` if they load (the run goes on without them)."""
        try:
            bands = load_thresholds(thresholds, self.scenario.ids)
        except ThresholdsError as e:  # the diagnoser will say so too; the view goes on without bands
            log.warning("dashboard without bands: %s", e)
            bands = None
        sc = self.scenario
        self.dashboard = Dashboard(sc.ids, sc.duration, bands, sc.diagnoser.sigma)
        return self.dashboard

    def close_dashboard(self) -> None:
        self.dashboard = None

    # ------------------------------------------------------------------ the bus's listener

    def alive(self, service: str, up: bool) -> None:
        if self.dashboard is not None:
            self.dashboard.alive(service, up)

    def progress(self, service: str, t: float, k: int, late: int) -> None:
        if self.dashboard is not None:
            self.dashboard.progress(service, t, k, late)

    def step(self, step: Step) -> None:
        if self.dashboard is not None:
            self.dashboard.step(step)

    def event(self, e: Event) -> None:
        if self.dashboard is not None:
            self.dashboard.event(e)
        elif e.kind != "alarm":
            who = e.robot or "{" + ", ".join(e.candidates) + "}"
            self.stream.write(f"{self._erase()}[t = {e.t:7.3f} s] {e.kind} {who}\n")

    # ------------------------------------------------------------------ from the supervisor

    def restarted(self, service: str) -> None:
        if self.dashboard is not None:
            self.dashboard.restarted(service)

    def tick(self, progress: dict[str, float], late_ticks: dict[str, int], alarms: int, events: int) -> None:
        """The plain progress line, from the newest heartbeats (nothing while the dashboard shows them)."""
        if not self.progress_on or not progress or self.dashboard is not None:
            return
        t = min(progress.values())
        line = (
            f"t = {t:6.2f} / {self.scenario.duration:g} s  robots {len(progress)}  "
            f"late ticks {sum(late_ticks.values())}  alarms {alarms}  events {events}"
        )
        if self.tty:
            self.stream.write("\r\x1b[K" + line)
            self.stream.flush()
        elif time.monotonic() - self._last_line > PLAIN_EVERY_S:
            self.stream.write(line + "\n")
            self._last_line = time.monotonic()

    def finished(self) -> None:
        """The summary came: the dashboard shows the whole run; a progress line in place ends its line."""
        if self.dashboard is not None:
            self.dashboard.finished()
        elif self.tty and self.progress_on:
            self.stream.write("\n")

    def note(self, text: str) -> None:
        """``fdi up: note: ...``, one line: something the user should know and can act on, not an error."""
        self.stream.write(f"{self._erase()}fdi up: note: {text}\n")

    def error(self, text: str) -> None:
        """``fdi up: error: ...``, one line (what the tests and users read)."""
        self.stream.write(f"{self._erase()}fdi up: error: {text}\n")

    def _erase(self) -> str:
        return "\r\x1b[K" if self.tty else ""
