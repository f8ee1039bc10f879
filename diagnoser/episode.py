"""A fault episode: from the alarm that opens it (``detected``) to ``cleared``, with its pattern and verdict.

:class:`Episode` holds what the decision rules of ``fdi.diagnoser.decision`` read
and write: which robots' reference and innovation channels fired, which bits are
unknown (masked by a timing condition), the ``local`` rule's isolations and the
``isum`` steps they latch, and the verdict. Its methods return the events they
decide; the :class:`~fdi.diagnoser.decision.Diagnoser` stamps and emits them.
Pure: no clock, no I/O.

**The decision rules** (``[diagnoser] decision``), over the pattern of the episode:

``table``
    The pattern of the first ``decision_window`` seconds is matched against the
    signature table, robots whose residuals were not judged during the window
    counting as unknown bits: an exact match is ``isolated``, anything else
    ``ambiguous`` with the nearest signatures' robots as candidates.
``local`` (default)
    The innovation family is local (a robot's own measurement against its own
    prediction from its own command): an innovation alarm of robot ``j`` isolates
    ``j`` at once, in any episode and for every robot it happens to (two faults at
    once are two isolations). Reference alarms propagate, so they are only
    decided if no isolated robot explains them: ``decision_window`` s after the
    first alarm, the reference bits outside the reach of every isolated robot are
    explained by the robots whose reach covers them. While one of those has not
    itself fired, the pattern waits for it, up to ``decision_window_max`` s (a
    fault that shows downstream first). Then the one covering robot that fired is
    ``isolated``; otherwise the verdict is ``ambiguous``, its candidates the
    covering robots, or, when no single robot covers the bits, the most upstream
    fired robots (a multiple-fault hypothesis). A run that ends while a pattern
    waits leaves it ``ambiguous``, its candidates the covering robots.

**Cleared.** An episode is ``cleared`` once every channel has been quiet, and no
timing condition active, for ``clear_after`` seconds, and, with ``local``, no
isolated robot still holds a *latched* step. A sensor bias that stays on is
absorbed by the filter within a second: the innovations go quiet while the fault
is still there. So an ``isum`` alarm latches the side it crossed on; only a
later, new alarm on the other side of the same channel (the reverse transient of
the bias ending) releases it (``fdi.diagnoser.episode.Episode.latch``).
``cleared`` therefore means: every fault of the episode has been seen to end, and
nothing has alarmed for ``clear_after`` s since. An actuator fault shows only
while its robot is commanded to accelerate or turn, on alternating sides: one
whose evidence pauses for ``clear_after`` s can be cleared, and is detected again
when the evidence returns.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

from fdi.diagnoser.channels import ISUM, family
from fdi.diagnoser.detectors import ChannelState
from fdi.diagnoser.signatures import SignatureTable
from fdi.protocol.messages import Event

__all__ = ["Episode"]


@dataclass(slots=True)
class Episode:
    """One episode of a fleet's diagnosis (``reference``/``innovation``: a fired bit per robot, fleet order)."""

    start: float
    reference: list[int]
    innovation: list[int]
    unknown: set[int] = field(default_factory=set)
    decided: bool = False
    quiet_since: float | None = None
    verdict: tuple[str | None, tuple[str, ...]] = (None, ())
    #: ``local``: robots isolated by their own innovation alarms, in order.
    isolated: list[str] = field(default_factory=list)
    #: ``local``: per isolated robot, the ``isum`` channels holding a step (channel -> side; 0 either).
    latched: dict[str, dict[str, int]] = field(default_factory=dict)
    #: ``local``: when each robot was isolated (its steps latch for ``decision_window`` s after).
    isolated_at: dict[str, float] = field(default_factory=dict)
    #: Each robot's first alarm in the episode (s): identification looks for a fault's onset before the first of
    #: the robots it reaches.
    first_alarm: dict[str, float] = field(default_factory=dict)

    @classmethod
    def opened(cls, t: float, robots: int, unknown: set[int] | None = None) -> Episode:
        """A new episode at ``t`` over a fleet of ``robots``, with ``unknown`` reference bits."""
        return cls(t, [0] * robots, [0] * robots, set(unknown or ()))

    @classmethod
    def replayed(cls, events: Iterable[Event], table: SignatureTable) -> Episode | None:
        """The episode ``events`` (an earlier diagnoser's, in order) leave open, if any.

        A decided one keeps its verdict until it is cleared (so a fault still on is
        not detected and isolated a second time), an undecided one is decided when
        its window closes, with the alarms it had.
        """
        ep: Episode | None = None
        for e in events:
            if e.kind == "alarm":
                if ep is not None and not ep.decided and e.robot is not None and e.channel is not None:
                    ep.mark(table, e.robot, e.channel)
            elif e.kind == "detected":  # it names the alarm that opened it (published just before it)
                ep = cls.opened(e.t, len(table.robots))
                if e.robot is not None and e.channel is not None:
                    ep.mark(table, e.robot, e.channel)
            elif e.kind == "isolated" and ep is not None and e.channel is not None and e.robot is not None:
                ep.remember_isolation(e.robot, e.channel, e.t)  # a local isolation (it names its alarm)
            elif e.kind in ("isolated", "ambiguous") and ep is not None:
                ep.decided, ep.verdict = True, (e.robot, e.candidates)
            elif e.kind == "cleared":
                ep = None
        return ep

    def mark(self, table: SignatureTable, robot: str, channel: str) -> None:
        """Put an alarm of ``robot`` on ``channel`` into the pattern."""
        i = table.index(robot)
        if channel == "silence":
            # A lost robot explains everything downstream of it: its whole (sensor) signature.
            for m in table.reach(robot):
                self.reference[table.index(m)] = 1
            self.innovation[i] = 1
        elif family(channel) == "reference":
            self.reference[i] = 1
        else:
            self.innovation[i] = 1

    def isolate(self, robot: str, channel: str, t: float) -> Event | None:
        """``local``: the robot's own alarm (innovation, or lost) isolates it, once per episode."""
        if robot in self.isolated:
            return None
        self.isolated.append(robot)
        self.isolated_at[robot] = t
        return Event("isolated", t, robot=robot, channel=channel, candidates=(robot,))

    def remember_isolation(self, robot: str, channel: str, t: float) -> None:
        """A local isolation an earlier diagnoser published (a restart): its step latched, released by either side."""
        self.isolated.append(robot)
        self.isolated_at[robot] = t
        if channel in ISUM:
            self.latched.setdefault(robot, {})[channel] = 0

    def latch(self, robot: str, st: ChannelState, t: float, onset: bool, window: float) -> None:
        """Hold an isolated robot's ``isum`` step until the bias is seen to end.

        The step latches the side it first crossed on within ``window`` s
        (``decision_window``) of the robot's isolation. A bias step's own response has a
        reverse lobe (the filter first takes part of the jump for velocity, then
        overshoots back), so only a later *new* alarm on the other side of the same
        channel releases it: the transient of the bias ending. A bias that ends within
        ``window`` s of its isolation therefore stays latched.
        """
        if robot not in self.isolated:
            return
        held = self.latched.setdefault(robot, {})
        side = held.get(st.channel)
        latching = t <= self.isolated_at.get(robot, -math.inf) + window
        if side is None:
            if latching:
                held[st.channel] = st.direction
        elif onset and not latching and side in (0, -st.direction):
            del held[st.channel]

    def decide_table(self, table: SignatureTable, t: float) -> Event:
        """``table``: the whole pattern matched against the signature table, unknown bits as such."""
        self.decided = True
        ref, innov = tuple(self.reference), tuple(self.innovation)
        m = table.match(ref, innov, frozenset(self.unknown))
        self.verdict = (m.isolated, m.candidates)
        if m.isolated is not None:
            return Event("isolated", t, robot=m.isolated, candidates=m.candidates, signature=ref + innov)
        return Event("ambiguous", t, candidates=m.candidates, signature=ref + innov)

    def decide_reference(self, table: SignatureTable, t: float, waited_enough: bool, force: bool) -> Event | None:
        """``local``: decide the reference bits no isolated robot explains, or wait for a robot upstream.

        ``waited_enough``: ``decision_window_max`` has passed since the episode opened.
        ``force``: the run is over, decide now (a pattern still waiting is ``ambiguous``).
        Returns the verdict's event, or None (nothing to decide, or still waiting).
        """
        robots = table.robots
        fired = [r for i, r in enumerate(robots) if self.reference[i] or self.innovation[i]]
        cover = table.cover((r for i, r in enumerate(robots) if self.reference[i]), self.isolated, fired)
        if not cover.unexplained:
            self.decided = True
            return None
        waiting = cover.upstream_silent and not waited_enough
        if waiting and not force:
            return None
        self.decided = True
        signature = tuple(self.reference) + tuple(self.innovation)
        if cover.source is not None and not waiting:  # (a run that ends while it waits leaves it ambiguous)
            self.verdict = (cover.source, (cover.source,))
            return Event("isolated", t, robot=cover.source, candidates=(cover.source,), signature=signature)
        candidates = cover.covering
        if not candidates:  # no single robot explains it: the most upstream robots that fired, together
            candidates = tuple(r for r in robots if r in cover.unexplained and not any(
                r in table.reach(o) for o in cover.unexplained if o != r))  # fmt: skip
        self.verdict = (None, candidates)
        return Event("ambiguous", t, candidates=candidates, signature=signature)

    def holds_a_step(self) -> bool:
        """Whether an isolated robot still holds a latched ``isum`` step (the fault is not seen to end)."""
        return any(self.latched.values())

    def cleared(self, t: float, local: bool) -> Event:
        """The episode's end: ``cleared``, naming whom it blamed."""
        robot, candidates = self.verdict
        if local:
            blamed = tuple(dict.fromkeys((*self.isolated, *([robot] if robot else []), *candidates)))
            robot, candidates = (blamed[0] if len(blamed) == 1 else None), blamed
        return Event("cleared", t, robot=robot, candidates=candidates)
