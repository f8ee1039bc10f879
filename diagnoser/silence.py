"""When a live diagnoser declares a lagging robot silent: after it has lagged for a grace on the wall clock.

The core (:meth:`~fdi.diagnoser.decision.Diagnoser.lagging`) says which robots'
residuals lag the fleet's by ``silence`` now. A live diagnoser declares one silent
only once it has lagged *continuously for* :data:`SILENCE_GRACE` seconds: when the
diagnoser itself was descheduled, the backlog of every robot arrives within
milliseconds, in any interleaving, and the grace keeps such a burst from reading
as a silent robot.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping

from fdi.diagnoser.order import Stream
from fdi.diagnoser.signatures import SignatureTable

__all__ = ["SILENCE_GRACE", "SilenceGrace", "behind_the_fleet"]

#: Wall-clock seconds a robot must keep lagging by ``silence`` before it is declared silent.
SILENCE_GRACE = 0.25


class SilenceGrace:
    """The robots that have lagged for longer than :data:`SILENCE_GRACE`, check by check."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._since: dict[str, float] = {}
        self._last_check = clock()

    def due(self, lagging: Iterable[str]) -> list[str]:
        """Of the robots lagging now, those to declare silent (each once per stretch of lagging).

        After a gap of more than :data:`SILENCE_GRACE` between two checks this
        process was frozen: every robot's backlog is still on its way, so the
        lagging robots start their grace afresh.
        """
        now = self._clock()
        if now - self._last_check > SILENCE_GRACE:
            self._since.clear()
        self._last_check = now
        lagging = set(lagging)
        for r in list(self._since):
            if r not in lagging:
                del self._since[r]
        due = []
        for r in sorted(lagging):
            since = self._since.setdefault(r, now)
            if now - since >= SILENCE_GRACE:
                del self._since[r]
                due.append(r)
        return due


def behind_the_fleet(streams: Mapping[str, Stream], table: SignatureTable, now: float, limit: float) -> list[str]:
    """The robots, not yet silent, whose newest residual is more than ``limit`` s before ``now`` (fleet order).

    A robot downstream of one that is silent or lagging is not: it waits for that one's messages.
    A robot whose clock is named off (``Stream.offset``) lags by its clock, which is no silence.
    """
    waited = {r for r, s in streams.items() if s.silent or now - s.newest_t > limit}
    behind = {r for r in waited if streams[r].silent or now - streams[r].newest_t + streams[r].offset > limit}
    explained = table.downstream_of(waited)
    return [r for r in table.robots if r in behind and not streams[r].silent and r not in explained]
