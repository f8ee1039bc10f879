"""The order in which the diagnoser evaluates what it receives: residuals by step, then fleet order; events sorted.

Residuals arrive in any order; :class:`~fdi.diagnoser.decision.Diagnoser` buffers them
and evaluates every robot's step ``k`` once the :class:`Watermark` (the oldest newest
step among the robots still talking) has reached it. Timing events (:class:`Timer`) are
acted on when the evaluation reaches their simulation time.

**Order of events.** :func:`event_order` sorts by simulation time, then by kind
in :data:`EVENT_KINDS` order, then by fleet order. ``silent`` and ``lost`` take
the time derived from the robot's last residual (``t + silence``,
``t + lost_after``), not the moment they were noticed, so the order is defined.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from fdi.protocol.messages import EVENT_KINDS, Event

__all__ = ["Stream", "Timer", "Watermark", "event_order"]


def event_order(events: Iterable[Event], robots: tuple[str, ...]) -> list[Event]:
    """Events sorted by simulation time, then kind (:data:`EVENT_KINDS`), then fleet order."""
    rank = {k: i for i, k in enumerate(EVENT_KINDS)}
    index = {r: i for i, r in enumerate(robots)}
    return sorted(events, key=lambda e: (e.t, rank.get(e.kind, len(rank)), index.get(e.robot or "", -1)))


@dataclass(slots=True)
class Stream:
    """What the diagnoser keeps of one robot's residual stream between its samples."""

    newest_k: int = -1
    newest_t: float = 0.0
    silent: bool = False
    epoch: int = 0  # counts silences, so a timer of an earlier one never acts on a later one
    dropped: int = 0
    shed: int = 0  # steps skipped unjudged, the diagnoser too far behind (Diagnoser.skip)
    first_t: float | None = None
    recent_stale: deque[tuple[float, int]] = field(default_factory=deque)
    stale_sum: int = 0
    quiet_since: float | None = None  # reference residuals under cusum_nu since this time
    offset: float = 0.0  # how far its clock is named ahead of the fleet's (s of simulation time; < 0 behind)

    def stale_mean(self, t: float, stale: int, window: float) -> float:
        """Take the staleness of the sample at ``t``; the mean of the last ``window`` s (0 until a full window)."""
        if self.first_t is None:
            self.first_t = t
        recent = self.recent_stale
        recent.append((t, stale))
        self.stale_sum += stale
        while recent[0][0] <= t - window:
            self.stale_sum -= recent.popleft()[1]
        return self.stale_sum / len(recent) if t - self.first_t >= window else 0.0


class Watermark:
    """The oldest newest step among the robots still talking, kept up to date as they move: O(log n) a message.

    ``_count`` holds how many talking robots have each newest step; ``_ks`` those
    steps as a heap, with steps no robot holds any more left in it until they surface.
    """

    def __init__(self, robots: int) -> None:
        self._count: dict[int, int] = {-1: robots} if robots else {}
        self._t: dict[int, float] = {-1: -math.inf}
        self._ks = [-1]

    def add(self, k: int, t: float) -> None:
        if k not in self._count:
            heapq.heappush(self._ks, k)
            self._count[k] = 0
            self._t[k] = t
        self._count[k] += 1

    def drop(self, k: int) -> None:
        left = self._count[k] - 1
        if left:
            self._count[k] = left
        else:
            del self._count[k], self._t[k]

    def move(self, old: int, new: int, t: float) -> None:
        self.drop(old)
        self.add(new, t)

    def value(self) -> tuple[int, float] | None:
        """The oldest newest step and its time; None when no robot is talking."""
        while self._ks and self._ks[0] not in self._count:
            heapq.heappop(self._ks)
        return (self._ks[0], self._t[self._ks[0]]) if self._ks else None


@dataclass(order=True, slots=True)
class Timer:
    """A timing event due at simulation time ``t``, acted on when the evaluation reaches it."""

    t: float
    seq: int
    kind: str = field(compare=False)
    robot: str = field(compare=False)
    epoch: int = field(compare=False)
