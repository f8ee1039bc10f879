"""Which single faults of a fleet cannot be told apart, and the fewest graph changes that fix it.

The faults are those the signature table (:mod:`fdi.diagnoser.signatures`) matches,
plus one per edge:

- **sensor** fault at ``j``: it fires ``j``'s innovation, and the reference
  residual of every robot ``j`` reaches under sensed coupling. Under
  communicated coupling the followers steer by ``j``'s *estimate*, which the
  biased sensor keeps on the path, so only ``j``'s own reference residual fires
  (measured: ``fdi campaign``, docs/experiments.md);
- **actuator** fault at ``j``, or any fault its own filter absorbs (a slow
  drift): the reference residuals of every robot ``j`` reaches, no innovation;
- **link** fault on the edge ``j -> i`` (delay, loss, a cut): the staleness of
  that edge's input at ``i``, which the diagnoser names ``link j->i``.

Two faults with the same pattern over these families cannot be told apart. The
reference pattern of ``j`` is the set of robots ``j`` reaches, and two robots
reach the same set exactly when each reaches the other, i.e. when they share a
cycle. So the only ambiguity the graph can cause is between the actuator faults
of robots on one cycle (every robot of a ring). An added edge cannot split a
cycle, only join more robots to it; removing one edge of each cycle can. The
advice is therefore the fewest edges whose removal leaves no cycle, preferring
edges into robots early in fleet order, so that the fleet's leader (its first
robot) becomes the robot with no leader, which tracks the path.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from itertools import combinations

from fdi.base.graph import graph_table
from fdi.base.loader import from_dict
from fdi.base.scenario import Scenario
from fdi.diagnoser.signatures import reachability

__all__ = ["ANALYSED_UP_TO", "Analysis", "Edge", "analyse", "fewest_removals", "format_analysis", "isolable_scenario"]

#: ``(source, destination)`` robot indices of a directed edge: the destination receives from the source.
Edge = tuple[int, int]
#: An exact search for the fewest removals tries up to this many edges on cycles (then depth-first search).
EXACT_UP_TO = 20
#: ... and sets of up to this many of them.
EXACT_SET = 4


@dataclass(frozen=True, slots=True)
class Analysis:
    """The single faults of a fleet that cannot be told apart, and what would fix it."""

    robots: tuple[str, ...]
    coupling: str
    #: Every single fault, as ``"sensor m"``, ``"actuator r1"``, ``"link m->r1"``, in that order.
    faults: tuple[str, ...]
    #: Groups (two or more) of faults with the same pattern, each in :attr:`faults` order.
    indistinct: tuple[tuple[str, ...], ...]
    #: The edges whose removal makes every fault isolable (empty when they already are).
    remove: tuple[Edge, ...]
    #: Whether :attr:`remove` is the fewest possible (an exact search), or a depth-first search's.
    fewest: bool

    @property
    def isolable(self) -> bool:
        return not self.indistinct

    def edge_name(self, edge: Edge) -> str:
        return f"{self.robots[edge[0]]}->{self.robots[edge[1]]}"

    def as_dict(self) -> dict[str, object]:
        return {
            "robots": list(self.robots),
            "coupling": self.coupling,
            "faults": list(self.faults),
            "isolable": self.isolable,
            "indistinct": [list(g) for g in self.indistinct],
            "remove_edges": [self.edge_name(e) for e in self.remove],
            "fewest": self.fewest,
        }


#: The largest fleet :func:`analyse` takes (``fdi isolability`` refuses a bigger one, naming this size):
#: its patterns hold a reference bit per robot a fault reaches, up to N^2 for a ring.
ANALYSED_UP_TO = 1000


def edges_of(adjacency: Sequence[Sequence[int]]) -> list[Edge]:
    """The graph's edges ``(source, destination)``, in destination then source order."""
    return [(j, i) for i, row in enumerate(adjacency) for j, a in enumerate(row) if a]


