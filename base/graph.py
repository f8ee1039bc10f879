"""The graph of a fleet, in its three forms, and how a follower combines what its in-neighbours do.

:attr:`~fdi.base.scenario.Scenario.inputs` holds the graph sparse: row ``i`` the indices of the
robots robot ``i`` receives from (``a_ij = 1``). :func:`dense` makes the adjacency matrix of it,
:func:`graph_edges` its ``(from, to)`` pairs, :func:`graph_table` a scenario file's ``[graph]``;
:func:`partition` cuts it into balanced parts (the diagnoser shards', ``fdi.diagnoser.shards``).

``[graph] consensus`` (:data:`CONSENSUS_RULES`) says how a follower makes its reference of its
in-neighbours' (``fdi.agents.consensus``): their ``mean`` (the paper's protocol), or ``wmsr``,
W-MSR (LeBlanc, Zhang, Koutsoukos and Sundaram, IEEE JSAC 2013): per coordinate, the ``f``
largest values above the follower's own and the ``f`` smallest below it are dropped first. It
survives ``f`` faulty in-neighbours on a (2f+1)-robust graph (``fdi generate robust N``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

__all__ = [
    "CONSENSUS_RULES", "DENSE_GRAPH_UP_TO", "Consensus", "dense", "graph_edges", "graph_table", "partition",
]  # fmt: skip

#: How a follower combines its in-neighbours' values: their mean, or W-MSR's trimmed mean.
CONSENSUS_RULES: Final = ("mean", "wmsr")


@dataclass(frozen=True, slots=True)
class Consensus:
    """``[graph] consensus`` and ``f``: the rule, and how many faulty in-neighbours W-MSR withstands."""

    rule: str = "mean"
    f: int = 1

    @property
    def needs(self) -> int:
        """The in-neighbours every follower needs: 2f + 1 under W-MSR (fewer could leave it none), 1 otherwise."""
        return 2 * self.f + 1 if self.rule == "wmsr" else 1

    def as_dict(self) -> dict[str, Any]:
        return {"consensus": self.rule, "f": self.f}


#: Up to this many robots a scenario file's graph is its adjacency matrix; beyond, the list of its edges.
DENSE_GRAPH_UP_TO = 20


def graph_edges(ids: tuple[str, ...], inputs: tuple[tuple[int, ...], ...]) -> tuple[tuple[str, str], ...]:
    """The graph's directed edges as ``(from, to)`` pairs (``a_ij = 1``: ``j -> i``), by receiver in fleet order.

    ``inputs[i]`` holds the indices ``j`` of robot ``i``'s in-neighbours (:attr:`Scenario.inputs`).
    """
    return tuple((ids[j], ids[i]) for i, row in enumerate(inputs) for j in row)


def dense(inputs: tuple[tuple[int, ...], ...]) -> tuple[tuple[int, ...], ...]:
    """The adjacency matrix of in-neighbour lists (``a_ij = 1`` when ``j`` is in ``inputs[i]``): N x N values."""
    n = len(inputs)
    rows = []
    for row in inputs:
        r = [0] * n
        for j in row:
            r[j] = 1
        rows.append(tuple(r))
    return tuple(rows)


def graph_table(ids: tuple[str, ...], inputs: tuple[tuple[int, ...], ...]) -> dict[str, Any]:
    """A scenario file's ``[graph]`` table: the adjacency matrix up to :data:`DENSE_GRAPH_UP_TO` robots, else the
    edges (``[source, destination]``, destination in fleet order): a big fleet's file in N lines, not N^2."""
    if len(ids) <= DENSE_GRAPH_UP_TO:
        return {"adjacency": [list(row) for row in dense(inputs)]}
    return {"edges": [list(edge) for edge in graph_edges(ids, inputs)]}


#: How far a diagnoser shard's size may stray from its share of the fleet, to cut fewer edges (:func:`partition`).
BALANCE = 0.2
REFINE_PASSES = 4


def partition(ids: tuple[str, ...], inputs: tuple[tuple[int, ...], ...], shards: int) -> tuple[tuple[str, ...], ...]:
    """The fleet's robots in ``shards`` parts of nearly equal size (each in fleet order), cut along the graph.

    The robots are ordered depth first along the information flow, from each robot that hears no one (then
    from any robot still unvisited, for a cycle), and that order is cut into consecutive runs: on a chain each
    part is a stretch of it, on a tree mostly whole subtrees. Then a robot most of whose neighbours are in
    another part moves there, while the parts stay within :data:`BALANCE` of their share (a few greedy passes).
    Linear in robots and edges, per pass.
    """
    n = len(ids)
    if not 1 <= shards <= n:
        raise ValueError(f"diagnoser_shards: expected 1 to {n} (the fleet's robots), got {shards}")
    children: list[list[int]] = [[] for _ in ids]
    for i, row in enumerate(inputs):
        for j in row:
            children[j].append(i)
    order: list[int] = []
    seen: set[int] = set()
    for start in (*(i for i in range(n) if not inputs[i]), *range(n)):
        if start in seen:
            continue
        stack = [start]
        seen.add(start)
        while stack:
            i = stack.pop()
            order.append(i)
            for c in reversed(children[i]):
                if c not in seen:
                    seen.add(c)
                    stack.append(c)
    cuts = [round(j * n / shards) for j in range(shards + 1)]
    where = [0] * n
    for j in range(shards):
        for i in order[cuts[j] : cuts[j + 1]]:
            where[i] = j
    _refine(where, inputs, children, shards)
    return tuple(tuple(ids[i] for i in range(n) if where[i] == j) for j in range(shards))


def _refine(where: list[int], inputs: tuple[tuple[int, ...], ...], children: list[list[int]], shards: int) -> None:
    """Move each robot to the part most of its graph neighbours are in, where that cuts fewer edges and keeps the
    parts within :data:`BALANCE` of their share."""
    n = len(where)
    low, high = math.floor(n / shards * (1 - BALANCE)), math.ceil(n / shards * (1 + BALANCE))
    size = [where.count(j) for j in range(shards)]
    for _ in range(REFINE_PASSES):
        moved = False
        for i in range(n):
            links = [where[o] for o in (*inputs[i], *children[i])]
            if not links:
                continue
            here = where[i]
            best = max(set(links), key=lambda j: (links.count(j), j == here))
            if best != here and links.count(best) > links.count(here) and size[here] > low and size[best] < high:
                where[i], size[here], size[best], moved = best, size[here] - 1, size[best] + 1, True
        if not moved:
            return
