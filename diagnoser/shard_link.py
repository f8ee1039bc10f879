"""A diagnoser shard on the bus (``[deploy] diagnoser_shards``): what it tells the other shards and hears of them.

Each shard publishes, on its own key ``fdi/<fleet>/shard/<diagnoser>`` and in this order, the events it
judges, its progress (the newest step it has judged) and at the end its summary. From one
publisher on one key they arrive in that order, so when a shard hears that another has judged
step ``k`` it has heard every verdict of it up to ``k``.

**Lockstep between shards.** A shard judges step ``k`` only once every other shard has judged
``k - LOOKAHEAD - 1`` (:data:`~fdi.diagnoser.shards.LOOKAHEAD`, :meth:`ShardLink.turn`,
:meth:`~fdi.diagnoser.shards.ShardDiagnoser.release`), and is told their events of those steps first:
a verdict upstream of a cut edge reaches it before it decides the alarms that verdict explains, as
in ``diagnose_sharded``. No two shards wait for each other: each waits for steps before its own.

**The fleet's diagnosis.** The first shard (``diagnoser``) also merges (:class:`LiveMerge`): every
shard's events, its own included, are released in event order once every shard has judged past
them, folded into the fleet's (:class:`~fdi.diagnoser.shards.Fold`), and published on
``fdi/<fleet>/diagnosis``, where deploy, the recorder and the viewers read them as one diagnoser's.
At the end it waits for every shard's summary and merges them (:func:`merged_summary`).

**A standby per shard** (``[deploy] diagnosers`` with shards: ``diagnoser-s2-2`` beside ``diagnoser-s2``). The
shard key is the shard's, not the process's: both diagnosers of a shard judge its robots and hear the other
shards, and only the active one (``fdi.diagnoser.standby``, within the shard) publishes on it. A standby hears
its shard's key too, so on taking over it publishes the events it judged that its predecessor did not, then
its progress, and at the end its summary unless its predecessor's came. The first shard's standby merges as
its first does, and publishes the fleet's diagnosis only once it is active (``fdi.diagnoser.process``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import zenoh

from fdi.base.fault import Fault
from fdi.diagnoser.shards import LOOKAHEAD, Fold, ShardDiagnoser, explained_of
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.standby import Roles
from fdi.diagnoser.summary import summarize
from fdi.errors import ProtocolError
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.diagnosers import shard_names
from fdi.protocol.meaning import RunBounds
from fdi.protocol.messages import Event, Progress, Summary
from fdi.protocol.receive import receive

__all__ = ["LiveMerge", "ShardLink", "merged_summary", "notifier"]

log = logging.getLogger("fdi.diagnoser")

#: Wall-clock seconds the first shard waits for the others' summaries once its own run is over.
SUMMARIES_S = 30.0


class LiveMerge:
    """Every shard's events, released in event order once every shard has judged past them, folded into the fleet's."""

    def __init__(self, shards: tuple[str, ...], robots: tuple[str, ...]) -> None:
        self._robots = robots
        self._rank = {name: i for i, name in enumerate(shards)}
        self._at = dict.fromkeys(shards, -math.inf)  # each shard's newest judged time
        self._pending: list[tuple[Event, int]] = []
        self._fold = Fold()

    def add(self, shard: str, events: Iterable[Event]) -> None:
        self._pending.extend((e, self._rank[shard]) for e in events)

    def progressed(self, shard: str, t: float) -> None:
        self._at[shard] = max(self._at[shard], t)

    def finished(self, shard: str) -> None:
        self._at[shard] = math.inf

    def due(self) -> list[Event]:
        """The fleet's events every shard has judged past, in order."""
        limit = min(self._at.values())
        ready = [p for p in self._pending if p[0].t <= limit]
        if not ready:
            return []
        self._pending = [p for p in self._pending if p[0].t > limit]
        return self._fold.ordered(ready, self._robots)


