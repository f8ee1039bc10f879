"""A robot process's wall clock, and the ``clock_skew`` fault that puts it off the fleet's.

Every process of a realtime fleet steps on the wall clock from one start time
(step ``k`` at ``t0 + k te / speed``), stamps what it sends with it, and refuses
a neighbour's step that its clock says cannot have been sent yet
(``fdi.protocol.meaning.ahead_of_clock``). A robot whose clock is ``magnitude`` s
off therefore ticks that much early (ahead, > 0) or late (behind, < 0), stamps
its messages so, and refuses its neighbours' steps as from its future, or measures
their age, by its wrong clock (their freshness, within seconds, by the machine's): that is
:class:`WallClock`, ``time.time()`` plus the offset of the ``clock_skew`` faults
active at the robot's step. A clock that jumps ahead makes its robot run the
steps it now owes back to back; one that jumps back makes it wait. The
diagnoser names such a clock from the stamps (``fdi.diagnoser.clocks``).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable

from fdi.base.fault import Fault

log = logging.getLogger("fdi.agent")


class WallClock:
    """The wall clock of one robot process: ``time.time()`` plus its active ``clock_skew`` faults' offsets."""

    def __init__(self, faults: Iterable[Fault] = ()) -> None:
        self.faults = [f for f in faults if f.is_clock]
        self.offset = 0.0

    def __call__(self) -> float:
        return time.time() + self.offset

    def at(self, t: float) -> None:
        """Set the offset for simulation time ``t``: the sum of the ``clock_skew`` faults active then."""
        offset = sum(f.magnitude for f in self.faults if f.active(t))
        if offset != self.offset:
            log.warning("t = %.2f s: this robot's wall clock is now %+.3f s off the fleet's", t, offset)
        self.offset = offset

    def add(self, fault: Fault) -> None:
        """A ``clock_skew`` injected at run time (its ``start`` is when it acts)."""
        self.faults.append(fault)

    def clear(self) -> None:
        """No more skew (from the next :meth:`at`)."""
        self.faults.clear()
