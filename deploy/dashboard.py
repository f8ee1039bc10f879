"""``fdi up``'s live terminal dashboard (rich): one row per robot, the events as they come, the scenario's progress.

The supervisor feeds it what it already receives (liveliness, progress
heartbeats, diagnosis events, restarts) and, while it is shown, every robot's
step batches (the same key the diagnoser reads). It keeps only the newest value
of each field, so it holds constant memory whatever the run's length, and it
draws at most ``refresh`` times a second from its own thread (rich's ``Live``):
a slow terminal never slows the fleet. Without a terminal (CI, a pipe) or with
``fdi up --plain`` the supervisor prints its plain log lines instead.

Per robot:

``state``
    ``starting`` until its liveliness token appears, then ``alive``; ``late`` or
    ``silent`` while the diagnoser says so (until ``resumed``); ``restarted`` once
    the supervisor has restarted it (with the count); ``exited`` when it ended.
``tick rate``
    steps per wall-clock second over the last heartbeats (100 Hz x ``speed`` when
    it keeps time).
``late ticks``, ``input age``
    ticks that started late, and the age in ms of the newest neighbour input of its
    newest step.
``reference``, ``innovation``
    the largest ``|r - mean| / std`` over each family's channels in the newest
    step, against the calibrated band (``sigma``): red beyond it.
``alarms``
    alarm onsets of the robot so far, and the channel of the newest.

A fleet of more than :data:`ROWS_SHOWN` robots gets a summary line instead (how many
are in each state, late ticks and alarms in all) and rows only for the robots that
need a look: a timing condition, alarms, a residual beyond its band, a restart or an
exit, or a tick rate well below the fleet's, the worst first.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from fdi.diagnoser.channels import INNOVATION, REFERENCE, values
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import Event, Step

__all__ = ["Dashboard", "RobotRow", "describe"]

#: Diagnosis events kept on screen.
EVENTS_SHOWN = 8
#: Robot rows drawn at most: a bigger fleet gets a summary line and its robots that need a look.
ROWS_SHOWN = 20


@dataclass(slots=True)
class RobotRow:
    """What the dashboard shows of one robot (the newest of everything)."""

    state: str = "starting"
    restarts: int = 0
    condition: str | None = None  # "late" or "silent" while the diagnoser says so
    beats: deque[tuple[float, int]] = field(default_factory=lambda: deque(maxlen=5))  # (wall, k)
    t: float = 0.0
    late_ticks: int = 0
    age_ms: float | None = None
    ref_z: float | None = None
    innov_z: float | None = None
    alarms: int = 0
    last_alarm: str = ""

    def rate(self) -> float | None:
        """Steps per wall-clock second over the heartbeats kept."""
        if len(self.beats) < 2:
            return None
        (w0, k0), (w1, k1) = self.beats[0], self.beats[-1]
        return (k1 - k0) / (w1 - w0) if w1 > w0 else None


class Dashboard:
    """The live view of one deployment.

    Parameters
    ----------
    robots : the fleet, in order.
    duration : the scenario's length in seconds (the progress bar's end).
    thresholds : the calibrated bands the residual columns are measured against.
    sigma : the band half-width in standard deviations (``[diagnoser] sigma``).
    console : where to draw (default: stderr).
    """

    def __init__(
        self,
        robots: tuple[str, ...],
        duration: float,
        thresholds: Thresholds | None,
        sigma: float,
        console: Console | None = None,
        refresh: float = 4.0,
    ) -> None:
        self.robots = robots
        self.duration = duration
        self.thresholds = thresholds
        self.sigma = sigma
        self.rows = {r: RobotRow() for r in robots}
        self.events: deque[Event] = deque(maxlen=EVENTS_SHOWN)
        self._t = 0.0
        #: Whether a heartbeat came since ``t`` was last worked out (once a drawing, not once a heartbeat).
        self._t_stale = False
        self.console = console or Console(stderr=True)
        self._live = Live(self, console=self.console, refresh_per_second=refresh, transient=False)

    # ------------------------------------------------------------------ feeding

    def alive(self, service: str, up: bool) -> None:
        row = self.rows.get(service)
        if row is not None and row.state in ("starting", "alive", "restarted") and up:
            row.state = "restarted" if row.restarts else "alive"

    def restarted(self, service: str) -> None:
        row = self.rows.get(service)
        if row is not None:
            row.restarts += 1
            row.state = "restarted"

    def exited(self, service: str) -> None:
        row = self.rows.get(service)
        if row is not None:
            row.state = "exited"

    def progress(self, service: str, t: float, k: int, late: int, wall: float | None = None) -> None:
        row = self.rows.get(service)
        if row is None:
            return
        row.beats.append((time.monotonic() if wall is None else wall, k))
        row.late_ticks = late
        row.t = t
        self._t_stale = True

    def step(self, step: Step) -> None:
        """The newest step of a robot: its input age and residuals."""
        row = self.rows.get(step.robot)
        if row is None:
            return
        row.age_ms = step.age_ms
        if self.thresholds is not None:
            vals = values(step.residual())
            row.ref_z = self._largest_z(step.robot, vals, REFERENCE)
            row.innov_z = self._largest_z(step.robot, vals, INNOVATION) if step.measured else None

    def event(self, e: Event) -> None:
        if e.kind == "alarm":
            row = self.rows.get(e.robot or "")
            if row is not None:
                row.alarms += 1
                row.last_alarm = e.channel or ""
            return
        self.events.append(e)
        row = self.rows.get(e.robot or "")
        if row is None:
            return
        if e.kind in ("late", "silent"):
            row.condition = e.kind
        elif e.kind == "resumed":
            row.condition = None

    def finished(self) -> None:
        """The run's summary has come: the scenario has run to its end."""
        self.t = self.duration

    @property
    def t(self) -> float:
        """How far the fleet is: as far as its slowest robot that has sent a heartbeat."""
        if self._t_stale:
            self._t_stale = False
            self._t = min((r.t for r in self.rows.values() if r.beats), default=self._t)
        return self._t

    @t.setter
    def t(self, value: float) -> None:
        self._t, self._t_stale = value, False

    def _largest_z(self, robot: str, vals: dict[str, float], channels: tuple[str, ...]) -> float | None:
        assert self.thresholds is not None
        zs = []
        for c in channels:
            band = self.thresholds.band(robot, c)
            zs.append(abs(vals[c] - band.mean) / band.std)
        finite = [z for z in zs if z == z]
        return max(finite) if finite else None

    # ------------------------------------------------------------------ drawing

    def __enter__(self) -> Dashboard:
        self._live.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._live.stop()

    def __rich__(self) -> Group:
        return self.render()

    def render(self) -> Group:
        """The whole view: the robots' table (or a summary and the robots that need a look), events, progress."""
        table = Table(title="fleet", expand=False, header_style="bold")
        for name, justify in (("robot", "left"), ("state", "left"), ("tick rate", "right"), ("late ticks", "right"),
                              ("input age", "right"), (f"reference (/{self.sigma:g}σ)", "right"),
                              (f"innovation (/{self.sigma:g}σ)", "right"), ("alarms", "right")):  # fmt: skip
            table.add_column(name, justify=justify)  # type: ignore[arg-type]
        shown = list(self.rows.items())
        summary: Text | None = None
        if len(shown) > ROWS_SHOWN:
            summary, shown = self._summary()
        for robot, row in shown:
            rate = row.rate()
            table.add_row(
                robot,
                self._state(row),
                f"{rate:.0f} Hz" if rate is not None else "-",
                str(row.late_ticks),
                f"{row.age_ms:.0f} ms" if row.age_ms is not None else "-",
                self._z(row.ref_z),
                self._z(row.innov_z),
                f"{row.alarms}" + (f" ({row.last_alarm})" if row.last_alarm else ""),
            )
        events = Text()
        for e in self.events:
            who = e.robot or "{" + ", ".join(e.candidates[:8]) + (", ..." if len(e.candidates) > 8 else "") + "}"
            style = {
                "isolated": "bold red",
                "identified": "red",
                "recovered": "cyan",
                "ambiguous": "yellow",
                "cleared": "green",
            }.get(e.kind, "")
            size = f" {e.size[0]:.3g} [{e.size[1]:.3g}, {e.size[2]:.3g}]" if len(e.size) == 3 else ""
            events.append(f"t = {e.t:7.3f} s  {e.kind:<9} {who}" + (f"  {e.channel}" if e.channel else "") + size
                          + "\n", style=style)  # fmt: skip
        if not self.events:
            events.append("no diagnosis events yet\n", style="dim")
        bar = ProgressBar(total=self.duration, completed=min(self.t, self.duration), width=50)
        status = Text(f" t = {self.t:6.2f} / {self.duration:g} s")
        grid = Table.grid()
        grid.add_row(bar, status)
        parts = [summary, table] if summary is not None else [table]
        return Group(*parts, Text("diagnosis", style="bold"), events, grid)

    def _summary(self) -> tuple[Text, list[tuple[str, RobotRow]]]:
        """A big fleet: one line of counts, and at most :data:`ROWS_SHOWN` robots that need a look, worst first."""
        rows = self.rows
        rates = sorted(r for row in rows.values() if (r := row.rate()) is not None)
        slow = 0.8 * rates[len(rates) // 2] if rates else 0.0  # well below the fleet's median tick rate

        def trouble(row: RobotRow) -> int:
            rate = row.rate()
            beyond = any(z is not None and z > self.sigma for z in (row.ref_z, row.innov_z))
            return (4 * (row.condition is not None) + 3 * (row.state in ("exited", "restarted")) + 2 * (row.alarms > 0)
                    + beyond + (rate is not None and rate < slow))  # fmt: skip

        scores = [(trouble(row), i, robot) for i, (robot, row) in enumerate(rows.items())]
        needy = [(robot, rows[robot]) for score, _, robot in sorted(scores, key=lambda x: (-x[0], x[1])) if score]
        states: dict[str, int] = {}
        for row in rows.values():
            state = row.condition or row.state
            states[state] = states.get(state, 0) + 1
        counts = ", ".join(f"{n} {state}" for state, n in sorted(states.items()))
        late = sum(row.late_ticks for row in rows.values())
        alarms = sum(row.alarms for row in rows.values())
        line = f"{len(rows)} robots: {counts}; late ticks {late}; alarms {alarms}"
        if rates:
            line += f"; tick rate {rates[0]:.0f}-{rates[-1]:.0f} Hz"
        more = len(needy) - ROWS_SHOWN
        line += f"; {len(needy)} need a look" + (f" ({more} not shown)" if more > 0 else "") if needy else "; all well"
        return Text(line, style="bold"), needy[:ROWS_SHOWN]

    @staticmethod
    def _state(row: RobotRow) -> Text:
        if row.state == "exited":
            return Text("exited", style="dim")
        if row.condition is not None:
            return Text(row.condition, style="yellow")
        if row.state == "restarted":
            return Text(f"restarted ({row.restarts})", style="magenta")
        return Text(row.state, style="green" if row.state == "alive" else "dim")

    def _z(self, z: float | None) -> Text:
        if z is None:
            return Text("-")
        return Text(f"{z:5.2f}", style="bold red" if z > self.sigma else "")


def describe(dashboard: Dashboard) -> dict[str, Any]:
    """The dashboard's data as plain values (what the tests read)."""
    rows = dashboard.rows.items()
    robots = {r: {"state": row.state, "condition": row.condition, "alarms": row.alarms} for r, row in rows}
    return {"t": dashboard.t, "robots": robots, "events": [(e.kind, e.robot) for e in dashboard.events]}
