"""The robots' clocks as the diagnoser reads them from their stamps: named when off the fleet's.

Every robot stamps its batches with its own wall clock (``send_time``), so at the
diagnoser a batch's *sample* ``send_time - arrived`` is that clock's offset from
the diagnoser's minus the batch's latency. A robot is named by a ``clock`` event
(channel ``ahead`` or ``behind``) when its clock is off by more than the fleet's
tolerance: :data:`~fdi.protocol.meaning.AHEAD_STEPS` steps of wall time, the
margin by which every receiver refuses a step from its future
(:func:`~fdi.protocol.meaning.ahead_of_clock`). Beyond it, its neighbours refuse
its poses, or it refuses theirs.

``ahead``
    on one batch whose sample is above the tolerance, and above the fleet's
    (the median of every sender's newest sample and the diagnoser's own 0) by
    as much. No delay makes a stamp later than its arrival: only a clock does.
``behind``
    when the samples stay below minus the tolerance, and the fleet's by as much,
    for :data:`CONFIRM` batches over at least :data:`CONFIRM_S` seconds. A delay
    makes a stamp early too, but a frozen diagnoser or router delays every robot's
    batches alike and then delivers them in a burst of milliseconds: that never
    spans :data:`CONFIRM_S`.

A named clock is ``resumed`` (channel ``clock``) once :data:`CONFIRM` batches in
a row are within half the tolerance, and named again with a new offset once
:data:`CONFIRM` in a row are off the old one by as much (a second skew, or one the
other way). Meanwhile its offset (the largest sample of the last :data:`CONFIRM`,
so the fastest latency among them) shifts the clock its next batches are checked
against, and the core reads its residuals' times shifted (``Diagnoser.clock``): it
is neither refused as from the future nor declared silent, and the staleness its
clock causes downstream or at itself is no link's. A robot whose batches point to a
clock behind, not named yet, is not declared silent meanwhile (:meth:`ClockWatch.suspect`).
A batch whose step is ahead of its own stamp is refused before it is taken in here:
no clock makes that.

**Starved is not skewed.** A batch that waited (in a starved sender's Zenoh threads, in the
router, or in this diagnoser's own queue) points behind exactly as a clock behind does. What
tells them apart is the sender's own time: a skewed clock keeps its steps on schedule by that
clock, so the lag it reports for its newest step is small, and it is one robot's. A batch that
points behind is put down to starvation, and counts toward no naming (:attr:`ClockWatch.starved`),
when the sender's own lag exceeds the tolerance (its process is starved), when the fleet is in
``overload``, when :attr:`ClockWatch.crowd` robots (a quarter of the fleet, at least 3) point
behind within :data:`RECENT_S` of each other (the machine, the router or the diagnoser is starved),
or while the fleet is still in its warm-up (``settling``). Its start is when a machine is starved
most: every process begins stepping at once and the router builds its routes, and a hub whose poses
fan out to a hundred followers has its batches wait in the router before any robot is late enough
for an overload (a 100-star at one process per robot once named its master's clock behind at
t = 0.72 s so). A clock behind from the start is named once the warm-up is over.

A robot whose clock jumps back mid-run really stops sending for as long: that
reads as silence (``silent``, ``lost`` past ``lost_after``) until it speaks again.
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, field

from fdi.protocol.messages import Event

__all__ = ["CONFIRM", "CONFIRM_S", "ClockChange", "ClockWatch", "clock_event"]

#: Batches in a row that name a clock behind, or end a clock's naming.
CONFIRM = 3
#: Wall-clock seconds that the batches naming a clock behind must span at the least.
CONFIRM_S = 0.5
#: How recent a sender's newest sample must be (s) to count in the fleet's reference.
RECENT_S = 1.0


@dataclass(frozen=True, slots=True)
class ClockChange:
    """A robot's clock named off the fleet's by ``offset`` wall-clock seconds (> 0 ahead), or back on it (0)."""

    robot: str
    offset: float


@dataclass(slots=True)
class _Sender:
    newest: float = 0.0  # its newest sample
    heard: float = -1e300  # when it arrived (the diagnoser's clock)
    recent: deque[tuple[float, float]] = field(default_factory=lambda: deque(maxlen=CONFIRM))  # (arrived, sample)
    streak_since: float | None = None  # the first arrival of the samples in a row that point behind
    streak: int = 0
    named: float = 0.0  # the offset it is named with (0: on the fleet's clock)
    back: int = 0  # samples in a row within half the tolerance while named
    moved: int = 0  # samples in a row off the named offset by more than half the tolerance


class ClockWatch:
    """Each sender's clock offset from its stamps, and which robots' clocks are off the fleet's.

    Parameters
    ----------
    robots : the robots that can be named.
    tolerance : wall-clock seconds a clock may be off before it is named.
    hosts : the fleet's robot hosts, whose batches count in the fleet's reference only
        (their robots share one clock). Any other sender is no one's: ignored.
    """

    def __init__(
        self, robots: tuple[str, ...], tolerance: float, hosts: tuple[str, ...] = (), crowd: int | None = None
    ) -> None:
        self.robots = frozenset(robots)
        self.tolerance = tolerance
        #: Robots whose batches point behind at once that make it the fleet's starvation, not their clocks.
        self.crowd = crowd if crowd is not None else max(3, math.ceil(0.25 * len(robots)))
        self._known = self.robots | set(hosts)
        self._senders: dict[str, _Sender] = {}
        self._ever: dict[str, float] = {}
        #: Batches whose stamps pointed behind and that were put down to starvation, per robot.
        self.starved: dict[str, int] = {}

    def offset(self, robot: str) -> float:
        """The offset ``robot``'s clock is named with (s, > 0 ahead); 0 while it is on the fleet's."""
        s = self._senders.get(robot)
        return s.named if s is not None else 0.0

    def named(self) -> dict[str, float]:
        """Every robot whose clock is named off the fleet's now, and its offset (s)."""
        return {r: round(s.named, 4) for r, s in self._senders.items() if s.named}

    def offsets_named(self) -> dict[str, float]:
        """Every robot whose clock was named off the fleet's in the run, and the offset it was last named with."""
        return {r: round(v, 4) for r, v in self._ever.items()}

    def suspect(self, robot: str) -> bool:
        """Whether ``robot``'s batches now point to a clock behind, not named yet: its lag may be its clock's."""
        s = self._senders.get(robot)
        return s is not None and not s.named and s.streak > 0

    def _name(self, sender: str, s: _Sender, offset: float) -> ClockChange:
        s.named, s.back, s.moved, s.streak, s.streak_since = offset, 0, 0, 0, None
        if offset:
            self._ever[sender] = offset
        return ClockChange(sender, offset)

    def _reference(self, sender: str, arrived: float) -> float:
        """The fleet's sample: the median of the other senders' recent newest and the diagnoser's own 0."""
        others = [s.newest for name, s in self._senders.items() if name != sender and arrived - s.heard <= RECENT_S]
        return statistics.median([0.0, *others])

    def _crowded(self, arrived: float) -> bool:
        """Whether :attr:`crowd` robots or more, heard within :data:`RECENT_S`, have batches that point behind."""
        tol, behind = self.tolerance, 0
        for name, s in self._senders.items():
            if name in self.robots and arrived - s.heard <= RECENT_S and s.newest < -tol and not s.named:
                behind += 1
                if behind >= self.crowd:
                    return True
        return False

    def observe(
        self,
        sender: str,
        send_time: float,
        arrived: float,
        lag: float = 0.0,
        overloaded: bool = False,
        settling: bool = False,
    ) -> ClockChange | None:
        """Take one batch's stamp; the change of ``sender``'s naming it makes, if any.

        ``lag``: how late (wall-clock s) the sender's newest step started on its own clock, which it
        reports; ``overloaded``: the diagnoser has declared the fleet's overload; ``settling``: the fleet
        is in its warm-up. Any of them, or a crowd of robots behind at once, puts a batch that points
        behind down to starvation, not to a clock.
        """
        if sender not in self._known:
            return None
        s = self._senders.setdefault(sender, _Sender())
        sample = send_time - arrived
        fleet = self._reference(sender, arrived)
        s.newest, s.heard = sample, arrived
        s.recent.append((arrived, sample))
        if sender not in self.robots:
            return None
        starving = lag > self.tolerance or overloaded or settling
        if not s.named and sample < -self.tolerance and (starving or self._crowded(arrived)):
            # Its own steps are late on its own clock (the process is starved), the fleet is overloaded or
            # starting, or many robots point behind together (the machine, the router or this diagnoser is
            # starved): the stamps are right, the batches waited. A skewed clock keeps its own time and is
            # one robot's.
            s.streak, s.streak_since = 0, None
            self.starved[sender] = self.starved.get(sender, 0) + 1
            return None
        offset = max(v for _, v in s.recent)
        tol = self.tolerance
        if s.named:
            s.back = s.back + 1 if abs(sample - fleet) <= tol / 2 else 0
            s.moved = s.moved + 1 if abs(sample - s.named) > tol / 2 else 0
            if s.back >= CONFIRM:
                return self._name(sender, s, 0.0)
            if s.moved >= CONFIRM:  # off by another offset now: a second skew, or the other way
                return self._name(sender, s, offset)
            return None
        if sample > tol and sample - fleet > tol:
            return self._name(sender, s, sample)
        if sample < -tol and sample - fleet < -tol:
            if s.streak_since is None:
                s.streak_since = arrived
            s.streak += 1
            if s.streak >= CONFIRM and arrived - s.streak_since >= CONFIRM_S:
                return self._name(sender, s, offset)  # the largest of the last samples: the least delayed
        else:
            s.streak, s.streak_since = 0, None
        return None


def clock_event(robot: str, was: float, offset: float, t: float) -> Event | None:
    """The event of ``robot``'s clock named ``offset`` off the fleet's where it was ``was`` (s, > 0 ahead, 0 on it):
    ``clock`` (channel ``ahead`` or ``behind``) on a change of side, ``resumed`` (channel ``clock``) back on it,
    None for a new estimate on the same side."""
    if (was > 0) - (was < 0) == (offset > 0) - (offset < 0):
        return None
    if not offset:
        return Event("resumed", t, robot=robot, channel="clock")
    return Event("clock", t, robot=robot, channel="ahead" if offset > 0 else "behind")
