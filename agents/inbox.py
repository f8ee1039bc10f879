"""What a robot holds of each in-neighbour: emulated link, then sample and hold.

:class:`Inbox` works in whole steps (the simulator and the lockstep clock);
:class:`RealtimeInbox` in wall-clock time (the realtime clock). Both draw the
link's impairments in the sender's step order, at the receiving end.
"""

from __future__ import annotations

from agents.robot import NeighbourMsg
from protocol.links import LinkModel, delay_steps


class Inbox:
    """What one robot holds of one in-neighbour, fed in the sender's step order.

    Parameters
    ----------
    link : the impairment draws of this link (receiver side).
    te : step length, to turn delays into whole steps.
    """

    def __init__(self, link: LinkModel, te: float) -> None:
        self.link = link
        self.te = te
        self._pending: list[tuple[int, int, NeighbourMsg]] = []  # (usable_from, k, msg)
        self.latest: NeighbourMsg | None = None
        self.lost = 0
        self.newest_k = -1

    def offer(self, msg: NeighbourMsg) -> None:
        """A message of the neighbour arrived (in step order)."""
        self.newest_k = max(self.newest_k, msg.k)
        extra = self.link.extra_delay(msg.t)
        if extra is None:
            self.lost += 1
            return
        self._pending.append((msg.k + 1 + delay_steps(extra, self.te), msg.k, msg))

    def at(self, k: int) -> NeighbourMsg | None:
        """The newest message usable at step ``k`` (sample and hold)."""
        if not self._pending:
            return self.latest
        keep = []
        for usable, mk, msg in self._pending:
            if usable <= k:
                if self.latest is None or mk > self.latest.k:
                    self.latest = msg
            else:
                keep.append((usable, mk, msg))
        self._pending = keep
        return self.latest


class RealtimeInbox:
    """Wall-clock inbox: a message becomes usable ``extra_delay / speed`` seconds after it arrived."""

    def __init__(self, link: LinkModel, speed: float) -> None:
        self.link = link
        self.speed = speed
        self._pending: list[tuple[float, NeighbourMsg]] = []  # (usable_at_wall, msg)
        self.latest: NeighbourMsg | None = None
        self.lost = 0
        self.newest_k = -1

    def offer(self, msg: NeighbourMsg, arrived: float) -> float | None:
        """A message arrived at wall time ``arrived``; return its emulated extra delay (None if lost)."""
        self.newest_k = max(self.newest_k, msg.k)
        extra = self.link.extra_delay(msg.t)
        if extra is None:
            self.lost += 1
            return None
        self._pending.append((arrived + extra / self.speed, msg))
        return extra

    def at(self, now: float) -> NeighbourMsg | None:
        """The newest message usable at wall time ``now`` (sample and hold)."""
        keep = []
        for usable, msg in self._pending:
            if usable <= now:
                if self.latest is None or msg.k > self.latest.k:
                    self.latest = msg
            else:
                keep.append((usable, msg))
        self._pending = keep
        return self.latest
