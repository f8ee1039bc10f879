"""The diagnoser's decision logic: alarms -> detected -> isolated / ambiguous -> cleared, and timing.

:class:`Diagnoser` takes residual messages in any arrival order, buffers them per
robot and evaluates them in simulation-time order (step, then fleet order) up to a
*watermark*, the oldest newest step among the robots still talking. A distributed
run and the in-process simulator therefore reach the same events from the same
residuals, whatever order they arrive in.

Notes
-----
**Faults.** The first alarm (after ``warmup``) opens an episode (``detected``);
every channel that alarms in it is marked in its pattern (reference fired per
robot, innovation fired per robot). Two decision rules (``[diagnoser] decision``):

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
``overload``
    the fleet no longer keeps real time: at least ``overload_share`` of its robots
    (and ``overload_min``) are ``late`` or ``silent`` at once. Every robot's reference
    residuals are masked until the fleet has settled again (``resumed``, channel
    ``overload``), and a robot that falls silent meanwhile is not declared ``lost``
    (a starved process is not a crashed one; one still silent when the overload
    ends is). The innovations stay judged, as under ``late``: an overloaded fleet
    blames no robot, and a sensor fault in it is still found.

Silence and loss are pauses of a process, which happen on the wall clock: a
realtime run at ``speed`` x passes ``timing_scale = speed`` and both spans are
then ``speed`` times longer in simulation time (the same wall-clock seconds at
every speed). Offline the scale is 1.

**Order of events**: ``fdi.diagnoser.order``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

from fdi.base.scenario import DiagnoserSettings
from fdi.diagnoser.channels import family
from fdi.diagnoser.detectors import RobotDetector
from fdi.diagnoser.episode import Episode
from fdi.diagnoser.order import Stream, Timer, Watermark, event_order
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import Event, Residual

#: The key of the fleet's overload among the timing conditions (no robot is called so).
OVERLOAD = ""


@dataclass(slots=True)
class _Late:
    """A timing condition at ``source`` and the robots it keeps from being judged."""

    source: str
    masked: frozenset[str]
    ended: float | None = None


class Diagnoser:
    """Detection and isolation over a fleet's residual streams.

    Parameters
    ----------
    table : the signature table of the fleet.
    thresholds : calibrated bands (and staleness) for every robot and channel.
    settings : detector, decision and timing parameters.
    clock : wall clock for the events' ``wall`` field (0 offline).
    own_silence : declare silence from the residuals alone (offline: the fleet's
        clock is its newest residual). A live shell passes False and calls
        :meth:`declare_silent` itself once a robot has lagged long enough on the wall clock.
    timing_scale : simulation seconds per wall-clock second of the run (the
        realtime speed; 1 offline): ``silence`` and ``lost_after`` are scaled by it.
    """

    def __init__(
        self,
        table: SignatureTable,
        thresholds: Thresholds,
        settings: DiagnoserSettings,
        clock: Callable[[], float] | None = None,
        own_silence: bool = True,
        timing_scale: float = 1.0,
    ) -> None:
        self.table = table
        self.settings = settings
        self.thresholds = thresholds
        self.robots = table.robots
        self._index = {r: i for i, r in enumerate(self.robots)}
        self._reach = {r: table.reach(r) for r in self.robots}
        self._detectors = {r: RobotDetector(r, thresholds, settings) for r in self.robots}
        self._streams = {r: Stream() for r in self.robots}
        self._alarming: dict[str, set[str]] = {r: set() for r in self.robots}
        #: Open timing conditions by their source robot (``OVERLOAD``: the whole fleet's).
        self._late: dict[str, _Late] = {}
        #: Robots whose ``lost`` came during an overload: declared when it ends, if still silent.
        self._deferred_lost: set[str] = set()
        self._overload_n = max(settings.overload_min, math.ceil(settings.overload_share * len(self.robots)))
        self._heap: list[tuple[int, int, int, Residual]] = []  # (k, fleet index, arrival order, msg)
        self._watermark_of = Watermark(len(self.robots))
        self._fleet_t = 0.0
        self._timers: list[Timer] = []
        self._timer_seq = 0
        self._order = 0
        self._cursor: tuple[int, int] = (-1, -1)
        self._last_t = -math.inf
        self._clock = clock
        self._own_silence = own_silence
        self._silence_s = settings.silence * timing_scale
        self._lost_s = settings.lost_after * timing_scale
        self._episode: Episode | None = None
        self.events: list[Event] = []
        self.alarm_onsets: list[Event] = []
        self.received = 0

    # ---------------------------------------------------------------- input

    def push(self, msg: Residual) -> list[Event]:
        """Accept one residual message; return the events it made due."""
        stream = self._streams.get(msg.robot)
        if stream is None:
            return []
        self.received += 1
        if (msg.k, self._index[msg.robot]) <= self._cursor:
            stream.dropped += 1  # the evaluation has moved past it (a silent robot catching up)
            return []
        self._order += 1
        heapq.heappush(self._heap, (msg.k, self._index[msg.robot], self._order, msg))
        if msg.k > stream.newest_k:
            if not stream.silent:
                self._watermark_of.move(stream.newest_k, msg.k, msg.t)
            stream.newest_k, stream.newest_t = msg.k, msg.t
            self._fleet_t = max(self._fleet_t, msg.t)
        if stream.silent:
            stream.silent = False
            self._watermark_of.add(stream.newest_k, stream.newest_t)
            self._schedule(msg.t, "resumed", msg.robot)
        new: list[Event] = []
        if self._own_silence:
            for r in self.lagging(self.fleet_time()):
                self._silence(r)
        self._drain(self._watermark(), new)
        return new

    def judged(self) -> int:
        """The step of the newest residual judged (-1 before the first): every robot's earlier steps are judged."""
        return self._cursor[0]

    def fleet_time(self) -> float:
        """The simulation time of the newest residual from any robot."""
        return self._fleet_t

    def lagging(self, now: float) -> list[str]:
        """Robots not yet silent whose newest residual is more than ``silence`` s before ``now``.

        A robot downstream of one that is silent or lagging is not: it is waiting for
        that one's messages (and says so, as staleness, once it stops waiting).
        """
        limit = self._silence_s
        oldest = self._watermark_of.value()
        if now < self.settings.warmup + limit or oldest is None or now - oldest[1] <= limit:
            return []  # no robot still talking is behind (the oldest of them is not)
        behind = {r for r, s in self._streams.items() if s.silent or now - s.newest_t > limit}
        return [
            r
            for r in self.robots
            if r in behind and not self._streams[r].silent and not any(r in self._reach[j] for j in behind if j != r)
        ]

    def declare_silent(self, robot: str) -> list[Event]:
        """Take ``robot`` out of the evaluation order (a live shell decides when); return the events due."""
        new: list[Event] = []
        if not self._streams[robot].silent:
            self._silence(robot)
            self._drain(self._watermark(), new)
        return new

    def remember(self, events: Iterable[Event]) -> None:
        """Take over the events an earlier diagnoser of this run published (a restart).

        They count in the summary as this diagnoser's own, and the episode they leave
        open goes on: a decided one keeps its verdict until it is cleared (so a fault
        still on is not detected and isolated a second time), an undecided one is
        decided when its window closes, with the alarms it had. The detectors'
        statistics are not restored: they start afresh.
        """
        ep: Episode | None = None
        for e in events:
            if e.robot is not None and e.robot not in self._index:
                continue
            self.events.append(e)
            if e.kind == "alarm":
                self.alarm_onsets.append(e)
                if ep is not None and not ep.decided and e.robot is not None and e.channel is not None:
                    ep.mark(self.table, e.robot, e.channel)
            elif e.kind == "detected":  # it names the alarm that opened it (published just before it)
                ep = Episode.opened(e.t, len(self.robots))
                if e.robot is not None and e.channel is not None:
                    ep.mark(self.table, e.robot, e.channel)
            elif e.kind == "isolated" and ep is not None and e.channel is not None and e.robot is not None:
                ep.remember_isolation(e.robot, e.channel, e.t)  # a local isolation (it names its alarm)
            elif e.kind in ("isolated", "ambiguous") and ep is not None:
                ep.decided, ep.verdict = True, (e.robot, e.candidates)
            elif e.kind == "cleared":
                ep = None
        self._episode = ep

    def finish(self) -> list[Event]:
        """Evaluate everything still buffered and close an open decision."""
        new: list[Event] = []
        self._drain(max((s.newest_k for s in self._streams.values()), default=-1), new)
        ep = self._episode
        if ep is not None and not ep.decided:
            self._decide(ep, max(self._last_t, ep.start), new, force=True)
        return new

    # ---------------------------------------------------------------- order

    def _watermark(self) -> int:
        oldest = self._watermark_of.value()
        return oldest[0] if oldest is not None else -1

    def _schedule(self, t: float, kind: str, robot: str) -> None:
        self._timer_seq += 1
        heapq.heappush(self._timers, Timer(t, self._timer_seq, kind, robot, self._streams[robot].epoch))

    def _silence(self, robot: str) -> None:
        s = self._streams[robot]
        s.silent = True
        self._watermark_of.drop(s.newest_k)
        s.epoch += 1
        self._schedule(s.newest_t + self._silence_s, "silent", robot)
        self._schedule(s.newest_t + self._lost_s, "lost", robot)

    def _drain(self, upto: int, new: list[Event]) -> None:
        heap = self._heap
        while heap and heap[0][0] <= upto:
            k, index, _, msg = heapq.heappop(heap)
            self._run_timers(msg.t, new)
            self._cursor = (k, index)
            self._last_t = msg.t
            self._evaluate(msg, new)

    def _run_timers(self, upto: float, new: list[Event]) -> None:
        while self._timers and self._timers[0].t <= upto:
            timer = heapq.heappop(self._timers)
            s = self._streams[timer.robot]
            current = s.silent and timer.epoch == s.epoch
            if timer.kind == "silent" and current:
                self._emit(new, Event("silent", timer.t, robot=timer.robot))
                self._check_overload(timer.t, new)
            elif timer.kind == "lost" and current and OVERLOAD in self._late:
                self._deferred_lost.add(timer.robot)  # starved by the overload, maybe: not a fault yet
            elif timer.kind == "lost" and current:
                self._emit(new, Event("lost", timer.t, robot=timer.robot))
                self._fire(new, timer.robot, "silence", timer.t)
            elif timer.kind == "resumed":
                self._emit(new, Event("resumed", timer.t, robot=timer.robot, channel="silence"))
                self._check_overload(timer.t, new)

    # ---------------------------------------------------------------- evaluation

    def _evaluate(self, msg: Residual, new: list[Event]) -> None:
        mean_stale = self._stale_mean(msg)
        if msg.t < self.settings.warmup:
            return
        r = msg.robot
        self._track_lateness(msg, mean_stale, new)
        detector = self._detectors[r]
        stream = self._streams[r]
        if detector.reference_z(msg) < self.settings.cusum_nu:
            if stream.quiet_since is None:
                stream.quiet_since = msg.t
        else:
            stream.quiet_since = None
        judge_reference = not self._masked(r)
        alarming = self._alarming[r]
        if not judge_reference:
            alarming.difference_update([c for c in alarming if family(c) == "reference"])
        for st in detector.update(msg, reference=judge_reference):
            onset = st.alarm and st.channel not in alarming
            if onset:
                alarming.add(st.channel)
                self._fire(new, r, st.channel, msg.t)
            elif not st.alarm:
                alarming.discard(st.channel)
            ep = self._episode
            if st.direction and ep is not None and self.settings.decision == "local":
                ep.latch(r, st, msg.t, onset, self.settings.decision_window)
        self._release_settled(msg.t, new)
        self._tick(msg.t, new)

    def _stale_mean(self, msg: Residual) -> float:
        """Mean staleness of the robot's last ``late_window`` seconds (0 until it has a full window)."""
        window = self.settings.late_window
        stream = self._streams[msg.robot]
        if stream.first_t is None:
            stream.first_t = msg.t
        recent = stream.recent_stale
        recent.append((msg.t, msg.stale))
        stream.stale_sum += msg.stale
        while recent[0][0] <= msg.t - window:
            stream.stale_sum -= recent.popleft()[1]
        return stream.stale_sum / len(recent) if msg.t - stream.first_t >= window else 0.0

    def _track_lateness(self, msg: Residual, mean_stale: float, new: list[Event]) -> None:
        """Open, extend or end the timing condition of ``msg``'s robot from its own sample."""
        s = self.settings
        calibrated = self.thresholds.stale(msg.robot)
        reason = None
        if msg.lag_ms > s.late_lag * 1e3:
            reason = "lag"
        elif msg.stale > calibrated.max + s.late_stale or mean_stale > calibrated.mean_max + s.late_stale_mean:
            reason = "stale"
        late = self._late.get(msg.robot)
        if reason is not None:
            if late is None:
                event = Event("late", msg.t, robot=msg.robot, channel=reason)
                self._open_late(msg.robot, self._reach[msg.robot], event, new)
                self._check_overload(msg.t, new)
            else:
                late.ended = None
        elif late is not None and late.ended is None:
            late.ended = msg.t
            self._check_overload(msg.t, new)

    def _open_late(self, source: str, masked: frozenset[str], event: Event, new: list[Event]) -> None:
        """A timing condition begins at ``source``: ``masked``'s reference residuals are not judged meanwhile."""
        self._late[source] = _Late(source, masked)
        self._emit(new, event)
        ep = self._episode
        if ep is not None and not ep.decided:
            ep.unknown |= {self._index[m] for m in masked}  # reference bits

    def _check_overload(self, t: float, new: list[Event]) -> None:
        """Declare the fleet's overload, or mark its end, from how many robots are late or silent now."""
        troubled = [
            r for r in self.robots if (r in self._late and self._late[r].ended is None) or self._streams[r].silent
        ]
        fleet = self._late.get(OVERLOAD)
        if len(troubled) >= self._overload_n:
            if fleet is None:
                event = Event("overload", t, candidates=tuple(troubled), channel="timing")
                self._open_late(OVERLOAD, frozenset(self.robots), event, new)
            else:
                fleet.ended = None
        elif fleet is not None and fleet.ended is None:
            fleet.ended = t

    def _masked(self, robot: str) -> bool:
        return any(robot in late.masked for late in self._late.values())

    def _settled(self, robot: str, t: float, ended: float) -> bool:
        """Whether ``robot``'s reference residuals have stayed quiet for ``late_settle`` s since ``ended``."""
        since = self._streams[robot].quiet_since
        return since is not None and t - max(since, ended) >= self.settings.late_settle

    def _release_settled(self, t: float, new: list[Event]) -> None:
        for source, late in list(self._late.items()):
            ended = late.ended
            if ended is None:
                continue
            if t - ended >= self.settings.late_settle_max or all(self._settled(m, t, ended) for m in late.masked):
                del self._late[source]
                if source == OVERLOAD:
                    self._emit(new, Event("resumed", t, channel="overload"))
                    for r in sorted(self._deferred_lost, key=self._index.__getitem__):
                        if self._streams[r].silent:  # silent still, now that the fleet keeps time: lost
                            self._schedule(t, "lost", r)
                    self._deferred_lost.clear()
                else:
                    self._emit(new, Event("resumed", t, robot=source, channel="late"))
                for m in late.masked:
                    if not self._masked(m):
                        self._detectors[m].reset_reference()

    def _fire(self, new: list[Event], robot: str, channel: str, t: float) -> None:
        onset = Event("alarm", t, robot=robot, channel=channel)
        self.alarm_onsets.append(onset)
        self._emit(new, onset)
        ep = self._episode
        if ep is None:
            masked = {self._index[m] for late in self._late.values() for m in late.masked}
            ep = self._episode = Episode.opened(t, len(self.robots), masked)
            self._emit(new, Event("detected", t, robot=robot, channel=channel))
        if not ep.decided or self.settings.decision == "local":
            ep.mark(self.table, robot, channel)
        local = family(channel) == "innovation" or channel == "silence"
        # ``local``: the evidence is the robot's own alarm (its channel), not a pattern of the fleet.
        if self.settings.decision == "local" and local and (isolated := ep.isolate(robot, channel, t)) is not None:
            self._emit(new, isolated)

    def _tick(self, t: float, new: list[Event]) -> None:
        ep = self._episode
        if ep is None:
            return
        if not ep.decided and t >= ep.start + self.settings.decision_window:
            self._decide(ep, t, new)
        if ep.decided:
            quiet = (
                not any(self._alarming.values())
                and not any(s.silent for s in self._streams.values())
                and not self._late
                and not ep.holds_a_step()
            )
            if not quiet:
                ep.quiet_since = None
            elif ep.quiet_since is None:
                ep.quiet_since = t
            elif t - ep.quiet_since >= self.settings.clear_after:
                self._emit(new, ep.cleared(t, self.settings.decision == "local"))
                self._episode = None

    def _decide(self, ep: Episode, t: float, new: list[Event], force: bool = False) -> None:
        """The episode's decision by the scenario's rule (``force``: the run is over)."""
        s = self.settings
        if s.decision == "local":
            verdict = ep.decide_reference(self.table, t, t >= ep.start + s.decision_window_max, force)
        else:
            verdict = ep.decide_table(self.table, ep.start + s.decision_window)
        if verdict is not None:
            self._emit(new, verdict)

    def _emit(self, new: list[Event], event: Event) -> None:
        if self._clock is not None:
            event = replace(event, wall=self._clock())
        self.events.append(event)
        new.append(event)

    # ---------------------------------------------------------------- reporting

    def ordered_events(self) -> list[Event]:
        """Every event so far in the defined order (:func:`event_order`)."""
        return event_order(self.events, self.robots)

    def dropped(self) -> dict[str, int]:
        """Per robot, residuals that arrived after the evaluation had moved past them."""
        return {r: s.dropped for r, s in self._streams.items()}
