"""The residuals waiting to be judged, step by step: single messages and robot hosts' rows, in arrival order.

The diagnoser judges in simulation-time order up to its watermark
(``fdi.diagnoser.decision``), so what arrives waits here, per step. A robot's
:class:`~fdi.protocol.messages.Residual` is one entry; a host's batch is one
entry per step it holds (:class:`~fdi.diagnoser.fleet.ResidualRows`), so a quiet
step of a fleet in hosts is judged from the batches' columns without a message per
robot. Each entry keeps its arrival order: taken one by one, a step's residuals come
in fleet order, then arrival order, whatever form they came in.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fdi.diagnoser.fleet import Columns, ResidualRows, steps_heard
from fdi.protocol.messages import HostSteps, Residual

__all__ = ["Waiting", "WaitingSteps"]


@dataclass(slots=True)
class Waiting:
    """The residuals of one step waiting to be judged, and how many in all."""

    #: (fleet index, arrival order, a residual or a host's rows of this step); a host's rows: their lowest index.
    entries: list[tuple[int, int, Residual | ResidualRows]] = field(default_factory=list)
    count: int = 0
    #: Whether every entry is a host's rows (then :meth:`columns` needs no message at all).
    rows_only: bool = True

    def singles(self, index_of: Mapping[str, int], only: list[int] | None = None) -> list[tuple[int, int, Residual]]:
        """The residuals one by one as (fleet index, arrival order, residual): fleet order, then arrival order
        (``only``: of these robots)."""
        out: list[tuple[int, int, Residual]] = []
        for index, order, msg in self.entries:
            if isinstance(msg, ResidualRows):
                if only is not None:
                    pick = np.isin(msg.index, only)
                    if not pick.any():
                        continue
                    msg = ResidualRows(msg.batch, msg.rows[pick], msg.index[pick])
                out.extend((index_of[m.robot], order, m) for m in msg.residuals())
            elif only is None or index in only:
                out.append((index, order, msg))
        out.sort(key=lambda e: (e[0], e[1]))
        return out

    def columns(self, robots: int, index_of: Mapping[str, int]) -> Columns | None:
        """The step as columns in fleet order, or None unless it holds each of ``robots`` once, at one time."""
        if self.count != robots:
            return None
        if self.rows_only:
            return Columns.of_rows([msg for _, _, msg in self.entries], robots)  # type: ignore[misc]
        entries = self.singles(index_of)
        t = entries[0][2].t
        if not all(e[0] == i and e[2].t == t for i, e in enumerate(entries)):
            return None
        return Columns.of([m for _, _, m in entries])


class WaitingSteps:
    """Every step with residuals waiting, oldest first."""

    def __init__(self) -> None:
        self._by_step: dict[int, Waiting] = {}
        self._steps: list[int] = []  # a heap of the keys of _by_step
        self._order = 0
        #: Per robot host (name, robots): the fleet index of each of its robots (:meth:`rows_of`).
        self._host_index: dict[tuple[str, tuple[str, ...]], NDArray[np.int64]] = {}

    def rows_of(self, batch: HostSteps, index_of: Mapping[str, int]) -> ResidualRows | None:
        """A host's batch as rows in fleet indices; None if it carries a robot outside the fleet."""
        key = (batch.host, batch.robots)
        index = self._host_index.get(key)
        if index is None:
            if any(r not in index_of for r in batch.robots):
                return None
            index = self._host_index[key] = np.array([index_of[r] for r in batch.robots], dtype=np.int64)
        return ResidualRows(batch, np.arange(len(batch.ints)), index[batch.ints[:, 0]])

    def add(self, index: int, msg: Residual) -> None:
        """One robot's residual (``index``: its place in the fleet)."""
        self._order += 1
        waiting = self._step(msg.k)
        waiting.entries.append((index, self._order, msg))
        waiting.count += 1
        waiting.rows_only = False

    def add_rows(self, part: ResidualRows) -> None:
        """A host's rows: one entry for each step, its rows in arrival order."""
        k = part.k
        by_step = np.argsort(k, kind="stable")
        ks = k[by_step]
        cuts = [0, *(np.flatnonzero(np.diff(ks)) + 1).tolist(), len(ks)]
        for a, b in itertools.pairwise(cuts):
            rows = by_step[a:b]
            self._order += 1
            step = ResidualRows(part.batch, part.rows[rows], part.index[rows])
            waiting = self._step(int(ks[a]))
            waiting.entries.append((int(step.index.min()), self._order, step))
            waiting.count += b - a

    def pop(self, upto: int) -> Iterator[tuple[int, Waiting]]:
        """Take the waiting steps up to ``upto``, oldest first (a step added meanwhile is taken in its turn)."""
        while self._steps and self._steps[0] <= upto:
            k = heapq.heappop(self._steps)
            yield k, self._by_step.pop(k)

    def drop(self, upto: int, index_of: Mapping[str, int]) -> Iterator[tuple[int, int]]:
        """Take the steps up to ``upto`` unjudged: per entry, a robot's fleet index and how many of its steps."""
        for _, waiting in self.pop(upto):
            for i, count, _ in steps_heard((m for _, _, m in waiting.entries), index_of):
                yield i, count

    def _step(self, k: int) -> Waiting:
        waiting = self._by_step.get(k)
        if waiting is None:
            waiting = self._by_step[k] = Waiting()
            heapq.heappush(self._steps, k)
        return waiting
