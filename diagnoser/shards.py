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

from fdi.base.scenario import Scenario
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.episode import Episode
from fdi.diagnoser.identify import Identifier
from fdi.diagnoser.order import event_order
from fdi.diagnoser.pipeline import diagnoser_feed
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.summary import run_fields, summarize
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import Event, Residual

__all__ = ["ShardDiagnoser", "ShardPlan", "diagnose_sharded", "merge", "partition"]

#: How far a part's size may stray from its share of the fleet, to cut fewer edges.
BALANCE = 0.2
REFINE_PASSES = 4


def partition(table: SignatureTable, shards: int) -> tuple[tuple[str, ...], ...]:
    """The fleet's robots in ``shards`` parts of nearly equal size (each in fleet order), cut along the graph.

    The robots are ordered depth first along the information flow, from each robot that hears no one (then
    from any robot still unvisited, for a cycle), and that order is cut into consecutive runs: on a chain each
    part is a stretch of it, on a tree mostly whole subtrees. Then a robot most of whose neighbours are in
    another part moves there, while the parts stay within :data:`BALANCE` of their share (:func:`_refine`).
    Linear in robots and edges, per pass.
    """
    n = len(table.robots)
    if not 1 <= shards <= n:
        raise ValueError(f"diagnoser_shards: expected 1 to {n} (the fleet's robots), got {shards}")
    children: dict[str, list[str]] = {r: [] for r in table.robots}
    for r in table.robots:
        for src in table.in_neighbours(r):
            children[src].append(r)
    order: list[str] = []
    seen: set[str] = set()
    roots = [r for r in table.robots if not table.in_neighbours(r)]
    for start in (*roots, *table.robots):
        if start in seen:
            continue
        stack = [start]
        seen.add(start)
        while stack:
            r = stack.pop()
            order.append(r)
            for c in reversed(children[r]):
                if c not in seen:
                    seen.add(c)
                    stack.append(c)
    cuts = [round(j * n / shards) for j in range(shards + 1)]
    where = {r: j for j in range(shards) for r in order[cuts[j] : cuts[j + 1]]}
    _refine(table, where, children, shards)
    return tuple(tuple(r for r in table.robots if where[r] == j) for j in range(shards))


def _refine(table: SignatureTable, where: dict[str, int], children: dict[str, list[str]], shards: int) -> None:
    """Move robots to the part most of their graph neighbours are in while that cuts fewer edges and every part
    stays within :data:`BALANCE` of its share (a few greedy passes over the robots, fleet order)."""
    n = len(table.robots)
    low, high = math.floor(n / shards * (1 - BALANCE)), math.ceil(n / shards * (1 + BALANCE))
    size = [0] * shards
    for j in where.values():
        size[j] += 1
    for _ in range(REFINE_PASSES):
        moved = False
        for r in table.robots:
            links = [where[o] for o in (*table.in_neighbours(r), *children[r])]
            if not links:
                continue
            here = where[r]
            best = max(set(links), key=lambda j: (links.count(j), j == here))
            if best != here and links.count(best) > links.count(here) and size[here] > low and size[best] < high:
                where[r], size[here], size[best], moved = best, size[here] - 1, size[best] + 1, True
        if not moved:
            return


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

    def __init__(self, fleet: SignatureTable, robots: Sequence[str], *args: Any, **kwargs: Any) -> None:
        mine = frozenset(robots)
        own = tuple(r for r in fleet.robots if r in mine)
        inputs = tuple(tuple(src for src in fleet.in_neighbours(r) if src in mine) for r in own)
        super().__init__(SignatureTable(own, inputs), *args, **kwargs)
        self._fleet, self._mine = fleet, mine
        #: Robots another shard blames, and this shard's robots each one's fault reaches.
        self._covering: dict[str, frozenset[str]] = {}
        self._released: set[str] = set()  # of those, the ones whose shard has cleared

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
        if self.settings.decision == "local" and self._covering:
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


def merge(shard_events: Sequence[Iterable[Event]], robots: tuple[str, ...]) -> list[Event]:
    """The fleet's events from its shards' (module notes): one episode's ``detected`` and ``cleared``, in order."""
    tagged = [(e, i) for i, events in enumerate(shard_events) for e in events if e.kind != "explained"]
    ordered = event_order((e for e, _ in tagged), robots)
    shard = {id(e): i for e, i in tagged}
    out: list[Event] = []
    open_: set[int] = set()
    blamed: dict[str, None] = {}
    verdicts: dict[str, None] = {}
    for e in ordered:
        i = shard[id(e)]
        if e.kind == "detected":
            if not open_:
                out.append(e)
            open_.add(i)
            continue
        if e.kind == "isolated" and e.robot:
            (blamed if e.channel else verdicts).setdefault(e.robot)
        elif e.kind == "ambiguous":
            verdicts.update(dict.fromkeys(e.candidates))
        if e.kind != "cleared":
            out.append(e)
            continue
        open_.discard(i)
        if not open_:
            who = tuple(dict.fromkeys((*blamed, *verdicts)))
            out.append(replace(e, robot=who[0] if len(who) == 1 else None, candidates=who))
            blamed, verdicts = {}, {}
    return out


def shard_diagnosers(scenario: Scenario, thresholds: Thresholds, plan: ShardPlan) -> list[ShardDiagnoser]:
    """One offline :class:`ShardDiagnoser` per part of ``plan``, with the scenario's identification."""
    fleet = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    identifier = Identifier.of(scenario, thresholds.signatures)
    out = []
    for part in plan.parts:
        ids = None
        if identifier is not None:
            ids = Identifier(part, {r: s for r, s in identifier.signatures.items() if r in part}, identifier.path,
                             identifier.offsets, identifier.te)  # fmt: skip
        out.append(ShardDiagnoser(fleet, part, thresholds, scenario.diagnoser, identifier=ids))
    return out


def diagnose_sharded(
    scenario: Scenario, residuals: Iterable[Residual], thresholds: Thresholds, shards: int | ShardPlan
) -> tuple[list[ShardDiagnoser], dict[str, Any]]:
    """:func:`~fdi.diagnoser.pipeline.diagnose` over shards: each residual to its robot's shard, the shards'
    verdicts exchanged after every step; the summary of the merged events (with ``shards``: the plan, and
    each shard's ``explained`` events)."""
    fleet = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    plan = shards if isinstance(shards, ShardPlan) else ShardPlan.of(fleet, shards)
    ds = shard_diagnosers(scenario, thresholds, plan)
    where = {r: i for i, part in enumerate(plan.parts) for r in part}
    told = [0] * len(ds)

    def exchange() -> None:
        for i, d in enumerate(ds):
            for event in d.events[told[i] :]:
                for j, other in enumerate(ds):
                    if j != i:
                        other.upstream(event)
            told[i] = len(d.events)

    k = None
    for msg in diagnoser_feed(scenario, residuals):
        if msg.k != k:
            exchange()
            k = msg.k
        ds[where[msg.robot]].push(msg)
    exchange()
    for d in ds:
        d.finish()
        exchange()
    events = merge([d.events for d in ds], scenario.ids)
    alarms = event_order((a for d in ds for a in d.alarm_onsets), scenario.ids)
    summary = summarize(fleet, scenario.faults, events, alarms) | run_fields(scenario)
    explained = [[{"t": e.t, "robot": e.robot, "explains": list(e.candidates)} for e in d.events
                  if e.kind == "explained"] for d in ds]  # fmt: skip
    summary["shards"] = plan.as_dict() | {"explained": explained}
    return ds, summary