class ShardLink:
    """One shard's publications and what it hears of the other shards (module notes); thread-safe."""

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        name: str,
        parts: tuple[tuple[str, ...], ...],
        core: ShardDiagnoser,
        robots: tuple[str, ...],
        rejects: RejectCounter,
        bounds: RunBounds,
        te: float,
        wake: Callable[[], None] = lambda: None,
        gate: Roles | None = None,
    ) -> None:
        """``name``: the shard's (its first diagnoser's); ``gate``: with standbys, whether this one publishes."""
        self.fleet, self.name, self.core, self.robots, self.te = fleet, name, core, robots, te
        self.gate = gate
        self._own_summary = threading.Event()  # the shard's summary, heard from another diagnoser of it
        self._wake = wake  # the shell's loop, when another shard has judged further
        core.cap = 0  # nothing past step 0 before the other shards tell how far they are
        self.names = shard_names(len(parts))
        self._parts = {n: frozenset(p) for n, p in zip(self.names, parts, strict=True)}  # whose robots a shard names
        self._rejects, self._bounds = rejects, bounds
        self._lock = threading.Lock()
        self._heard: list[Event] = []
        self._judged = {n: -1 for n in self.names if n != name}  # the other shards' newest judged step
        self.summaries: dict[str, dict[str, Any]] = {}
        self._all_summaries = threading.Event()
        #: The first shard's: the fleet's diagnosis, merged.
        self.merge = LiveMerge(self.names, robots) if name == self.names[0] else None
        #: The fleet's events the merging shard released (what its summary is made of).
        self.fleet_events: list[Event] = []
        self._seq = 0
        self._pub = session.declare_publisher(keys.shard(fleet, name), congestion_control=zenoh.CongestionControl.BLOCK)
        self._sub: Any = session.declare_subscriber(keys.shard_all(fleet), self._on_shard)
        self._last_k = -1

    def _on_shard(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        env = receive(key, sample.payload.to_bytes(), self._rejects, self._bounds, self.robots)
        sender = keys.parse(key).robot
        if env is None or (sender != self.name and sender not in self._judged):
            return
        msg = env.msg
        if (why := _beyond(msg, self._parts[sender])) is not None:  # by meaning: it speaks for its own robots only
            self._rejects.reject(key, ProtocolError(why))
            return
        if sender == self.name:  # this shard's own key, by whoever of it publishes: what a standby need not say
            if self.gate is not None and isinstance(msg, Event):
                self.gate.heard(msg)
            elif self.gate is not None and isinstance(msg, Summary):
                self._own_summary.set()
            return
        with self._lock:
            if isinstance(msg, Event):
                self._heard.append(msg)
                if self.merge is not None:
                    self.merge.add(sender, (msg,))
            elif isinstance(msg, Progress):
                self._judged[sender] = max(self._judged[sender], msg.k)
                if self.merge is not None:
                    self.merge.progressed(sender, msg.t)
            elif isinstance(msg, Summary):
                self.summaries[sender] = dict(msg.data)
                self._judged[sender] = math.inf  # type: ignore[assignment]
                if self.merge is not None:
                    self.merge.finished(sender)
                if len(self.summaries) == len(self._judged):
                    self._all_summaries.set()
        if not isinstance(msg, Event):
            self._wake()  # it may judge further now

    def turn(self) -> list[Event]:
        """The steps the other shards let this one judge, judged: each step ``j`` once every other shard's events of
        the steps :data:`~fdi.diagnoser.shards.LOOKAHEAD` and more before it are told to the core (and no later one),
        as ``diagnose_sharded`` steps them."""
        with self._lock:
            heard, self._heard = sorted(self._heard, key=lambda e: e.t), []
            cap = min(self._judged.values(), default=math.inf) + LOOKAHEAD + 1
        new: list[Event] = []
        if math.isinf(cap):  # every other shard is done: all of it
            for event in heard:
                self.core.upstream(event)
            return self.core.release(cap)
        at = 0
        for j in range(max(self.core.judged(), 0), int(cap) + 1):
            while at < len(heard) and heard[at].t < (j - LOOKAHEAD - 0.5) * self.te:
                self.core.upstream(heard[at])
                at += 1
            new += self.core.release(j)
        with self._lock:
            self._heard[:0] = heard[at:]
        return new

    def told(self, events: list[Event], final: bool = False) -> list[Event]:
        """This shard's ``events`` published to the others, then its progress; the fleet's events now due (merging
        shard), else none. ``final``: the run is over here (every later event of the others is due as it comes). A
        standby holds its events and publishes nothing until it takes over."""
        k = self.core.judged()  # done with: judged, or shed (an overload)
        t = max(k, 0) * self.te
        progressed = k > self._last_k or final
        sent = events
        # A standby asks who publishes only once there is something to publish, as the shell does for the fleet's
        # diagnosis: before the first step it may not have heard its first's token yet, and would note itself.
        if self.gate is not None and (events or progressed):
            was = self.gate.publishing
            sent = self.gate.to_publish(events, t)
            if not was and self.gate.publishing and len(self.gate.served) > 1:
                log.warning("%s takes over shard %s: %d events judged here and not heard published come first",
                            self.gate.name, self.name, len(sent))  # fmt: skip
        for e in sent:
            self._put(e)
        if progressed and (self.gate is None or self.gate.publishing):
            self._last_k = k
            self._put(Progress(self.name, t, k, 0))
        if self.merge is None:
            return []
        with self._lock:
            self.merge.add(self.name, events)
            self.merge.progressed(self.name, math.inf if final else t)
            due = self.merge.due()
        self.fleet_events += due
        return due

    def _put(self, msg: Event | Progress | Summary) -> None:
        self._pub.put(encode(msg, self._seq, time.time()))
        self._seq += 1

    def finish(
        self, summary: dict[str, Any], stop: threading.Event, table: SignatureTable, faults: tuple[Fault, ...]
    ) -> tuple[list[Event], dict[str, Any] | None]:
        """This shard's summary published; the merging shard waits (up to :data:`SUMMARIES_S`, or a stop) for the
        others' and returns the fleet's last events and summary (:func:`merged_summary`; a later shard: none)."""
        if self.gate is None or self.gate.last_word(self._own_summary):
            self._put(Summary(self.fleet, summary))
        if self.merge is None:
            return [], None
        deadline = time.monotonic() + SUMMARIES_S
        while not self._all_summaries.is_set() and not stop.is_set() and time.monotonic() < deadline:
            self._all_summaries.wait(0.1)
        with self._lock:
            for name in self._judged:
                self.merge.finished(name)
            missing = [n for n in self._judged if n not in self.summaries]
            if missing:
                log.error("no summary from the shards %s within %g s: the fleet's is theirs without", missing,
                          SUMMARIES_S)  # fmt: skip
            heard = {self.name: summary, **self.summaries}
            rest, summaries = self.merge.due(), {n: heard[n] for n in self.names if n in heard}
        self.fleet_events += rest
        alarms = [e for e in self.fleet_events if e.kind == "alarm"]
        return rest, merged_summary(summary, summaries, summarize(table, faults, self.fleet_events, alarms))

    def fields(self) -> dict[str, Any]:
        """What a shard's summary says of the shard: its robots and what other shards' verdicts explained."""
        return {"shard_robots": list(self.core.robots), "explained": explained_of(self.core.events)}

    def close(self) -> None:
        self._sub.undeclare()


#: What a shard's summary holds that :func:`merged_summary` joins, and its type.
_JOINED = {name: dict for name in ("latency_ms", "messages", "diagnoser_received", "timing", "dropped", "shed",
                                   "clock_offsets_s", "rejected", "rejected_by")} | {
    "crashed": list, "shard_robots": list, "explained": list, "diagnosers": list}  # fmt: skip


def _beyond(msg: object, part: frozenset[str]) -> str | None:
    """Why a shard's message speaks beyond its part (an event naming another shard's robot, but the one an
    ``explained`` names: its explanation), or is a summary :func:`merged_summary` cannot join; None if neither."""
    if isinstance(msg, Event):
        named = ([msg.robot] if msg.robot is not None and msg.kind != "explained" else []) + list(msg.candidates)
        if strangers := sorted({r for r in named if r not in part}):
            return f"a shard's {msg.kind} event about {', '.join(strangers)}, robots of another shard"
    elif isinstance(msg, Summary):
        for field, kind in _JOINED.items():
            if not isinstance(msg.data.get(field, kind()), kind):
                return f"a shard's summary: {field}: expected {kind.__name__}, got {type(msg.data[field]).__name__}"
        counts = msg.data.get("rejected", {})
        if isinstance(counts, dict) and not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in counts.values()
        ):
            return "a shard's summary: rejected: expected counts (whole numbers >= 0)"
    return None


