"""Emulated network impairments on one directed link: delay, jitter and loss.

Kernel network emulation is not available here, so impairments are applied by the
*receiving* end of a link, seeded per link: every message draws whether it is
lost and how much extra delay it gets. Applying them at the receiver makes the
same draws usable by the lockstep clock (deterministic) and the realtime clock.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

#: The pseudo-robot name of the diagnoser end of a robot -> diagnoser link.
DIAGNOSER = "diagnoser"


@dataclass(frozen=True, slots=True)
class LinkSpec:
    """Impairment of the directed link ``src -> dst`` (dst may be ``diagnoser``).

    ``delay`` and ``jitter`` (std of a half-normal extra delay) in seconds, ``loss``
    the probability a message is dropped, active from ``start`` to ``end``.
    """

    src: str
    dst: str
    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    start: float = 0.0
    end: float = math.inf

    def active(self, t: float) -> bool:
        return self.start <= t < self.end


class Link(Protocol):
    """What a receiver needs of a link: each message's extra delay (s) in arrival order, None if lost."""

    def extra_delay(self, t: float) -> float | None: ...


class LinkModel:
    """Seeded impairment draws for one link, consumed in message order."""

    def __init__(self, spec: LinkSpec | None, seed: int, src: str, dst: str) -> None:
        self.spec = spec
        tag = zlib.crc32(f"{src}->{dst}".encode())
        self._rng = np.random.default_rng([seed, 7919, tag])

    def extra_delay(self, t: float) -> float | None:
        """Emulated extra delay (s) for a message sent at simulation time ``t``; None if lost."""
        spec = self.spec
        if spec is None or not spec.active(t):
            return 0.0
        lost = spec.loss > 0.0 and self._rng.random() < spec.loss
        jitter = abs(self._rng.normal(0.0, spec.jitter)) if spec.jitter > 0.0 else 0.0
        return None if lost else spec.delay + jitter


def delay_steps(delay: float, te: float) -> int:
    """Whole steps a delay holds a message back (lockstep and the simulator)."""
    return max(0, math.ceil(delay / te - 1e-9))
