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
robot, innovation fired per robot). Two decision rules (``[diagnoser] decision``),
told in ``fdi.diagnoser.episode``: ``table`` (the pattern of the first
``decision_window`` s against the signature table) and ``local`` (default: a robot's
own innovation alarm isolates it at once, reference alarms only what no isolated
robot explains). It is ``cleared`` once its faults have ended and ``clear_after`` s were quiet.

**Timing conditions** (``late``, ``silent``, ``lost``, ``overload``), a ``link`` and a
``clock`` (:meth:`Diagnoser.clock`) are never blamed as sensor or actuator faults:
``fdi.diagnoser.conditions`` and ``fdi.diagnoser.clocks`` say what each is, what it
masks, and how time scales them. **Order of events**: ``fdi.diagnoser.order``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Iterable
from dataclasses import replace

import numpy as np

from fdi.base.scenario import DiagnoserSettings
from fdi.diagnoser.channels import Alarming, family
from fdi.diagnoser.clocks import clock_event
from fdi.diagnoser.conditions import OVERLOAD, TimingConditions
from fdi.diagnoser.detectors import RobotDetector
from fdi.diagnoser.episode import Episode
from fdi.diagnoser.fleet import FleetJudge, ResidualRows, steps_heard
from fdi.diagnoser.identify import Identifications, Identifier
from fdi.diagnoser.order import Stream, Timer, Watermark, event_order
from fdi.diagnoser.recovery import Recovery
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.silence import behind_the_fleet
from fdi.diagnoser.thresholds import Thresholds
from fdi.diagnoser.timing_rules import SHED_HOLD_S, TimingRules
from fdi.diagnoser.waiting import Waiting, WaitingSteps
from fdi.protocol.messages import Event, HostSteps, Residual

#: The smallest fleet the fleet path judges by default: below it, array operations cost more than they save.
FLEET_PATH_MIN = 16


