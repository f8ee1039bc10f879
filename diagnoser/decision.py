"""The diagnoser's decision logic: alarms -> detected -> isolated / ambiguous -> cleared.

:class:`Diagnoser` takes residual messages in any arrival order, buffers them per
robot and evaluates them in simulation-time order up to a *watermark* (the oldest
newest step among the robots still talking), so a distributed run and the
in-process simulator reach the same events. A robot that falls ``silence``
seconds behind the others is declared silent and treated as fired.

Notes
-----
Decision: the first alarm (after ``warmup``) opens an episode; every channel that
alarms within ``decision_window`` seconds is latched; then the latched pattern
(reference fired per robot, innovation fired per robot) is matched against the
signature table. The episode is ``cleared`` once every channel has been quiet for
``clear_after`` seconds.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from dataclasses import dataclass, field

from diagnoser.channels import family
from diagnoser.detectors import RobotDetector
from diagnoser.settings import DiagnoserSettings
from diagnoser.signatures import SignatureTable
from diagnoser.thresholds import Thresholds
from protocol.messages import Event, Residual


@dataclass(slots=True)
class _Episode:
    start: float
    reference: list[int]
    innovation: list[int]
    decided: bool = False
    quiet_since: float | None = None
    verdict: tuple[str | None, tuple[str, ...]] = (None, ())


@dataclass(slots=True)
class _Stream:
    heap: list[tuple[int, Residual]] = field(default_factory=list)
    newest_k: int = -1
    newest_t: float = 0.0
    done_k: int = -1
    silent: bool = False
    late: int = 0


class Diagnoser:
    """Detection and isolation over a fleet's residual streams.

    Parameters
    ----------
    table : the signature table of the fleet.
    thresholds : calibrated bands for every robot and channel.
    settings : detector and decision parameters.
    clock : wall clock for the events' ``wall`` field (0 offline).
    """

    def __init__(
        self,
        table: SignatureTable,
        thresholds: Thresholds,
        settings: DiagnoserSettings,
        clock: Callable[[], float] | None = None,
    ) -> None:
        self.table = table
        self.settings = settings
        self.robots = table.robots
        self._index = {r: i for i, r in enumerate(self.robots)}
        self._detectors = {r: RobotDetector(r, thresholds, settings) for r in self.robots}
        self._streams = {r: _Stream() for r in self.robots}
        self._alarming: dict[str, set[str]] = {r: set() for r in self.robots}
        self._clock = clock
        self._episode: _Episode | None = None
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
        if msg.k <= stream.done_k:
            stream.late += 1
            return []
        heapq.heappush(stream.heap, (msg.k, msg))
        if msg.k > stream.newest_k:
            stream.newest_k, stream.newest_t = msg.k, msg.t
        new: list[Event] = []
        self._check_silence(new)
        self._drain(self._watermark(), new)
        return new

    def finish(self) -> list[Event]:
        """Evaluate everything still buffered and close an open decision."""
        new: list[Event] = []
        self._drain(max((s.newest_k for s in self._streams.values()), default=-1), new)
        ep = self._episode
        if ep is not None and not ep.decided:
            self._decide(new)
        return new

    # ---------------------------------------------------------------- internals

    def _watermark(self) -> int:
        talking = [s.newest_k for s in self._streams.values() if not s.silent]
        return min(talking) if talking else -1

    def _check_silence(self, new: list[Event]) -> None:
        """Declare a robot silent once it lags the newest robot by ``silence`` seconds.

        Hysteresis: it speaks again only once its lag is back under half of that,
        so a robot hovering at the limit raises one ``silent`` event, not one per message.
        """
        limit = self.settings.silence
        newest = max(s.newest_t for s in self._streams.values())
        for r, s in self._streams.items():
            lag = newest - (s.newest_t if s.newest_k >= 0 else 0.0)
            if s.silent:
                if lag < limit / 2.0:
                    s.silent = False
            elif lag > limit and newest >= self.settings.warmup + limit:
                s.silent = True
                t = max(self.settings.warmup, (s.newest_t if s.newest_k >= 0 else 0.0) + limit)
                self._emit(new, Event("silent", t, robot=r))
                self._fire(new, r, "silence", t)

    def _drain(self, upto: int, new: list[Event]) -> None:
        while True:
            best: tuple[int, int, str] | None = None
            for r, s in self._streams.items():
                if s.heap and s.heap[0][0] <= upto:
                    cand = (s.heap[0][0], self._index[r], r)
                    if best is None or cand < best:
                        best = cand
            if best is None:
                return
            stream = self._streams[best[2]]
            _, msg = heapq.heappop(stream.heap)
            stream.done_k = msg.k
            self._evaluate(msg, new)

    def _evaluate(self, msg: Residual, new: list[Event]) -> None:
        if msg.t < self.settings.warmup:
            return
        states = self._detectors[msg.robot].update(msg)
        alarming = self._alarming[msg.robot]
        for st in states:
            if st.alarm and st.channel not in alarming:
                alarming.add(st.channel)
                self._fire(new, msg.robot, st.channel, msg.t)
            elif not st.alarm:
                alarming.discard(st.channel)
        self._tick(msg.t, new)

    def _fire(self, new: list[Event], robot: str, channel: str, t: float) -> None:
        onset = Event("alarm", t, robot=robot, channel=channel)
        self.alarm_onsets.append(onset)
        self._emit(new, onset)
        ep = self._episode
        if ep is None:
            n = len(self.robots)
            ep = self._episode = _Episode(t, [0] * n, [0] * n)
            self._emit(new, Event("detected", t, robot=robot, channel=channel))
        if ep.decided:
            return
        i = self._index[robot]
        if channel == "silence":
            ep.reference[i] = ep.innovation[i] = 1
        elif family(channel) == "reference":
            ep.reference[i] = 1
        else:
            ep.innovation[i] = 1

    def _tick(self, t: float, new: list[Event]) -> None:
        ep = self._episode
        if ep is None:
            return
        if not ep.decided and t >= ep.start + self.settings.decision_window:
            self._decide(new)
        if ep.decided:
            quiet = not any(self._alarming.values()) and not any(s.silent for s in self._streams.values())
            if not quiet:
                ep.quiet_since = None
            elif ep.quiet_since is None:
                ep.quiet_since = t
            elif t - ep.quiet_since >= self.settings.clear_after:
                robot, candidates = ep.verdict
                self._emit(new, Event("cleared", t, robot=robot, candidates=candidates))
                self._episode = None

    def _decide(self, new: list[Event]) -> None:
        ep = self._episode
        assert ep is not None
        ep.decided = True
        ref, innov = tuple(ep.reference), tuple(ep.innovation)
        m = self.table.match(ref, innov)
        t = ep.start + self.settings.decision_window
        ep.verdict = (m.isolated, m.candidates)
        if m.isolated is not None:
            self._emit(new, Event("isolated", t, robot=m.isolated, candidates=m.candidates, signature=ref + innov))
        else:
            self._emit(new, Event("ambiguous", t, candidates=m.candidates, signature=ref + innov))

    def _emit(self, new: list[Event], event: Event) -> None:
        if self._clock is not None:
            event = Event(
                event.kind, event.t, event.robot, event.candidates, event.signature, event.channel, self._clock()
            )
        self.events.append(event)
        new.append(event)

    # ---------------------------------------------------------------- reporting

    def late_messages(self) -> dict[str, int]:
        return {r: s.late for r, s in self._streams.items()}


def diagnose_stream(
    residuals: list[Residual] | tuple[Residual, ...],
    table: SignatureTable,
    thresholds: Thresholds,
    settings: DiagnoserSettings,
) -> Diagnoser:
    """Run a diagnoser over a finished stream of residuals (simulator or recording)."""
    d = Diagnoser(table, thresholds, settings)
    for msg in residuals:
        d.push(msg)
    d.finish()
    return d
