"""The timing conditions of a fleet's diagnosis: what is open, what it masks, when it ends.

**Timing conditions** are never blamed as sensor or actuator faults:

``late``
    a sample whose step started more than ``late_lag`` s after its tick, or whose
    inputs were staler than calibration saw by more than ``late_stale`` steps (or
    by ``late_stale_mean`` on average over ``late_window`` s). Stale inputs move a
    robot's real body, and everything downstream follows it, so the *reference*
    residuals of the robot and of every robot reachable from it are not judged
    until the condition has ended and they have settled (under ``cusum_nu`` sigma
    for ``late_settle`` s, or at the latest ``late_settle_max`` s after); their
    reference statistics then start afresh, and a ``resumed`` event ends the
    condition. The innovations stay judged: they compare a robot's own
    measurement with its own prediction from its own commanded input, which its
    filter knows, so stale neighbour data cannot move them, and a sensor fault
    during a timing condition is still found. In the decision the masked
    reference bits are unknown.
``silent``
    a robot whose residuals lag the fleet's by ``silence`` s leaves the watermark
    (the others are judged without waiting for it). Its samples that come after
    the evaluation has passed them are dropped (counted per robot); it rejoins,
    with ``resumed``, as soon as one of its samples is ahead of the evaluation.
``lost``
    a robot still silent ``lost_after`` s after its last residual is a fault of
    that robot: it fires its whole signature and goes to the decision.
``link``
    not a condition of its own, but what a ``late`` by ``stale`` inputs is blamed on
    when the robot's in-neighbours are talking and on time: the edges from them
    (:func:`link_sources`). The ``late`` masks as above; the ``link`` event names
    the edge, ``robot`` its receiving end and ``candidates`` its source (several
    when the receiver has several in-edges, whose ages it does not report apart).
    A source that is silent or late itself explains the staleness instead, and
    is what the diagnosis says.
``overload``
    the fleet no longer keeps real time: at least ``overload_share`` of its robots
    (and ``overload_min``) are ``late`` or ``silent`` at once. Every robot's reference
    residuals are masked until the fleet has settled again (``resumed``, channel
    ``overload``), and a robot that falls silent meanwhile is not declared ``lost``
    (a starved process is not a crashed one; one still silent when the overload
    ends is). The innovations stay judged, as under ``late``: an overloaded fleet
    blames no robot, and a sensor fault in it is still found. A robot ``late`` by
    stale inputs that an in-neighbour explains (silent, unheard or late itself) is
    not counted: its own samples keep time, and a crashed hub whose followers all
    wait for it is one fault, not an overload.

:class:`TimingConditions` holds the open conditions and decides when they begin and
end; the :class:`~fdi.diagnoser.decision.Diagnoser` emits their events and does what
they entail (masking, declaring the deferred ``lost``, restarting statistics).

Silence and loss are pauses of a process, which happen on the wall clock: a
realtime run at ``speed`` x passes ``timing_scale = speed`` to the diagnoser and
both spans are then ``speed`` times longer in simulation time (the same
wall-clock seconds at every speed). Offline the scale is 1.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass

from fdi.base.scenario import DiagnoserSettings
from fdi.diagnoser.order import Stream
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import Residual

__all__ = ["OVERLOAD", "Late", "TimingConditions", "link_sources"]

#: The key of the fleet's overload among the timing conditions (no robot is called so).
OVERLOAD = ""


@dataclass(slots=True)
class Late:
    """A timing condition at ``source`` and the robots it keeps from being judged."""

    source: str
    masked: frozenset[str]
    ended: float | None = None
    #: Late by stale inputs that an in-neighbour explains (:func:`link_sources` found no edge to blame):
    #: not counted toward the overload.
    upstream: bool = False


class TimingConditions:
    """The open timing conditions of a fleet, by their source robot (``OVERLOAD``: the whole fleet's)."""

    def __init__(self, robots: tuple[str, ...], thresholds: Thresholds, settings: DiagnoserSettings) -> None:
        self.robots, self.thresholds, self.settings = robots, thresholds, settings
        self.late: dict[str, Late] = {}
        #: Robots whose ``lost`` came during an overload: declared when it ends, if still silent.
        self.deferred_lost: set[str] = set()
        #: Robots that fell silent during an overload: out of the evaluation order, but named ``silent`` for
        #: nothing (their ``resumed`` is not told either); one still silent when it ends is lost then.
        self.starved: set[str] = set()
        self._overload_n = max(settings.overload_min, math.ceil(settings.overload_share * len(robots)))
        #: Per robot, how many open conditions mask it.
        self._masking: dict[str, int] = {}

    def __bool__(self) -> bool:
        """Whether any condition is open, or a loss waits for an overload's end."""
        return bool(self.late or self.deferred_lost)

    def reason(self, msg: Residual, mean_stale: float, ahead: float = 0.0) -> str | None:
        """Why ``msg``'s robot is late at its sample (``lag`` or ``stale``), or None; ``ahead``: wall-clock s its
        clock is named ahead of the fleet's (``fdi.diagnoser.clocks``), which its own lag counts in too."""
        s = self.settings
        calibrated = self.thresholds.stale(msg.robot)
        if msg.lag_ms - max(0.0, ahead) * 1e3 > s.late_lag * 1e3:
            return "lag"
        if msg.stale > calibrated.max + s.late_stale or mean_stale > calibrated.mean_max + s.late_stale_mean:
            return "stale"
        return None

    def track(self, robot: str, reason: str | None, t: float) -> str | None:
        """What ``robot``'s sample at ``t``, late for ``reason`` (``lag``, ``stale``) or on time (None), does to its
        condition: ``"open"`` (none is open: the caller opens one), ``"changed"`` (it ended, or its own samples
        are late now where only its inputs were: the overload is to be checked again), or None."""
        late = self.late.get(robot)
        if reason is not None:
            if late is None:
                return "open"
            late.ended = None
            if late.upstream and reason != "stale":  # its own samples late now: counted toward an overload
                late.upstream = False
                return "changed"
        elif late is not None and late.ended is None:
            late.ended = t
            return "changed"
        return None

    def keeps(self, kind: str, robot: str) -> bool:
        """Whether the overload keeps a timer of ``robot`` (``silent``, ``lost``, ``resumed``) from acting now: a
        silence in it is no robot's yet (:attr:`starved`), a loss in it is deferred (:attr:`deferred_lost`), and
        the return from a silence that was never told is not told either."""
        if kind == "resumed":
            kept = robot in self.starved
            self.starved.discard(robot)
            return kept
        if OVERLOAD not in self.late:
            return False
        (self.starved if kind == "silent" else self.deferred_lost).add(robot)
        return True

    def after_overload(self, silent: Callable[[str], bool], index: Mapping[str, int]) -> tuple[list[str], list[str]]:
        """The overload is over: the robots silent still that fell silent in it, to name ``silent`` now, and those
        whose ``lost`` came in it, to declare lost now (each in fleet order)."""
        order = index.__getitem__
        named = sorted((r for r in self.starved if silent(r)), key=order)
        lost = sorted((r for r in self.deferred_lost if silent(r)), key=order)
        self.starved.clear()
        self.deferred_lost.clear()
        return named, lost

    def open(self, source: str, masked: frozenset[str]) -> None:
        self.late[source] = Late(source, masked)
        for m in masked:
            self._masking[m] = self._masking.get(m, 0) + 1

    def masked(self, robot: str) -> bool:
        """Whether ``robot``'s reference residuals are masked by an open condition (O(1): counted as they open)."""
        return self._masking.get(robot, 0) > 0

    def masked_robots(self) -> set[str]:
        return {m for m, n in self._masking.items() if n > 0}

    def check_overload(self, t: float, silent: Callable[[str], bool], shedding: bool = False) -> list[str] | None:
        """Extend or end the fleet's overload from how many robots are late or silent; the robots if it begins now.

        A robot late only because an in-neighbour is (``Late.upstream``) is not counted. While the
        diagnoser skips steps to keep up (``shedding``) an open overload goes on.
        """
        late = self.late

        def troubled_now(r: str) -> bool:
            return (r in late and late[r].ended is None and not late[r].upstream) or silent(r)

        troubled = [r for r in self.robots if troubled_now(r)]
        fleet = self.late.get(OVERLOAD)
        if len(troubled) >= self._overload_n or shedding:
            if fleet is None:
                return troubled or list(self.robots)
            fleet.ended = None
        elif fleet is not None and fleet.ended is None:
            fleet.ended = t
        return None

    def release(self, t: float, settled: Callable[[str, float], bool]) -> Iterator[Late]:
        """Close and yield every ended condition whose masked robots have ``settled`` (or ran out of time) by ``t``."""
        for source, late in list(self.late.items()):
            ended = late.ended
            if ended is None:
                continue
            if t - ended >= self.settings.late_settle_max or all(settled(m, ended) for m in late.masked):
                del self.late[source]
                for m in late.masked:
                    self._masking[m] -= 1
                yield late


def link_sources(
    robot: str, k: int, inputs: tuple[str, ...], streams: Mapping[str, Stream], conditions: TimingConditions
) -> tuple[str, ...]:
    """The sources of the in-edges ``robot``'s stale inputs at step ``k`` are blamed on (none: not a link).

    ``inputs`` are the robot's in-neighbours. One of them explains the staleness
    itself if it is silent, has not been heard at step ``k - 1``, or is late; and
    a fleet in overload is stale everywhere. So does a clock named off the
    fleet's, the robot's or an in-neighbour's (``fdi.diagnoser.clocks``): one
    side refuses the other's messages as from the future, or takes them late.
    Otherwise every in-neighbour's edge is a candidate: the receiver reports its
    stalest input's age, not which one.
    """
    if OVERLOAD in conditions.late or any(streams[r].offset for r in (robot, *inputs)):
        return ()
    late = conditions.late

    def on_time(j: str) -> bool:
        stream = streams[j]
        return not stream.silent and stream.newest_k >= k - 1 and (j not in late or late[j].ended is not None)

    return tuple(inputs) if inputs and all(on_time(j) for j in inputs) else ()
