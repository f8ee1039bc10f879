"""A robot host's in-edges: how each reaches its follower, and what they all hold at a step.

Each in-edge of the host's robots (:attr:`~fdi.agents.hostcore.HostCore.edges`) is read

* from the host's own arrays: a link inside the host as the graph has it (no
  impairment, no link fault); the follower reads its leader's last published step;
* through an inbox of its own: a link with an impairment or a link fault, inside
  the host or from outside (``fdi.agents.inbox`` applies both);
* through an inbox shared by every plain link from one robot outside the host:
  they carry the same messages, so each arrival is taken once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fdi.agents.faults import LinkFaults
from fdi.agents.hostcore import EdgeInputs, HostCore
from fdi.agents.inbox import Inbox
from fdi.agents.process import InEdge
from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.protocol.links import LinkModel

__all__ = ["HostEdges", "Published"]


@dataclass(slots=True)
class Published:
    """What each robot of the host last published for its followers: step (-1: none yet), state, input, wall time."""

    k: np.ndarray
    x: np.ndarray
    u: np.ndarray
    wall: np.ndarray

    @classmethod
    def none(cls, n: int) -> Published:
        return cls(np.full(n, -1), np.zeros((n, 4)), np.zeros((n, 2)), np.zeros(n))


class HostEdges:
    """The in-edges of a host's robots, wired in one pass over :attr:`HostCore.edges`.

    ``before``: the host's edges until its core was re-routed; an edge both have keeps its inbox (what it
    holds, its link's draws and faults), and only a new one starts empty.
    """

    def __init__(self, scenario: Scenario, core: HostCore, before: HostEdges | None = None) -> None:
        self.core = core
        index = {r: i for i, r in enumerate(core.ids)}
        kept: dict[tuple[str, int], InEdge] = before.by_pair if before is not None else {}
        #: The edges with an inbox (own or shared), and the inbox.
        self.inboxes: dict[int, InEdge] = {}
        direct: list[int] = []
        #: Per robot outside the host, its edges into the host.
        self.from_outside: dict[str, list[int]] = {}
        shared: dict[str, InEdge] = {}
        for e, edge in enumerate(core.edges):
            dst = core.ids[edge.dst]
            link = scenario.link(edge.src, dst)
            faults = LinkFaults.of(scenario.faults, edge.src, dst)
            plain = link is None and not faults
            inside = edge.src in index
            if inside and plain:
                direct.append(e)
                continue
            if not inside:
                self.from_outside.setdefault(edge.src, []).append(e)
            if not inside and plain and edge.src in shared:
                self.inboxes[e] = shared[edge.src]
                continue
            self.inboxes[e] = kept.get((edge.src, edge.dst)) or InEdge(
                Inbox(LinkModel(link, scenario.seed, edge.src, dst), scenario.te, faults)
            )
            if not inside and plain:
                shared[edge.src] = self.inboxes[e]
        #: Each edge's inbox by ``(src, dst)``: what a re-wiring keeps.
        self.by_pair: dict[tuple[str, int], InEdge] = {
            (core.edges[e].src, core.edges[e].dst): in_edge for e, in_edge in self.inboxes.items()
        }
        self.direct = np.array(direct, dtype=int)
        self.direct_src = np.array([index[core.edges[e].src] for e in direct], dtype=int)
        self.direct_dst = np.array([core.edges[e].dst for e in direct], dtype=int)
        served: dict[int, tuple[InEdge, list[int]]] = {}
        for e, in_edge in self.inboxes.items():
            served.setdefault(id(in_edge), (in_edge, []))[1].append(e)
        #: Each inbox once, with the edges it serves and their robots (host order).
        self.groups = [
            (in_edge, np.array(es, dtype=int), np.array([core.edges[e].dst for e in es], dtype=int))
            for in_edge, es in served.values()
        ]
        #: Per robot outside, its inboxes here (each once).
        self.outside_in = {
            src: list({id(self.inboxes[e]): self.inboxes[e] for e in es}.values())
            for src, es in self.from_outside.items()
        }
        #: Per robot of the host, the edges inside with an inbox its messages go into (as through a link).
        self.to_inboxes: dict[int, list[int]] = {}
        for e in self.inboxes:
            if (src := core.edges[e].src) in index:
                self.to_inboxes.setdefault(index[src], []).append(e)
        self._shared = {id(in_edge) for in_edge, es, _ in self.groups if len(es) > 1}

    def gather(self, k: int, held: Published) -> tuple[EdgeInputs, np.ndarray, np.ndarray, np.ndarray]:
        """What every in-edge holds at step ``k`` (lock held), and per robot the age and staleness of its inputs
        and the oldest send time among them (inf: nothing held)."""
        n = len(self.core.ids)
        inputs = EdgeInputs.empty(len(self.core.edges))
        age = np.zeros(n, dtype=int)
        stale = np.zeros(n, dtype=int)
        sent = np.full(n, math.inf)
        if len(self.direct):
            src = self.direct_src
            have = held.k[src] >= 0
            inputs.x[self.direct] = held.x[src]
            inputs.u[self.direct] = held.u[src]
            inputs.have[self.direct] = have
            dst = self.direct_dst[have]
            np.maximum.at(age, dst, k - held.k[src][have])
            np.maximum.at(stale, dst, k - held.k[src][have] - 1)
            np.minimum.at(sent, dst, held.wall[src][have])
        for in_edge, es, dsts in self.groups:
            h = in_edge.inbox.at(k)
            if h is None:
                continue
            inputs.set(es, h.msg)  # an edge goes to a robot once: no two of ``dsts`` alike
            age[dsts] = np.maximum(age[dsts], k - h.msg.k)
            stale[dsts] = np.maximum(stale[dsts], k - h.due)
            sent[dsts] = np.minimum(sent[dsts], h.sent)
        return inputs, age, stale, sent

    def inject(self, i: int, fault: Fault) -> bool:
        """Add a link fault into robot ``i`` to its edge's own inbox; False if the edge has none.

        An edge read from the host's arrays, or one sharing an inbox, has no inbox of
        its own: a fault of it must be in the scenario, which gives it one.
        """
        for e, in_edge in self.inboxes.items():
            edge = self.core.edges[e]
            if edge.dst == i and edge.src == fault.source and id(in_edge) not in self._shared:
                in_edge.inbox.faults.add(fault)
                return True
        return False

    def clear(self, i: int) -> None:
        """Remove the link faults of robot ``i``'s in-edges."""
        for e, in_edge in self.inboxes.items():
            if self.core.edges[e].dst == i:
                in_edge.inbox.faults.clear()

    def report(self, i: int) -> dict[str, object]:
        """Robot ``i``'s in-edges with an inbox, by ``src->dst``: latency, received and lost (lock held)."""
        dst = self.core.ids[i]
        return {
            f"{self.core.edges[e].src}->{dst}": in_edge.latency.summary()
            | {"received": in_edge.received, "lost": in_edge.inbox.lost}
            for e, in_edge in self.inboxes.items()
            if self.core.edges[e].dst == i
        }
