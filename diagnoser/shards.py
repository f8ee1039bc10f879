"""Diagnoser shards: the fleet's robots split over several diagnosers, each judging only its own part.

One diagnoser judges every residual of the fleet (200,000 a second at 2,000 robots). A shard
judges a part: :func:`partition` cuts the graph into pieces of nearly equal size with few edges
between them, and each piece gets a :class:`ShardDiagnoser` over the sub-fleet it induces.

**Across a cut edge.** A fault propagates downstream, so a fault in one shard can fire the
reference residuals of another shard's robots, which that shard alone would blame on its own
most upstream robot. So every shard tells the others its verdicts (its ``isolated`` and
``ambiguous`` events, and ``cleared``), and a shard whose reference alarms another shard's
blamed robot reaches (along the whole fleet's graph) says so, an ``explained`` event naming
that robot and the alarms it explains, instead of isolating. The explanation holds until the
other shard clears its episode and this shard has none open (a single diagnoser keeps one
episode over the fleet, so an explanation there lasts as long as any alarm does).

**One diagnosis.** :func:`merge` folds the shards' events into the fleet's: the first
``detected`` of a fleet-wide episode, each shard's ``alarm``, ``isolated``, ``ambiguous``,
``identified`` and timing events as they are, one ``cleared`` once every shard has cleared,
naming everyone blamed in the episode; ``explained`` stays the shards' own. Offline
(:func:`diagnose_sharded`) the shards step together, their verdicts exchanged after every
step, and the merged events equal one diagnoser's for faults that fire their own robot's
innovation (``tests/test_shards.py``: a 40-robot tree cut in 3, faults on both sides of a cut).
Where they can differ: a verdict decided from reference alarms alone (an actuator fault) is
decided ``decision_window`` s after its shard's first alarm rather than the fleet's, and its
``signature`` holds its shard's bits only.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any

from fdi.base.graph import partition as graph_partition
from fdi.base.scenario import DiagnoserSettings, Scenario
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.episode import Episode
from fdi.diagnoser.identify import Identifier
from fdi.diagnoser.order import event_order
from fdi.diagnoser.pipeline import diagnoser_feed
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.summary import run_fields, summarize
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import ScenarioError
from fdi.protocol.diagnosers import diagnoser_role, shard_names
from fdi.protocol.messages import Event, Residual

#: A shard's event of step ``k`` reaches the other shards' decisions from step ``k + LOOKAHEAD + 1`` on, offline as
#: live: a shard judges up to this many steps ahead of the slowest other (``fdi.diagnoser.shard_link``). One
#: step would make every step a round trip between the shards (48 s for a 20 s lockstep run of 12 robots in 3
#: shards, 19 s with one diagnoser); a verdict that explains another shard's alarms comes a second or more before
#: them, so a tenth of a second changes no decision there.
LOOKAHEAD = 10

__all__ = [
    "LOOKAHEAD",
    "Fold",
    "ShardDiagnoser",
    "ShardPlan",
    "core_of",
    "diagnose_sharded",
    "explained_of",
    "merge",
    "partition",
    "shard_core",
]


def partition(table: SignatureTable, shards: int) -> tuple[tuple[str, ...], ...]:
    """The table's fleet in ``shards`` parts along its graph (:func:`fdi.base.graph.partition`)."""
    index = {r: i for i, r in enumerate(table.robots)}
    inputs = tuple(tuple(index[src] for src in table.in_neighbours(r)) for r in table.robots)
    return graph_partition(table.robots, inputs, shards)


@dataclass(frozen=True, slots=True)
class ShardPlan:
    """The fleet's robots split over diagnoser shards, and the graph's edges the split cuts."""

    parts: tuple[tuple[str, ...], ...]
    #: ``(source, receiver)`` edges whose two robots are in different shards.
    cut: tuple[tuple[str, str], ...]

    @classmethod
    def of(cls, table: SignatureTable, shards: int) -> ShardPlan:
        """:func:`partition` of ``table``'s fleet into ``shards``, with its cut edges."""
        parts = partition(table, shards)
        where = {r: i for i, part in enumerate(parts) for r in part}
        cut = tuple((src, r) for r in table.robots for src in table.in_neighbours(r) if where[src] != where[r])
        return cls(parts, cut)

    def shard_of(self, robot: str) -> int:
        return next(i for i, part in enumerate(self.parts) if robot in part)

    def as_dict(self) -> dict[str, Any]:
        return {"parts": [list(p) for p in self.parts], "cut": [f"{a}->{b}" for a, b in self.cut]}


