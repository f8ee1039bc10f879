"""The diagnoser's timing rules: a robot late or stale opens a condition, the fleet's ``overload``, and their ends.

:class:`TimingRules` is the part of :class:`~fdi.diagnoser.decision.Diagnoser` that turns each
robot's timing (its lag, its inputs' staleness, its silence) into ``late``, ``link`` and
``overload`` events and their ``resumed``; what each condition is and masks is told in
``fdi.diagnoser.conditions``. The decision core holds the state it reads.
"""

from __future__ import annotations

from fdi.base.scenario import DiagnoserSettings
from fdi.diagnoser.conditions import OVERLOAD, TimingConditions, link_sources
from fdi.diagnoser.detectors import RobotDetector
from fdi.diagnoser.episode import Episode
from fdi.diagnoser.order import Stream
from fdi.diagnoser.signatures import SignatureTable
from fdi.protocol.messages import Event, Residual

__all__ = ["SHED_HOLD_S", "TimingRules"]

#: An overload that steps were skipped in goes on until this long (s) after the newest step skipped.
SHED_HOLD_S = 1.0


class TimingRules:
    """Timing conditions from the residuals' timing, for the decision core that holds the state below."""

    robots: tuple[str, ...]
    table: SignatureTable
    settings: DiagnoserSettings
    _index: dict[str, int]
    _streams: dict[str, Stream]
    _detectors: dict[str, RobotDetector]
    _conditions: TimingConditions
    _episode: Episode | None
    _fleet_t: float
    _shed_t: float
    _scale: float

    def _emit(self, new: list[Event], event: Event) -> None:
        raise NotImplementedError

    def _schedule(self, t: float, kind: str, robot: str) -> None:
        raise NotImplementedError

    def _track_lateness(self, msg: Residual, mean_stale: float, new: list[Event], stale: bool = True) -> None:
        """Open, extend or end the timing condition of ``msg``'s robot from its own sample (``stale``: its
        inputs' staleness too, which calibration measured after the warm-up; its lag counts from step 0)."""
        conditions = self._conditions
        reason = conditions.reason(msg, mean_stale, self._streams[msg.robot].offset / self._scale)
        if reason == "stale" and not stale:
            reason = None
        change = conditions.track(msg.robot, reason, msg.t)
        if change == "open":
            event = Event("late", msg.t, robot=msg.robot, channel=reason)
            self._open_late(msg.robot, self.table.reach(msg.robot), event, new)
            ins = self.table.in_neighbours(msg.robot)
            sources = link_sources(msg.robot, msg.k, ins, self._streams, conditions) if reason == "stale" else None
            if sources:
                self._emit(new, Event("link", msg.t, robot=msg.robot, candidates=sources, channel="stale"))
            conditions.late[msg.robot].upstream = sources == () and OVERLOAD not in conditions.late  # Late.upstream
        if change is not None:
            self._check_overload(msg.t, new)

    def _open_late(self, source: str, masked: frozenset[str], event: Event, new: list[Event]) -> None:
        """A timing condition begins at ``source``: ``masked``'s reference residuals are not judged meanwhile."""
        self._conditions.open(source, masked)
        self._emit(new, event)
        ep = self._episode
        if ep is not None and not ep.decided:
            ep.unknown |= {self._index[m] for m in masked}  # reference bits

    def _check_overload(self, t: float, new: list[Event]) -> None:
        """Declare the fleet's overload, or mark its end, from how many robots are late or silent now."""
        shedding = self._fleet_t - self._shed_t <= SHED_HOLD_S
        troubled = self._conditions.check_overload(t, lambda r: self._streams[r].silent, shedding)
        if troubled is not None:
            event = Event("overload", t, candidates=tuple(troubled), channel="timing")
            self._open_late(OVERLOAD, frozenset(self.robots), event, new)

    def _release_settled(self, t: float, new: list[Event]) -> None:
        def settled(robot: str, ended: float) -> bool:  # quiet for late_settle s since the condition ended
            since = self._streams[robot].quiet_since
            return since is not None and t - max(since, ended) >= self.settings.late_settle

        for late in self._conditions.release(t, settled):
            if late.source == OVERLOAD:  # silent still, now that the fleet keeps time: silent, or lost
                self._emit(new, Event("resumed", t, channel="overload"))
                silent, lost = self._conditions.after_overload(lambda r: self._streams[r].silent, self._index)
                for r in silent:
                    self._emit(new, Event("silent", t, robot=r))
                for r in lost:
                    self._schedule(t, "lost", r)
            else:
                self._emit(new, Event("resumed", t, robot=late.source, channel="late"))
            for m in late.masked:
                if not self._conditions.masked(m):
                    self._detectors[m].reset_reference()
