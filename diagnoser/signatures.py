"""The fault signature table, derived from the graph, and isolability.

A fault at robot ``j`` fires the reference residual of every robot reachable from
``j`` along the information flow (``j`` included: ``j -> i`` when ``a_ij = 1``)
and, for a sensor fault, the innovation of ``j`` alone. For the paper's chain this
is the paper's Table 1.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

Signature = tuple[int, ...]


def reachability(adjacency: Sequence[Sequence[int]]) -> tuple[Signature, ...]:
    """``R[j][i] = 1`` when information flows from robot ``j`` to robot ``i`` (``R[j][j] = 1``)."""
    return SignatureTable.from_adjacency([str(i) for i in range(len(adjacency))], adjacency).reference


def _search(start: int, edges: Sequence[Sequence[int]], most: int | None = None) -> set[int]:
    """The nodes reachable from ``start`` along ``edges`` (``edges[u]``: where ``u`` leads), ``start`` included;
    with ``most``, the search stops once it has found that many."""
    seen = {start}
    stack = [start]
    while stack and (most is None or len(seen) < most):
        for i in edges[stack.pop()]:
            if i not in seen:
                seen.add(i)
                stack.append(i)
    return seen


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


#: Up to this many robots the summary carries the whole table (N x N bits) and its isolability groups; a
#: bigger fleet's summary carries each fault's count of fired residuals instead (a 100,000-ring's table has 10^10).
DENSE_TABLE_UP_TO = 200


@dataclass(frozen=True, slots=True)
class SignatureTable:
    """Structural signatures of every fault hypothesis of a fleet, kept as the graph and derived on demand.

    A robot's reach (the reference residuals its fault fires) is a search of the graph from
    it, made the first time it is asked for and kept: a star of N robots costs 2N - 1 entries,
    a chain N^2 / 2, and only the robots asked about are searched. :attr:`reference`, the dense
    table, is for small fleets (tests, ``fdi isolability``, the summary up to
    :data:`DENSE_TABLE_UP_TO` robots).
    """

    robots: tuple[str, ...]
    #: Row i: the robots robot i receives from (its in-edges' sources), in fleet order.
    inputs: tuple[tuple[str, ...], ...]
    _index: dict[str, int] = field(init=False, repr=False, compare=False)
    _outputs: tuple[tuple[int, ...], ...] = field(init=False, repr=False, compare=False)
    _inputs_at: tuple[tuple[int, ...], ...] = field(init=False, repr=False, compare=False)
    _reach: dict[int, frozenset[int]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.inputs) != len(self.robots):
            raise ValueError(f"the graph has {len(self.inputs)} rows for {len(self.robots)} robots")
        index = {r: i for i, r in enumerate(self.robots)}
        inputs_at = tuple(tuple(index[src] for src in row) for row in self.inputs)
        outputs: list[list[int]] = [[] for _ in self.robots]
        for i, row in enumerate(inputs_at):
            for src in row:
                outputs[src].append(i)
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "_inputs_at", inputs_at)
        object.__setattr__(self, "_outputs", tuple(tuple(o) for o in outputs))
        object.__setattr__(self, "_reach", {})

    @classmethod
    def from_inputs(cls, robots: Sequence[str], inputs: Sequence[Sequence[int]]) -> SignatureTable:
        """The table of a graph given as in-neighbour indices per robot (:attr:`Scenario.inputs`)."""
        ids = tuple(robots)
        if len(inputs) != len(ids):
            raise ValueError(f"the graph has {len(inputs)} rows for {len(ids)} robots")
        return cls(ids, tuple(tuple(ids[j] for j in sorted(row)) for row in inputs))

    @classmethod
    def from_adjacency(cls, robots: Sequence[str], adjacency: Sequence[Sequence[int]]) -> SignatureTable:
        if len(adjacency) != len(robots):
            raise ValueError(f"adjacency has {len(adjacency)} rows for {len(robots)} robots")
        return cls.from_inputs(robots, [[j for j, a in enumerate(row) if a] for row in adjacency])

    def in_neighbours(self, robot: str) -> tuple[str, ...]:
        """The robots ``robot`` receives from."""
        return self.inputs[self._index[robot]]

    def index(self, robot: str) -> int:
        """The robot's position in the fleet (a ``KeyError`` for an id that is not one)."""
        return self._index[robot]

    def _reach_of(self, j: int) -> frozenset[int]:
        """The indices a fault at robot ``j`` fires the reference residual of: a search of the graph, kept."""
        got = self._reach.get(j)
        if got is None:
            got = self._reach[j] = frozenset(_search(j, self._outputs))
        return got

    def reach(self, robot: str) -> frozenset[str]:
        """The robots a fault at ``robot`` fires the reference residual of (``robot`` included)."""
        return frozenset(self.robots[i] for i in self._reach_of(self._index[robot]))

    def reaches(self, source: str, robot: str) -> bool:
        """Whether a fault at ``source`` fires ``robot``'s reference residual."""
        return self._index[robot] in self._reach_of(self._index[source])

    def downstream_of(self, robots: Iterable[str]) -> set[str]:
        """The robots that a fault at another robot of ``robots`` reaches: O(the reaches of ``robots``)."""
        out: set[int] = set()
        for r in robots:
            j = self._index[r]
            out.update(i for i in self._reach_of(j) if i != j)
        return {self.robots[i] for i in out}

    @property
    def reference(self) -> tuple[Signature, ...]:
        """Row j: the reference residuals a fault at robot j fires, as N bits (N x N in all: small fleets)."""
        n = len(self.robots)
        return tuple(tuple(1 if i in reach else 0 for i in range(n)) for reach in map(self._reach_of, range(n)))

    def innovation(self, j: int) -> Signature:
        return tuple(1 if i == j else 0 for i in range(len(self.robots)))

    def hypotheses(self) -> tuple[Hypothesis, ...]:
        zero = (0,) * len(self.robots)
        out = []
        for j, (r, ref) in enumerate(zip(self.robots, self.reference, strict=True)):
            out.append(Hypothesis(r, "sensor", ref, self.innovation(j)))
            out.append(Hypothesis(r, "actuator", ref, zero))
        return tuple(out)

    def cover(self, reference: Iterable[str], isolated: Iterable[str], fired: Iterable[str]) -> Cover:
        """Which fired reference residuals the ``isolated`` robots leave unexplained, and who covers them."""
        explained = {m for j in isolated for m in self._reach_of(self._index[j])}
        unexplained_i = {self._index[r] for r in reference} - explained
        unexplained = frozenset(self.robots[i] for i in unexplained_i)
        covering: tuple[str, ...] = ()
        if unexplained_i:  # only robots upstream of every unexplained alarm can cover it: search back from one
            some = next(iter(unexplained_i))
            upstream = self._upstream_of(some)
            covering = tuple(self.robots[j] for j in sorted(upstream) if unexplained_i <= self._reach_of(j))
        return Cover(unexplained, covering, frozenset(fired))

    def _upstream_of(self, i: int) -> set[int]:
        """The robots whose fault reaches robot ``i`` (``i`` included): a search of the graph backwards."""
        return _search(i, self._inputs_at)

    def as_dict(self) -> dict[str, list[int]]:
        """``{fault_robot: [0|1 per robot]}`` of the reference family (the paper's Table 1)."""
        return {r: list(row) for r, row in zip(self.robots, self.reference, strict=True)}

    def match(self, reference: Signature, innovation: Signature, unknown: frozenset[int] = frozenset()) -> Match:
        """Exact match -> isolated; otherwise the robots of the nearest signatures.

        ``unknown`` holds the indices of robots whose reference residuals were not
        judged (a timing condition): their reference bits match anything.

        Notes
        -----
        The distance of hypothesis ``(j, kind)`` to the fired pattern is
        ``|reach(j) \\ U Δ R \\ U| + |inn(j) Δ I|`` (``R``, ``I`` the fired reference and
        innovation bits, ``U`` the unknown ones), counted over ``reach(j)`` and ``R``
        without building the dense rows: O(sum of the reaches), not O(N^2) per hypothesis.
        """
        fired = {i for i, bit in enumerate(reference) if bit} - unknown
        innov = {i for i, bit in enumerate(innovation) if bit}
        scored: list[tuple[int, str]] = []
        for j, r in enumerate(self.robots):
            reach = self._reach_of(j)
            known_reach = len(reach - unknown) if unknown else len(reach)
            both = sum(1 for i in reach if i in fired)
            ref = (known_reach - both) + (len(fired) - both)
            sensor = ref + len(innov - {j}) + (0 if j in innov else 1)
            actuator = ref + len(innov)
            scored.append((min(sensor, actuator), r))
        best = min(d for d, _ in scored)
        robots = tuple(r for d, r in scored if d == best)
        isolated = robots[0] if best == 0 and len(robots) == 1 else None
        return Match(isolated, robots, best)

    def isolability(self) -> dict[str, object]:
        """Which fault locations the table can tell apart.

        Returns groups of robots whose reference signatures coincide (a reference
        residual alone cannot separate them) and groups whose sensor-fault
        signatures coincide (not isolable at all).
        """

        def groups(key: list[frozenset[int]]) -> list[list[str]]:
            by: dict[frozenset[int], list[str]] = {}
            for r, sig in zip(self.robots, key, strict=True):
                by.setdefault(sig, []).append(r)
            return [g for g in by.values() if len(g) > 1]

        reaches = [self._reach_of(j) for j in range(len(self.robots))]
        actuator = groups(reaches)
        return {
            "reference_indistinct": actuator,
            # a sensor fault fires its own innovation too, which no other robot's does
            "sensor_faults_isolable": True,
            "actuator_faults_isolable": not actuator,
            "actuator_indistinct": actuator,
        }

    def summary_tables(self) -> dict[str, Any]:
        """The summary's tables: the dense ones up to :data:`DENSE_TABLE_UP_TO` robots, else the counts.

        A bigger fleet gets ``signature_table = {}`` and ``signature_sizes`` (how many reference residuals
        each fault fires) where the reaches are cheap (at most 100 N entries in all), and nothing more.
        """
        if len(self.robots) <= DENSE_TABLE_UP_TO:
            return {
                "signature_table": self.as_dict(),
                "innovation_signature_table": {r: list(self.innovation(j)) for j, r in enumerate(self.robots)},
                "isolability": self.isolability(),
            }
        out: dict[str, Any] = {"signature_table": {}}
        if self._cheap():
            out["signature_sizes"] = {r: len(self._reach_of(j)) for j, r in enumerate(self.robots)}
        return out

    def _cheap(self, per_robot: int = 100) -> bool:
        """Whether every reach together holds at most ``per_robot`` entries a robot (a star, a tree: yes; a
        chain or a ring: no). Counted without keeping the reaches, and given up as soon as it is over."""
        left = per_robot * len(self.robots)
        for j in range(len(self.robots)):
            left -= len(_search(j, self._outputs, most=left + 1))
            if left < 0:
                return False
        return True