class ShardDiagnoser(Diagnoser):
    """A :class:`Diagnoser` over one shard's robots (the sub-fleet they induce), told the other shards' verdicts.

    Parameters
    ----------
    fleet : the whole fleet's signature table (whose faults reach this shard's robots).
    robots : this shard's robots.
    thresholds, settings, others : as :class:`Diagnoser`'s (the thresholds are the fleet's).
    """

    def __init__(
        self,
        fleet: SignatureTable,
        robots: Sequence[str],
        thresholds: Thresholds,
        settings: DiagnoserSettings,
        **kwargs: Any,
    ) -> None:
        if settings.decision != "local":  # the table rule matches a whole pattern, of the whole fleet
            raise ScenarioError(f'diagnoser shards need diagnoser.decision = "local", got {settings.decision!r}')
        mine = frozenset(robots)
        own = tuple(r for r in fleet.robots if r in mine)
        inputs = tuple(tuple(src for src in fleet.in_neighbours(r) if src in mine) for r in own)
        super().__init__(SignatureTable(own, inputs), thresholds, settings, **kwargs)
        self._fleet, self._mine = fleet, mine
        #: Robots another shard blames, and this shard's robots each one's fault reaches.
        self._covering: dict[str, frozenset[str]] = {}
        self._released: set[str] = set()  # of those, the ones whose shard has cleared
        #: Steps up to this one are judged (live: the other shards have judged the step before; offline: all).
        self.cap = math.inf

    def release(self, cap: float) -> list[Event]:
        """Judge up to step ``cap`` (once every other shard has told its verdicts of the steps before); the events."""
        new: list[Event] = []
        if cap > self.cap:
            self.cap = cap
            self._drain(self._watermark(), new)
        return new

    def _watermark(self) -> int:
        return int(min(super()._watermark(), self.cap))

    def upstream(self, event: Event) -> None:
        """Another shard's event: a verdict whose robots reach this shard explains its alarms; ``cleared`` ends it."""
        if event.kind in ("isolated", "ambiguous"):
            for r in event.candidates or ((event.robot,) if event.robot else ()):
                if r not in self._mine and (reach := self._fleet.reach(r) & self._mine):
                    self._covering[r] = reach
                    self._released.discard(r)
        elif event.kind == "cleared":
            self._released.update(r for r in event.candidates if r in self._covering)
            if self._episode is None:
                self._release()

    def _release(self) -> None:
        for r in self._released:
            self._covering.pop(r, None)
        self._released.clear()

    def _decide(self, ep: Episode, t: float, new: list[Event], force: bool = False) -> None:
        """The reference alarms another shard's blamed robot reaches are ``explained`` by it, not decided here."""
        if self._covering:  # (a shard decides by the local rule only: __init__)
            for source, reach in self._covering.items():
                bits = [i for i, r in enumerate(self.robots) if ep.reference[i] and r in reach]
                if bits:
                    for i in bits:
                        ep.reference[i] = 0
                    self._emit(new, Event("explained", t, robot=source, candidates=tuple(self.robots[i] for i in bits)))
        super()._decide(ep, t, new, force)

    def _emit(self, new: list[Event], event: Event) -> None:
        super()._emit(new, event)
        if event.kind == "cleared":
            self._release()


class Fold:
    """The fleet's events from its shards', one at a time in event order (module notes): a fleet-wide episode's first
    ``detected``, and one ``cleared`` once every shard that opened one has cleared, naming everyone it blamed."""

    def __init__(self) -> None:
        self._open: set[int] = set()
        self._blamed: dict[str, None] = {}
        self._verdicts: dict[str, None] = {}

    def ordered(self, tagged: Iterable[tuple[Event, int]], robots: tuple[str, ...]) -> list[Event]:
        """``(event, shard)`` pairs, in event order, as the fleet's (:meth:`add` each)."""
        pairs = list(tagged)
        shard = {id(e): i for e, i in pairs}
        return [f for e in event_order((e for e, _ in pairs), robots) if (f := self.add(e, shard[id(e)])) is not None]

    def add(self, event: Event, shard: int) -> Event | None:
        """``shard``'s next event as the fleet's, or None (folded: a shard's own)."""
        e = event
        if e.kind == "explained":
            return None
        if e.kind == "detected":
            first = not self._open
            self._open.add(shard)
            return e if first else None
        if e.kind == "isolated" and e.robot:
            (self._blamed if e.channel else self._verdicts).setdefault(e.robot)
        elif e.kind == "ambiguous":
            self._verdicts.update(dict.fromkeys(e.candidates))
        if e.kind != "cleared":
            return e
        self._open.discard(shard)
        if self._open:
            return None
        who = tuple(dict.fromkeys((*self._blamed, *self._verdicts)))
        self._blamed, self._verdicts = {}, {}
        return replace(e, robot=who[0] if len(who) == 1 else None, candidates=who)