def notifier(cond: threading.Condition) -> Callable[[], None]:
    """What wakes a loop that waits on ``cond``."""

    def wake() -> None:
        with cond:
            cond.notify_all()

    return wake


def merged_summary(
    first: dict[str, Any], summaries: Mapping[str, dict[str, Any]], fleet: dict[str, Any]
) -> dict[str, Any]:
    """The fleet's summary: the merging shard's (``first``) with the diagnosis of the fleet's events (``fleet``,
    :func:`~fdi.diagnoser.summary.summarize`'s), every shard's counts by robot joined, their rejections by shard,
    complete only if every shard's was."""
    out = {k: v for k, v in first.items() if k not in ("shard_robots", "explained")} | fleet
    for field in ("latency_ms", "messages", "diagnoser_received", "timing", "dropped", "shed", "clock_offsets_s"):
        joined: dict[str, Any] = {}
        for s in summaries.values():
            joined.update(s.get(field, {}))
        out[field] = joined
    out["crashed"] = sorted({r for s in summaries.values() for r in s.get("crashed", [])})
    rejected: dict[str, int] = {}
    for s in summaries.values():
        for key, n in s.get("rejected", {}).items():
            rejected[key] = rejected.get(key, 0) + int(n)
    out["rejected"] = rejected
    out["rejected_by"] = {f"diagnoser {name}" if name != "diagnoser" else "diagnoser": s.get("rejected", {})
                          for name, s in summaries.items()} | {
        r: v for s in summaries.values() for r, v in s.get("rejected_by", {}).items() if r != "diagnoser"
    }  # fmt: skip
    reasons = [f"{name}: {s['incomplete_reason']}" for name, s in summaries.items() if s.get("incomplete_reason")]
    out["complete"] = all(s.get("complete", False) for s in summaries.values())
    if reasons:
        out["incomplete_reason"] = "; ".join(reasons)
    out["shards"] = {name: {"robots": s.get("shard_robots", []), "explained": s.get("explained", [])}
                     | ({"diagnosers": s["diagnosers"]} if "diagnosers" in s else {})  # who published, with standbys
                     for name, s in summaries.items()}  # fmt: skip
    return out
