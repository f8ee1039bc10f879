"""The fault signature table, derived from the adjacency matrix, and isolability.

A fault at robot ``j`` fires the reference residual of every robot reachable from
``j`` along the information flow (``j`` included: ``j -> i`` when ``a_ij = 1``)
and, for a sensor fault, the innovation of ``j`` alone. For the paper's chain this
is the paper's Table 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

Signature = tuple[int, ...]


def reachability(adjacency: Sequence[Sequence[int]]) -> tuple[Signature, ...]:
    """``R[j][i] = 1`` when information flows from robot ``j`` to robot ``i`` (``R[j][j] = 1``)."""
    n = len(adjacency)
    out = []
    for j in range(n):
        seen = {j}
        stack = [j]
        while stack:
            src = stack.pop()
            for i in range(n):
                if adjacency[i][src] and i not in seen:
                    seen.add(i)
                    stack.append(i)
        out.append(tuple(1 if i in seen else 0 for i in range(n)))
    return tuple(out)


@dataclass(frozen=True, slots=True)
class Hypothesis:
    """A fault location and class with the residual pattern it produces."""

    robot: str
    kind: str  # "sensor" (fires its innovation too) or "actuator" (reference only)
    reference: Signature
    innovation: Signature

    @property
    def pattern(self) -> Signature:
        return self.reference + self.innovation


@dataclass(frozen=True, slots=True)
class Match:
    """The outcome of matching a fired pattern against the table."""

    isolated: str | None
    candidates: tuple[str, ...]
    distance: int


@dataclass(frozen=True, slots=True)
class Cover:
    """Reference alarms that no isolated robot explains, and the robots that could (the ``local`` rule)."""

    unexplained: frozenset[str]
    #: Robots whose reach covers every unexplained alarm, in fleet order.
    covering: tuple[str, ...]
    #: Robots that fired anything in the episode.
    fired: frozenset[str]

    @property
    def upstream_silent(self) -> bool:
        """Whether a covering robot has not fired yet (it may still show its own fault)."""
        return any(j not in self.fired for j in self.covering)

    @property
    def source(self) -> str | None:
        """The one covering robot whose own reference residual fired, if there is exactly one."""
        sources = [j for j in self.covering if j in self.unexplained]
        return sources[0] if len(sources) == 1 else None


@dataclass(frozen=True, slots=True)
class SignatureTable:
    """Structural signatures of every fault hypothesis of a fleet."""

    robots: tuple[str, ...]
    reference: tuple[Signature, ...]  # row j: reference residuals fired by a fault at robot j
    #: Row i: the robots robot i receives from (its in-edges' sources), in fleet order.
    inputs: tuple[tuple[str, ...], ...] = ()

    @classmethod
    def from_adjacency(cls, robots: Sequence[str], adjacency: Sequence[Sequence[int]]) -> SignatureTable:
        if len(adjacency) != len(robots):
            raise ValueError(f"adjacency has {len(adjacency)} rows for {len(robots)} robots")
        inputs = tuple(tuple(r for r, a in zip(robots, row, strict=True) if a) for row in adjacency)
        return cls(tuple(robots), reachability(adjacency), inputs)

    def in_neighbours(self, robot: str) -> tuple[str, ...]:
        """The robots ``robot`` receives from (none if the table was built without the graph)."""
        return self.inputs[self.robots.index(robot)] if self.inputs else ()

    def innovation(self, j: int) -> Signature:
        return tuple(1 if i == j else 0 for i in range(len(self.robots)))

    def hypotheses(self) -> tuple[Hypothesis, ...]:
        zero = (0,) * len(self.robots)
        out = []
        for j, r in enumerate(self.robots):
            out.append(Hypothesis(r, "sensor", self.reference[j], self.innovation(j)))
            out.append(Hypothesis(r, "actuator", self.reference[j], zero))
        return tuple(out)

    def reach(self, robot: str) -> frozenset[str]:
        """The robots a fault at ``robot`` fires the reference residual of (``robot`` included)."""
        row = self.reference[self.robots.index(robot)]
        return frozenset(r for r, bit in zip(self.robots, row, strict=True) if bit)

    def cover(self, reference: Iterable[str], isolated: Iterable[str], fired: Iterable[str]) -> Cover:
        """Which fired reference residuals the ``isolated`` robots leave unexplained, and who covers them."""
        explained = {m for j in isolated for m in self.reach(j)}
        unexplained = frozenset(r for r in reference if r not in explained)
        covering = tuple(j for j in self.robots if unexplained <= self.reach(j)) if unexplained else ()
        return Cover(unexplained, covering, frozenset(fired))

    def as_dict(self) -> dict[str, list[int]]:
        """``{fault_robot: [0|1 per robot]}`` of the reference family (the paper's Table 1)."""
        return {r: list(self.reference[j]) for j, r in enumerate(self.robots)}

    def match(self, reference: Signature, innovation: Signature, unknown: frozenset[int] = frozenset()) -> Match:
        """Exact match -> isolated; otherwise the robots of the nearest signatures.

        ``unknown`` holds the indices of robots whose reference residuals were not
        judged (a timing condition): their reference bits match anything.
        """
        fired = reference + innovation
        n = len(self.robots)
        known = [i >= n or i not in unknown for i in range(2 * n)]
        scored = [
            (sum(a != b for a, b, ok in zip(h.pattern, fired, known, strict=True) if ok), h) for h in self.hypotheses()
        ]
        best = min(d for d, _ in scored)
        robots = tuple(dict.fromkeys(h.robot for d, h in scored if d == best))
        isolated = robots[0] if best == 0 and len(robots) == 1 else None
        return Match(isolated, robots, best)

    def isolability(self) -> dict[str, object]:
        """Which fault locations the table can tell apart.

        Returns groups of robots whose reference signatures coincide (a reference
        residual alone cannot separate them) and groups whose sensor-fault
        signatures coincide (not isolable at all).
        """

        def groups(key: list[Signature]) -> list[list[str]]:
            by: dict[Signature, list[str]] = {}
            for r, sig in zip(self.robots, key, strict=True):
                by.setdefault(sig, []).append(r)
            return [g for g in by.values() if len(g) > 1]

        ref_groups = groups(list(self.reference))
        sensor = [h.pattern for h in self.hypotheses() if h.kind == "sensor"]
        actuator = [h.pattern for h in self.hypotheses() if h.kind == "actuator"]
        return {
            "reference_indistinct": ref_groups,
            "sensor_faults_isolable": not groups(sensor),
            "actuator_faults_isolable": not groups(actuator),
            "actuator_indistinct": groups(actuator),
        }
