"""The timing of one robot step: how fresh its inputs were, how late it ran, and how long it waits for them."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class StepTiming:
    """How fresh a step's inputs were and how late it ran; copied into its Residual.

    See :class:`fdi.protocol.messages.Residual` for the meaning of each field. The
    shells measure it (``fdi.agents.inbox.step_timing`` on the step clock, the agent's
    realtime loop on the wall clock); the core never reads a clock.
    """

    age: int = 0
    stale: int = 0
    age_ms: float = 0.0
    lag_ms: float = 0.0


#: The timing of a step nobody measured (every field 0).
NO_TIMING = StepTiming()


#: Wall-clock seconds a realtime step waits for a neighbour that is still talking (see the module notes).
INPUT_WAIT = 0.5
#: A wait that wakes this much past its deadline was frozen; the neighbour gets as long again to speak.
FREEZE = 0.1


def input_wait(now: float, began: float, last_arrival: float) -> tuple[float | None, float]:
    """How much longer a realtime step may wait for a neighbour's step ``k - 1``.

    Parameters
    ----------
    now : the wall clock.
    began : when the step began waiting.
    last_arrival : when the neighbour's last message arrived.

    Returns
    -------
    (seconds, began)
        Seconds still to wait, or None to give up (the neighbour has stopped
        talking), and the begin time to use from now on.

    Notes
    -----
    The deadline is :data:`INPUT_WAIT` after ``began`` or ``last_arrival``,
    whichever is later. A wait that wakes more than :data:`FREEZE` past its
    deadline was a freeze of this process or of the machine, not a silence of the
    neighbour, whose backlog may still be on its way: it gets :data:`FREEZE`
    more to arrive (not a whole new wait, so freezes never add up to a stall).
    """
    deadline = max(began, last_arrival) + INPUT_WAIT
    if now < deadline:
        return deadline - now, began
    if now - deadline > FREEZE:
        return FREEZE, now + FREEZE - INPUT_WAIT
    return None, began