def patterns(robots: Sequence[str], adjacency: Sequence[Sequence[int]], coupling: str) -> dict[str, frozenset[str]]:
    """Every single fault's pattern: the residuals it fires (``ref r``, ``innov r``, ``link j->i``)."""
    reach = reachability(adjacency)
    out: dict[str, frozenset[str]] = {}
    for j, r in enumerate(robots):
        downstream = frozenset(f"ref {robots[i]}" for i, bit in enumerate(reach[j]) if bit)
        sensed = downstream if coupling == "sensed" else frozenset({f"ref {r}"})
        out[f"sensor {r}"] = sensed | {f"innov {r}"}
        out[f"actuator {r}"] = downstream
    for j, i in edges_of(adjacency):
        name = f"{robots[j]}->{robots[i]}"
        out[f"link {name}"] = frozenset({f"link {name}"})
    return out


def indistinct_groups(pattern: dict[str, frozenset[str]]) -> tuple[tuple[str, ...], ...]:
    """The groups of two or more faults with equal patterns, in the faults' order."""
    by: dict[frozenset[str], list[str]] = {}
    for fault, p in pattern.items():
        by.setdefault(p, []).append(fault)
    return tuple(tuple(g) for g in by.values() if len(g) > 1)


def _acyclic(n: int, edges: Iterable[Edge]) -> bool:
    """Kahn's algorithm: whether the directed graph on ``n`` nodes has no cycle."""
    into = [0] * n
    out: list[list[int]] = [[] for _ in range(n)]
    for j, i in edges:
        out[j].append(i)
        into[i] += 1
    ready = [v for v in range(n) if into[v] == 0]
    seen = 0
    while ready:
        v = ready.pop()
        seen += 1
        for w in out[v]:
            into[w] -= 1
            if into[w] == 0:
                ready.append(w)
    return seen == n


def _back_edges(n: int, edges: Sequence[Edge]) -> tuple[Edge, ...]:
    """The back edges of a depth-first search from each robot in fleet order: removing them leaves no cycle."""
    out: list[list[int]] = [[] for _ in range(n)]
    for j, i in edges:
        out[j].append(i)
    state = [0] * n  # 0 unseen, 1 on the stack, 2 done
    back: list[Edge] = []
    for root in range(n):
        if state[root]:
            continue
        stack = [(root, iter(sorted(out[root])))]
        state[root] = 1
        while stack:
            v, nxt = stack[-1]
            w = next(nxt, None)
            if w is None:
                state[v] = 2
                stack.pop()
            elif state[w] == 1:
                back.append((v, w))
            elif state[w] == 0:
                state[w] = 1
                stack.append((w, iter(sorted(out[w]))))
    return tuple(back)


def fewest_removals(adjacency: Sequence[Sequence[int]]) -> tuple[tuple[Edge, ...], bool]:
    """The fewest edges whose removal leaves no cycle, and whether that is proven the fewest.

    Only edges on a cycle can matter (an edge between two robots that do not share a
    cycle is on none). Up to :data:`EXACT_UP_TO` of them, every set of up to
    :data:`EXACT_SET` is tried, smallest first, preferring edges into robots early in
    fleet order; beyond that, the back edges of a depth-first search (no cycle is left,
    but fewer edges might do).
    """
    n = len(adjacency)
    edges = edges_of(adjacency)
    if _acyclic(n, edges):
        return (), True
    reach = reachability(adjacency)
    on_cycle = sorted((e for e in edges if reach[e[1]][e[0]]), key=lambda e: (e[1], e[0]))
    if len(on_cycle) <= EXACT_UP_TO:
        for size in range(1, EXACT_SET + 1):
            for chosen in combinations(on_cycle, size):
                drop = set(chosen)
                if _acyclic(n, (e for e in edges if e not in drop)):
                    return tuple(chosen), True
    return _back_edges(n, edges), False


