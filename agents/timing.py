"""The timing of one robot step: how fresh its inputs were and how late it ran."""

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