class Diagnoser(TimingRules):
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
    vectorised : judge a quiet step of the whole fleet at once over arrays
        (``fdi.diagnoser.fleet``; the ``cusum`` and ``isum`` detectors), with the
        same verdicts. False: one residual at a time, always; None (default): for
        fleets of ``FLEET_PATH_MIN`` robots and more.
    identifier : names each isolated robot's fault (``fdi.diagnoser.identify``); None: nobody's.
    recovery : acts on the identified faults (``fdi.diagnoser.recovery``: ``recovered`` events); None: on none.
    """

    def __init__(
        self,
        table: SignatureTable,
        thresholds: Thresholds,
        settings: DiagnoserSettings,
        clock: Callable[[], float] | None = None,
        own_silence: bool = True,
        timing_scale: float = 1.0,
        vectorised: bool | None = None,
        identifier: Identifier | None = None,
        recovery: Recovery | None = None,
    ) -> None:
        self.table = table
        self.settings = settings
        self.thresholds = thresholds
        self.robots = table.robots
        self._index = {r: i for i, r in enumerate(self.robots)}
        self._detectors = {r: RobotDetector(r, thresholds, settings) for r in self.robots}
        self._streams = {r: Stream() for r in self.robots}
        self._alarming = Alarming(self.robots)
        self._silent: set[str] = set()
        self._conditions = TimingConditions(self.robots, thresholds, settings)
        self._waiting = WaitingSteps()
        if vectorised is None:
            vectorised = len(self.robots) >= FLEET_PATH_MIN
        detectors, streams = [self._detectors[r] for r in self.robots], [self._streams[r] for r in self.robots]
        fleet_path = vectorised and settings.detector in ("cusum", "isum")
        self.fleet = FleetJudge(self.robots, thresholds, settings, detectors, streams) if fleet_path else None
        #: Residuals judged one at a time (the fleet path's steps: :attr:`fleet_steps`).
        self.scalar_residuals = 0
        self._watermark_of = Watermark(len(self.robots))
        self._fleet_t = 0.0
        self._ahead = 0.0  # the most a robot's clock is named ahead (s, >= 0)
        self._shed_t = -math.inf  # the newest time of a step skipped (:meth:`skip`)
        self._timers: list[Timer] = []
        self._timer_seq = 0
        self._cursor: tuple[int, int] = (-1, -1)
        self._drained = -1  # every step up to this one is judged, or was shed (skip) or had no residual
        self._last_t = -math.inf
        self._clock = clock
        self._own_silence = own_silence
        self._scale = timing_scale
        self._silence_s = settings.silence * timing_scale
        self._lost_s = settings.lost_after * timing_scale
        self._episode: Episode | None = None
        self.events: list[Event] = []
        self.alarm_onsets: list[Event] = []
        self.received = 0
        self._ids = Identifications(identifier) if identifier is not None else None
        self.recovery = recovery if self._ids is not None else None

    # ---------------------------------------------------------------- input

    def push(self, msg: Residual) -> list[Event]:
        """Accept one residual message; return the events it made due."""
        moved: dict[str, int] = {}
        self._accept(msg, moved)
        return self._after(moved)

    def push_many(self, msgs: Iterable[Residual | ResidualRows]) -> list[Event]:
        """Accept residuals and host rows (:meth:`rows_of`) in arrival order; return the events they made due.

        The same events as pushing them one at a time (a host's rows as
        :meth:`HostSteps.residuals` gives them). A live shell (``own_silence`` False)
        declares silence itself, so nothing here depends on when a message came in a
        batch: the watermark moves, and the evaluation runs, once.
        """
        if self._own_silence:  # silence follows the fleet's clock message by message
            singles = (m for msg in msgs for m in (msg.residuals() if isinstance(msg, ResidualRows) else (msg,)))
            return [e for msg in singles for e in self.push(msg)]
        moved: dict[str, int] = {}
        for msg in msgs:
            self._accept(msg, moved)
        return self._after(moved)

    def skip(self, msgs: Iterable[Residual | ResidualRows]) -> list[Event]:
        """Take residuals and host rows unjudged (this diagnoser is too far behind): the streams move on (nobody is
        silent for them), :meth:`shed` counts them, and the fleet is in ``overload`` until :data:`SHED_HOLD_S` after."""
        moved: dict[str, int] = {}
        for i, count, heard in steps_heard(msgs, self._index):
            self._streams[self.robots[i]].shed += count
            for k, t in heard:
                self._heard(self.robots[i], k, t, moved)
                self._shed_t = max(self._shed_t, t)
        new: list[Event] = []
        self._check_overload(self._shed_t, new)
        return new + self._after(moved)

    def rows_of(self, batch: HostSteps) -> ResidualRows | None:
        """A host's batch as rows for :meth:`push_many`; None if it carries a robot outside the fleet."""
        return self._waiting.rows_of(batch, self._index)

    def _after(self, moved: dict[str, int]) -> list[Event]:
        """Move the watermark for the robots that moved, declare silence, judge what is due."""
        for r, old in moved.items():
            stream = self._streams[r]
            self._watermark_of.move(old, stream.newest_k, stream.newest_t)
        new: list[Event] = []
        if self._own_silence:
            for r in self.lagging(self.fleet_time()):
                self._silence(r)
        self._drain(self._watermark(), new)
        if self.overloaded and self._fleet_t - self._shed_t > SHED_HOLD_S:
            self._check_overload(self._fleet_t, new)  # ends, once nothing is skipped and few robots are late
        return new

    def _accept(self, msg: Residual | ResidualRows, moved: dict[str, int]) -> None:
        """A residual, or a host's rows, into the waiting steps; what the evaluation has passed is ``dropped``."""
        if isinstance(msg, ResidualRows):
            self.received += len(msg)
            msg, behind = msg.after(self._cursor)
            for i in behind:  # the evaluation has moved past them (a silent robot catching up)
                self._streams[self.robots[i]].dropped += 1
            if not len(msg):
                return
            self._waiting.add_rows(msg)
        elif (stream := self._streams.get(msg.robot)) is None:
            return
        else:
            self.received += 1
            if (msg.k, self._index[msg.robot]) <= self._cursor:
                stream.dropped += 1
                return
            self._waiting.add(self._index[msg.robot], msg)
        for i, _, heard in steps_heard((msg,), self._index):  # a robot's first and newest row, as one by one
            for k, t in heard:
                self._heard(self.robots[i], k, t, moved)

    def _heard(self, robot: str, k: int, t: float, moved: dict[str, int]) -> None:
        """A residual of step ``k`` (time ``t``) of ``robot`` is in: its stream's newest step, and silence ends."""
        stream = self._streams[robot]
        if k > stream.newest_k:
            if not stream.silent and robot not in moved:
                moved[robot] = stream.newest_k
            stream.newest_k, stream.newest_t = k, t
            if t - stream.offset > self._fleet_t:  # on the fleet's clock
                self._fleet_t = t - stream.offset
        if stream.silent:
            stream.silent = False
            self._silent.discard(robot)
            self._watermark_of.add(stream.newest_k, stream.newest_t)
            moved[robot] = stream.newest_k
            self._schedule(t, "resumed", robot)

    @property
    def overloaded(self) -> bool:
        """Whether the fleet is in ``overload`` now (it no longer keeps real time)."""
        return OVERLOAD in self._conditions.late

    def judged(self) -> int:
        """The newest step this diagnoser is done with (-1 before the first): every robot's steps up to it are judged,
        or were shed (:meth:`skip`). A shard tells the others so: one that shed its last steps still finishes."""
        return max(self._cursor[0], self._drained)

    def fleet_time(self) -> float:
        """The simulation time of the newest residual from any robot."""
        return self._fleet_t

    def lagging(self, now: float) -> list[str]:
        """Robots not yet silent whose newest residual is more than ``silence`` s before ``now``, and that nobody
        they wait for explains (:func:`~fdi.diagnoser.silence.behind_the_fleet`)."""
        limit = self._silence_s
        oldest = self._watermark_of.value()
        if now < self.settings.warmup + limit or oldest is None or now - oldest[1] + self._ahead <= limit:
            return []  # no robot still talking is behind (the oldest of them is not, on the fleet's clock)
        return behind_the_fleet(self._streams, self.table, now, limit)

    def declare_silent(self, robot: str) -> list[Event]:
        """Take ``robot`` out of the evaluation order (a live shell decides when); return the events due."""
        new: list[Event] = []
        if not self._streams[robot].silent:
            self._silence(robot)
            self._drain(self._watermark(), new)
        return new

    def clock(self, robot: str, offset: float) -> list[Event]:
        """``robot``'s clock is named ``offset`` s of simulation time ahead of the fleet's (< 0 behind, 0: on it);
        its times are then read shifted where the wall clock matters (it lags by its clock: no silence), and
        staleness at it or its followers is no link's. Returns :func:`~fdi.diagnoser.clocks.clock_event`'s event."""
        stream = self._streams[robot]
        was, stream.offset = stream.offset, offset
        self._ahead = max(0.0, *(s.offset for s in self._streams.values()))
        new: list[Event] = []
        if (event := clock_event(robot, was, offset, self._fleet_t)) is not None:
            self._emit(new, event)
        return new

    def remember(self, events: Iterable[Event]) -> None:
        """Take over the events an earlier diagnoser of this run published (a restart).

        They count in the summary as this diagnoser's own, and the episode they leave
        open goes on (:meth:`Episode.replayed`). The detectors' statistics are not
        restored: they start afresh.
        """
        mine = [e for e in events if e.robot is None or e.robot in self._index]
        self.events.extend(mine)
        self.alarm_onsets.extend(e for e in mine if e.kind == "alarm")
        self._episode = Episode.replayed(mine, self.table)

    def finish(self, judge: bool = True) -> list[Event]:
        """Evaluate everything still buffered (``judge`` False: count it in :meth:`shed`) and close an open decision."""
        new: list[Event] = []
        upto = max((s.newest_k for s in self._streams.values()), default=-1)
        for i, count in self._waiting.drop(upto, self._index) if not judge else ():  # a stop: counted, not judged
            self._streams[self.robots[i]].shed += count
        self._drain(upto, new)
        ep = self._episode
        if ep is not None and not ep.decided:
            self._decide(ep, max(self._last_t, ep.start), new, force=True)
        for event in self._ids.due(self._last_t, self._cursor[0], final=True) if self._ids is not None else ():
            self._emit(new, event)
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
        self._silent.add(robot)
        self._watermark_of.drop(s.newest_k)
        s.epoch += 1
        self._schedule(s.newest_t + self._silence_s, "silent", robot)
        self._schedule(s.newest_t + self._lost_s, "lost", robot)

    def _drain(self, upto: int, new: list[Event]) -> None:
        self._drained = max(self._drained, upto)
        for k, waiting in self._waiting.pop(upto):
            if not self._judge_fleet(k, waiting, new):
                if self.fleet is not None:
                    self.fleet.release()
                for index, _, msg in waiting.singles(self._index):
                    self._judge_one(k, index, msg, new)

    def _judge_fleet(self, k: int, waiting: Waiting, new: list[Event]) -> bool:
        """Judge a step over arrays if it is quiet; whether it was. Beside an episode the robots in alarm are judged
        one by one: the others' quiet step changes nothing it reads, and its clock ticks at robot 0's place."""
        fleet, n = self.fleet, len(self.robots)
        if fleet is None or k < fleet.resume_at or (cols := waiting.columns(n, self._index)) is None:
            return False
        t = cols.t
        if self._conditions or (self._timers and self._timers[0].t <= t) or self._silent:
            return False
        alarming = sorted(self._index[r] for r in self._alarming.robots)
        scalar = None if self._episode is None and not alarming else np.isin(np.arange(n), alarming)
        if not fleet.judge(k, cols, scalar):
            return False
        if self._ids is not None:
            self._ids.identifier.push_step(k, cols.innov, cols.ref, cols.u)
        if scalar is not None:
            if not scalar[0]:
                self._release_settled(t, new)
                self._tick(t, new)
            for index, _, msg in waiting.singles(self._index, only=alarming):
                self._judge_one(k, index, msg, new)
        self._cursor, self._last_t = (k, n - 1), t
        return True

    def _judge_one(self, k: int, index: int, msg: Residual, new: list[Event]) -> None:
        self._run_timers(msg.t, new)
        self._cursor, self._last_t = (k, index), msg.t
        self._evaluate(msg, new)

    @property
    def fleet_steps(self) -> int:
        """Steps of the whole fleet judged at once (``fdi.diagnoser.fleet``)."""
        return self.fleet.steps if self.fleet is not None else 0

    def _run_timers(self, upto: float, new: list[Event]) -> None:
        while self._timers and self._timers[0].t <= upto:
            timer = heapq.heappop(self._timers)
            s = self._streams[timer.robot]
            current = s.silent and timer.epoch == s.epoch
            if (current or timer.kind == "resumed") and self._conditions.keeps(timer.kind, timer.robot):
                continue  # a silence in an overload, the fleet's starvation: told when it ends, if it lasts
            if timer.kind == "silent" and current:
                self._emit(new, Event("silent", timer.t, robot=timer.robot))
                self._check_overload(timer.t, new)
            elif timer.kind == "lost" and current:
                self._emit(new, Event("lost", timer.t, robot=timer.robot))
                self._fire(new, timer.robot, "silence", timer.t)
                self._reroute(timer.robot, timer.t, True, new)
            elif timer.kind == "resumed":
                self._emit(new, Event("resumed", timer.t, robot=timer.robot, channel="silence"))
                self._check_overload(timer.t, new)
                self._reroute(timer.robot, timer.t, False, new)

    def _reroute(self, robot: str, t: float, lost: bool, new: list[Event]) -> None:
        """The recovery routes a lost robot's followers around it, or back (``fdi.diagnoser.recovery``); the signature
        table follows the graph it leaves."""
        if self.recovery is not None:
            events, self.table = self.recovery.rerouted(robot, t, self.table, lost)
            for event in events:
                self._emit(new, event)

    # ---------------------------------------------------------------- evaluation

    def _evaluate(self, msg: Residual, new: list[Event]) -> None:
        self.scalar_residuals += 1
        mean_stale = self._streams[msg.robot].stale_mean(msg.t, msg.stale, self.settings.late_window)
        warm = msg.t >= self.settings.warmup  # judged after it; but a late step is a timing condition from step 0
        if self._ids is not None:
            self._ids.identifier.push(self._index[msg.robot], msg.k, msg.innov, msg.ref, msg.u)
        self._track_lateness(msg, mean_stale, new, stale=warm)
        if not warm:
            return
        r = msg.robot
        detector = self._detectors[r]
        stream = self._streams[r]
        calm = detector.reference_z(msg) < self.settings.cusum_nu  # quiet since when, for a condition's end
        stream.quiet_since = (msg.t if stream.quiet_since is None else stream.quiet_since) if calm else None
        judge_reference = not self._conditions.masked(r)
        alarming = self._alarming
        if not judge_reference:
            alarming.end_family(r, "reference")
        for st in detector.update(msg, reference=judge_reference):
            onset = st.alarm and not alarming.has(r, st.channel)
            if onset:
                alarming.add(r, st.channel)
                self._fire(new, r, st.channel, msg.t)
                for event in self.recovery.alarmed(r, st.channel, st.direction, msg.t) if self.recovery else ():
                    self._emit(new, event)
            elif not st.alarm:
                alarming.discard(r, st.channel)
            ep = self._episode
            if st.direction and ep is not None and self.settings.decision == "local":
                ep.latch(r, st, msg.t, onset, self.settings.decision_window)
        self._release_settled(msg.t, new)
        self._tick(msg.t, new)

    def _fire(self, new: list[Event], robot: str, channel: str, t: float) -> None:
        onset = Event("alarm", t, robot=robot, channel=channel)
        self.alarm_onsets.append(onset)
        self._emit(new, onset)
        ep = self._episode
        if ep is None:
            masked = {self._index[m] for m in self._conditions.masked_robots()}
            ep = self._episode = Episode.opened(t, len(self.robots), masked)
            self._emit(new, Event("detected", t, robot=robot, channel=channel))
        ep.first_alarm.setdefault(robot, t)
        if not ep.decided or self.settings.decision == "local":
            ep.mark(self.table, robot, channel)
        local = family(channel) == "innovation" or channel == "silence"
        # ``local``: the evidence is the robot's own alarm (its channel), not a pattern of the fleet.
        if self.settings.decision == "local" and local and (isolated := ep.isolate(robot, channel, t)) is not None:
            self._emit(new, isolated)

    def _tick(self, t: float, new: list[Event]) -> None:
        for event in self._ids.due(t, self._cursor[0]) if self._ids is not None else ():
            self._emit(new, event)
        if self._ids is not None and self._ids.agreed:
            self._act(new)
        ep = self._episode
        if ep is None:
            return
        if not ep.decided and t >= ep.start + self.settings.decision_window:
            self._decide(ep, t, new)
        if ep.decided:
            quiet = not self._alarming and not self._silent and not self._conditions and not ep.holds_a_step()
            if not quiet:
                ep.quiet_since = None
            elif ep.quiet_since is None:
                ep.quiet_since = t
            elif t - ep.quiet_since >= self.settings.clear_after:
                self._emit(new, ep.cleared(t, self.settings.decision == "local"))
                self._episode = None
                for event in self.recovery.cleared(t) if self.recovery is not None else ():
                    self._emit(new, event)

    def _act(self, new: list[Event]) -> None:
        """The recovery's actions on the fits that agreed (``fdi.diagnoser.recovery``: its rules)."""
        assert self._ids is not None
        agreed, self._ids.agreed = self._ids.agreed, []
        calm = not self._conditions and not self._silent
        for robot, channel, answer, t in agreed:
            if self.recovery is not None and (event := self.recovery.confirmed(robot, channel, answer, t, calm)):
                self._ids.settle(robot)
                self._emit(new, event)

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
        if self._ids is not None and event.kind == "isolated" and event.robot and (ep := self._episode) is not None:
            # Its onset is looked for before the first alarm it can have caused: the episode's, unless that was of a
            # robot its fault does not reach (another fault's, maybe long before)
            first = min((t for m, t in ep.first_alarm.items() if self.table.reaches(event.robot, m)), default=ep.start)
            self._ids.isolated(event.robot, first, event.t, event.channel)

    # ---------------------------------------------------------------- reporting

    def ordered_events(self) -> list[Event]:
        """Every event so far in the defined order (:func:`event_order`)."""
        return event_order(self.events, self.robots)

    def dropped(self) -> dict[str, int]:
        """Per robot, residuals that arrived after the evaluation had moved past them."""
        return {r: s.dropped for r, s in self._streams.items()}

    def shed(self) -> dict[str, int]:
        """Per robot, the steps this diagnoser skipped to keep up (:meth:`skip`)."""
        return {r: s.shed for r, s in self._streams.items()}