def merge(shard_events: Sequence[Iterable[Event]], robots: tuple[str, ...]) -> list[Event]:
    """The fleet's events from its shards' (:class:`Fold`), in event order."""
    return Fold().ordered(((e, i) for i, events in enumerate(shard_events) for e in events), robots)


def explained_of(events: Iterable[Event]) -> list[dict[str, Any]]:
    """A shard's ``explained`` events as its summary lists them: when, by which robot, which of its own robots."""
    return [{"t": e.t, "robot": e.robot, "explains": list(e.candidates)} for e in events if e.kind == "explained"]


def shard_core(
    scenario: Scenario, thresholds: Thresholds, settings: DiagnoserSettings, part: Sequence[str], **kwargs: Any
) -> ShardDiagnoser:
    """The :class:`ShardDiagnoser` of ``part`` (``kwargs``: :class:`Diagnoser`'s), identifying its own robots."""
    fleet = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    whole = Identifier.of(scenario, thresholds.signatures)
    own = tuple(part)
    ids = None
    if whole is not None:
        banks = {r: b for r, b in whole.signatures.items() if r in own}
        ids = Identifier(own, banks, whole.path, whole.offsets, whole.te)
    return ShardDiagnoser(fleet, own, thresholds, settings, identifier=ids, **kwargs)


def core_of(
    scenario: Scenario, thresholds: Thresholds, settings: DiagnoserSettings, name: str, **kwargs: Any
) -> Diagnoser:
    """The core of the diagnoser called ``name`` (``kwargs``: :class:`Diagnoser`'s): its shard's with ``[deploy]
    diagnoser_shards`` (``fdi.protocol.diagnosers``: a standby judges its shard's), else the whole fleet's."""
    names = shard_names(scenario.deploy.diagnoser_shards)
    if len(names) > 1 and (role := diagnoser_role(name)) is not None:
        return shard_core(scenario, thresholds, settings, scenario.shards()[names.index(role[0])], **kwargs)
    table = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    return Diagnoser(table, thresholds, settings, identifier=Identifier.of(scenario, thresholds.signatures), **kwargs)


def diagnose_sharded(
    scenario: Scenario, residuals: Iterable[Residual], thresholds: Thresholds, shards: int | ShardPlan
) -> tuple[list[ShardDiagnoser], dict[str, Any]]:
    """:func:`~fdi.diagnoser.pipeline.diagnose` over shards: each residual to its robot's shard, the shards'
    verdicts exchanged after every step; the summary of the merged events (with ``shards``: the plan, and
    each shard's ``explained`` events)."""
    fleet = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    plan = shards if isinstance(shards, ShardPlan) else ShardPlan.of(fleet, shards)
    ds = [shard_core(scenario, thresholds, scenario.diagnoser, part) for part in plan.parts]
    where = {r: i for i, part in enumerate(plan.parts) for r in part}
    told = [0] * len(ds)

    def exchange(k: float) -> None:
        """Before step ``k``: the others are told each shard's events of the steps :data:`LOOKAHEAD` and more before."""
        for i, d in enumerate(ds):
            while told[i] < len(d.events) and round(d.events[told[i]].t / scenario.te) < k - LOOKAHEAD:
                for j, other in enumerate(ds):
                    if j != i:
                        other.upstream(d.events[told[i]])
                told[i] += 1

    k = None
    for msg in diagnoser_feed(scenario, residuals):
        if msg.k != k:
            exchange(msg.k)
            k = msg.k
        ds[where[msg.robot]].push(msg)
    exchange(math.inf)
    for d in ds:
        d.finish()
        exchange(math.inf)
    events = merge([d.events for d in ds], scenario.ids)
    alarms = event_order((a for d in ds for a in d.alarm_onsets), scenario.ids)
    summary = summarize(fleet, scenario.faults, events, alarms) | run_fields(scenario)
    summary["shards"] = plan.as_dict() | {"explained": [explained_of(d.events) for d in ds]}
    return ds, summary
