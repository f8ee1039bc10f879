"""The diagnoser's intake: each robot's batches checked for order, counted, held until their link lets them
through, then handed on in order; what waited too long in this process's own queue is shed.

:class:`Intake` takes a robot's batch (or a host's, as rows) on Zenoh's threads: a batch
that repeats a robot's steps is refused, the rest is counted (``received``, ``lost`` to an
emulated link, latency) and held in :class:`Releases`. A batch is due at its *release*
time: its arrival, plus the delay its robot -> diagnoser link emulates (``[[links]]`` to
``diagnoser``). The main loop takes what is due a slice at a time (:data:`SLICE`), so it
answers a signal, a clock change and the silence check between two slices however far
behind it is. What has been due for more than :data:`SHED_AFTER_S` has waited here, in
this process, while it was starved: judging it now would only put the diagnoser further
behind, so the loop hands it to :meth:`~fdi.diagnoser.decision.Diagnoser.skip` (counted,
in an ``overload``), never queuing without bound.
"""

from __future__ import annotations

import heapq
from collections.abc import Callable
from typing import Final

import numpy as np

from fdi.base.scenario import Scenario
from fdi.diagnoser.fleet import ResidualRows
from fdi.protocol.links import DIAGNOSER, LinkModel
from fdi.protocol.messages import Residual
from fdi.protocol.stats import LatencyStats

__all__ = ["SHED_AFTER_S", "SLICE", "Intake", "Releases"]

#: Wall-clock seconds a batch may have been due before it is shed instead of judged.
SHED_AFTER_S: Final = 2.0
#: The most residuals (a robot's, or a host's rows) the main loop judges between two looks at its signals,
#: clocks and silences: about 0.2 s of judging one at a time, as during a timing condition.
SLICE: Final = 10_000

Batch = list[Residual | ResidualRows]


class Releases:
    """Batches by release time (ties in arrival order). Not thread-safe: the diagnoser's ``cond`` guards it."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Batch]] = []
        self._order = 0

    def __bool__(self) -> bool:
        return bool(self._heap)

    def __len__(self) -> int:
        return len(self._heap)

    def put(self, release: float, batch: Batch) -> None:
        """Hold ``batch`` until the wall clock reaches ``release``."""
        heapq.heappush(self._heap, (release, self._order, batch))
        self._order += 1

    def next_at(self) -> float | None:
        """When the next batch is due (None: nothing held)."""
        return self._heap[0][0] if self._heap else None

    def take(self, now: float, most: int = SLICE, shed_after: float = SHED_AFTER_S) -> tuple[Batch, Batch]:
        """What is due at ``now``, in release order: (to judge: batches of at most ``most`` residuals in all, or one
        bigger batch; to shed: every batch due for more than ``shed_after`` s before the first one to judge)."""
        judge: Batch = []
        shed: Batch = []
        taken = 0
        heap = self._heap
        while heap and heap[0][0] <= now:
            if heap[0][0] < now - shed_after:
                shed.extend(heapq.heappop(heap)[2])
                continue
            size = sum(len(m) if isinstance(m, ResidualRows) else 1 for m in heap[0][2])
            if taken and taken + size > most:
                break
            judge.extend(heapq.heappop(heap)[2])
            taken += size
        return judge, shed

    def drain(self) -> Batch:
        """Everything held, due or not (the run is stopping)."""
        out = [m for _, _, batch in sorted(self._heap) for m in batch]
        self._heap.clear()
        return out


class Intake:
    """What the diagnoser has taken of each robot's stream, and the batches held for release.

    Not thread-safe: the diagnoser's ``cond`` guards every call. ``clock`` and ``speed``
    are the run's: an emulated link delays a batch in wall-clock seconds at realtime only.
    """

    def __init__(self, scenario: Scenario, clock: str, speed: float) -> None:
        ids = scenario.ids
        self.links = {r: LinkModel(scenario.link(r, DIAGNOSER), scenario.seed, r, DIAGNOSER) for r in ids}
        self.latency = {r: LatencyStats() for r in ids}
        self.received = dict.fromkeys(ids, 0)
        self.lost = dict.fromkeys(ids, 0)
        self.last_k = dict.fromkeys(ids, -1)
        self.held = Releases()
        self._last_release = dict.fromkeys(ids, 0.0)
        self._scale = 1.0 / speed if clock == "realtime" else 0.0

    def take_rows(self, rows: ResidualRows, arrived: float, send_time: float) -> bool:
        """Hold a host's whole batch as rows, if every robot of it is new and never impaired; False (nothing
        done) otherwise: :meth:`take` then takes it robot by robot, refusing what it must."""
        batch = rows.batch
        loc, k = batch.ints[:, 0], batch.ints[:, 1]
        counts = np.bincount(loc, minlength=len(batch.robots))
        first = np.full(len(batch.robots), np.iinfo(np.int64).max)
        np.minimum.at(first, loc, k)
        last = np.full(len(batch.robots), -1)
        np.maximum.at(last, loc, k)
        present = np.flatnonzero(counts).tolist()
        names = [batch.robots[i] for i in present]
        if any(
            self.links[r].spec is not None or int(first[i]) <= self.last_k[r]
            for i, r in zip(present, names, strict=True)
        ):
            return False
        release = arrived
        for i, r in zip(present, names, strict=True):
            count = int(counts[i])
            self.received[r] += count
            self.last_k[r] = int(last[i])
            self.latency[r].add(arrived - send_time, 0.0, count)
            release = max(release, self._last_release[r])
        for r in names:
            self._last_release[r] = release
        self.held.put(release, [rows])
        return True

    def take(self, r: str, residuals: list[Residual], arrived: float, send_time: float,
             refuse: Callable[[str], None]) -> bool:  # fmt: skip
        """Hold one robot's residuals of a batch; False, and ``refuse`` told why, if they are not its next steps."""
        if r not in self.links:  # the subscription is */steps: anyone may publish there
            refuse(f"steps of {r!r}, not a robot of this fleet")
            return False
        first, newest = residuals[0].k, self.last_k[r]
        if first <= newest:  # one robot's batches come in order: replayed or forged
            refuse(f"steps of {r!r} from {first} again (newest {newest})")
            return False
        link = self.links[r]
        if link.spec is None:  # never impaired: the batch arrives (and is released) as one
            self.received[r] += len(residuals)
            self.last_k[r] = max(self.last_k[r], residuals[-1].k)
            self.latency[r].add(arrived - send_time, 0.0, len(residuals))
            self._last_release[r] = release = max(arrived, self._last_release[r])
            self.held.put(release, [*residuals])
            return True
        for msg in residuals:
            self.received[r] += 1
            self.last_k[r] = max(self.last_k[r], msg.k)
            extra = link.extra_delay(msg.t)
            if extra is None:
                self.lost[r] += 1
                continue
            self.latency[r].add(arrived - send_time, extra)
            # One link is FIFO (as TCP is): jitter delays a message, never reorders one robot's stream.
            release = max(arrived + extra * self._scale, self._last_release[r])
            self._last_release[r] = release
            self.held.put(release, [msg])
        return True