def analyse(robots: Sequence[str], adjacency: Sequence[Sequence[int]], coupling: str) -> Analysis:
    """The single faults of the fleet that cannot be told apart, and the fewest edges to remove."""
    pattern = patterns(robots, adjacency, coupling)
    groups = indistinct_groups(pattern)
    remove: tuple[Edge, ...] = ()
    fewest = True
    if groups:
        remove, fewest = fewest_removals(adjacency)
    return Analysis(tuple(robots), coupling, tuple(pattern), groups, remove, fewest)


def without_edges(adjacency: Sequence[Sequence[int]], remove: Iterable[Edge]) -> list[list[int]]:
    """The adjacency matrix with the ``(source, destination)`` edges removed."""
    a = [list(row) for row in adjacency]
    for j, i in remove:
        a[i][j] = 0
    return a


def isolable_scenario(scenario: Scenario, analysis: Analysis) -> Scenario:
    """``scenario`` without the edges :attr:`Analysis.remove` names (and their ``[[links]]``), renamed ``-isolable``;
    ``scenario`` itself when nothing needs to go."""
    if not analysis.remove:
        return scenario
    ids = scenario.ids
    dropped = {(ids[j], ids[i]) for j, i in analysis.remove}
    doc = scenario.as_dict()
    doc["name"] = f"{scenario.name}-isolable"
    names = ", ".join(f"{a}->{b}" for a, b in sorted(dropped))
    doc["description"] = f"{scenario.name} without {names}: every single fault isolable (fdi isolability)"
    remove = set(analysis.remove)
    doc["graph"] = graph_table(ids, tuple(tuple(j for j in row if (j, i) not in remove)
                                          for i, row in enumerate(scenario.inputs)))  # fmt: skip
    doc["links"] = [link for link in doc["links"] if (link["from"], link["to"]) not in dropped]
    return from_dict(doc, source=f"<{scenario.name} made isolable>")


def format_analysis(scenario: Scenario, analysis: Analysis) -> str:
    """What ``fdi isolability`` prints: the faults that cannot be told apart, and the change that fixes them."""
    ids = scenario.ids
    n_edges = len(scenario.edges)
    bad = sum(len(g) for g in analysis.indistinct)
    lines = [f"{scenario.name}: {len(ids)} robots, {n_edges} edges, {analysis.coupling} coupling; "
             f"{len(analysis.faults)} single faults, {bad} cannot be told apart"]  # fmt: skip
    for group in analysis.indistinct:
        lines.append(f"  same pattern: {', '.join(group)}")
    kinds = {f.split()[0] for g in analysis.indistinct for f in g}
    for kind, why in (("sensor", "its robot's innovation"), ("link", "the edge's staleness")):
        if kind not in kinds:
            lines.append(f"every {kind} fault is isolable ({why})")
    if analysis.isolable:
        lines.append("every single fault is isolable: nothing to change")
        return "\n".join(lines)
    lines.append("the robots of a cycle reach each other, so their reference residuals fire together; "
                 "no added edge can split a cycle")  # fmt: skip
    edges = ", ".join(analysis.edge_name(e) for e in analysis.remove)
    count = "the fewest" if analysis.fewest else "a depth-first search's (fewer may do)"
    kept = without_edges(scenario.adjacency, analysis.remove)
    roots = [ids[i] for i in range(len(ids)) if not any(kept[i])]
    verbs = "has no leader and tracks" if len(roots) == 1 else "have no leader and track"
    lines.append(f"remove {len(analysis.remove)} edge(s), {count}: {edges}; then every single fault is isolable, "
                 f"and {', '.join(roots)} {verbs} the path")  # fmt: skip
    lines.append("or keep the graph and add a residual family local to each robot that its actuator fault fires "
                 "(an odometer's speed against the command; fdi has none: the isum detector's innovation sums see "
                 "strong actuator faults, not what the filter absorbs)")  # fmt: skip
    return "\n".join(lines)
