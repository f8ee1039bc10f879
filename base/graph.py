"""The graph of a fleet, in its three forms, and how a follower combines what its in-neighbours do.

:attr:`~fdi.base.scenario.Scenario.inputs` holds the graph sparse: row ``i`` the indices of the
robots robot ``i`` receives from (``a_ij = 1``). :func:`dense` makes the adjacency matrix of it,
:func:`graph_edges` its ``(from, to)`` pairs, :func:`graph_table` a scenario file's ``[graph]``.

``[graph] consensus`` (:data:`CONSENSUS_RULES`) says how a follower makes its reference of its
in-neighbours' (``fdi.agents.consensus``): their ``mean`` (the paper's protocol), or ``wmsr``,
W-MSR (LeBlanc, Zhang, Koutsoukos and Sundaram, IEEE JSAC 2013): per coordinate, the ``f``
largest values above the follower's own and the ``f`` smallest below it are dropped first. It
survives ``f`` faulty in-neighbours on a (2f+1)-robust graph (``fdi generate robust N``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

__all__ = ["CONSENSUS_RULES", "DENSE_GRAPH_UP_TO", "Consensus", "dense", "graph_edges", "graph_table"]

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
