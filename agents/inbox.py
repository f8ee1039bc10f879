"""What a robot holds of each in-neighbour: the emulated link, then a causal sample and hold.

One :class:`Inbox` serves every shell (the simulator, lockstep and realtime). It
works in whole steps: a message of step ``j`` whose link draws an extra delay
``e`` is usable from step ``j + 1 + ceil(e / Te)`` on, and at step ``k`` the robot
uses the newest message usable at ``k``. That is causal by construction: at step
``k`` nothing newer than step ``k - 1`` is ever used, however late the robot runs
and whatever has already arrived. In realtime a message must also have *arrived*
(been offered) by the time the robot computes step ``k``; if it has not, the
robot holds an older one and the staleness is measured (:class:`~fdi.agents.robot.StepTiming`).

A link fault of the edge (:class:`~fdi.agents.faults.LinkFaults`) acts here too: a
message sent while the edge is down is lost, and a ``link_delay`` holds it back
beyond the step its link allows, which the staleness counts.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from fdi.agents.faults import LinkFaults
from fdi.agents.robot import NeighbourMsg
from fdi.agents.timing import StepTiming
from fdi.protocol.links import Link, delay_steps


@dataclass(frozen=True, slots=True)
class Held:
    """A neighbour message as the inbox holds it.

    ``usable`` is the first step it may be used at (``k + 1 + delay steps``),
    ``due`` the step its link allowed (``usable`` but for a link fault's delay;
    staleness is counted from it), ``sent`` the sender's wall clock when it was
    published (0 in the simulator).
    """

    msg: NeighbourMsg
    usable: int
    due: int
    sent: float = 0.0


class Inbox:
    """What one robot holds of one in-neighbour, offered in the sender's step order.

    Parameters
    ----------
    link : the impairment draws of this link (receiver side, drawn in offer order).
    te : step length, to turn delays into whole steps.
    faults : the edge's link faults (none by default; an injection adds to them).
    """

    def __init__(self, link: Link, te: float, faults: LinkFaults | None = None) -> None:
        self.link = link
        self.te = te
        self.faults = LinkFaults() if faults is None else faults
        self._pending: list[Held] = []
        self.latest: Held | None = None
        self.lost = 0
        self.newest_k = -1

    def offer(self, msg: NeighbourMsg, sent: float = 0.0) -> float | None:
        """A message of the neighbour arrived; return its emulated extra delay (s), None if lost."""
        self.newest_k = max(self.newest_k, msg.k)
        extra = self.link.extra_delay(msg.t)  # drawn first: a link fault leaves the link's draws as they were
        faults = self.faults
        if extra is None or (faults and faults.down(msg.t)):
            self.lost += 1
            return None
        due = usable = msg.k + 1 + delay_steps(extra, self.te)
        if faults and (added := faults.delay(msg.t)) > 0.0:
            extra += added
            usable = msg.k + 1 + delay_steps(extra, self.te)
        self._pending.append(Held(msg, usable, due, sent))
        return extra

    def at(self, k: int) -> Held | None:
        """The newest message usable at step ``k`` (sample and hold), None if none yet."""
        if not self._pending:
            return self.latest
        keep = []
        latest = self.latest
        for held in self._pending:
            if held.usable <= k:
                if latest is None or held.msg.k > latest.msg.k:
                    latest = held
            else:
                keep.append(held)
        self._pending = keep
        self.latest = latest
        return latest


def step_timing(k: int, held: Iterable[Held], te: float) -> StepTiming:
    """Age and staleness of step ``k``'s inputs on the step clock (``age_ms = age Te``, no lag).

    This is what the simulator and the lockstep clock report; the realtime clock
    measures ``age_ms`` and ``lag_ms`` on the wall clock instead.
    """
    age = stale = 0
    for h in held:
        age = max(age, k - h.msg.k)
        stale = max(stale, k - h.due)
    return StepTiming(age, stale, age * te * 1e3, 0.0)
