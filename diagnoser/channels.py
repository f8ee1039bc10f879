"""The residual channels the diagnoser watches on every robot, and their families."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from typing import Final

import numpy as np
from numpy.typing import NDArray

from fdi.protocol.messages import Residual

REFERENCE: Final = ("ref_x", "ref_y", "ref_theta", "ref_v")
INNOVATION: Final = ("innov_x", "innov_y")
NIS: Final = "nis"
CHANNELS: Final = (*REFERENCE, *INNOVATION, NIS)
#: Each innovation component summed over the last ``isum_window`` samples (the ``isum`` detector).
ISUM: Final = ("isum_x", "isum_y")
#: The ``glr`` detector's test on the whitened innovations (``fdi.diagnoser.glr``): one channel per robot.
GLR: Final = "glr"
#: Every channel calibration gives a band to.
CALIBRATED: Final = (*CHANNELS, *ISUM)


def values(msg: Residual) -> dict[str, float]:
    """Channel name -> value of one residual message."""
    return {
        "ref_x": msg.ref[0],
        "ref_y": msg.ref[1],
        "ref_theta": msg.ref[2],
        "ref_v": msg.ref[3],
        "innov_x": msg.innov[0],
        "innov_y": msg.innov[1],
        "nis": msg.nis,
    }


class WindowSum:
    """The sum of the last ``window`` values pushed, kept incrementally.

    A non-finite value (no measurement) counts as 0. The batch simulator keeps its
    sums the same way, operation for operation, so both give the same floats.
    """

    def __init__(self, window: int) -> None:
        self.window = window
        self._values: deque[float] = deque()
        self.total = 0.0

    @property
    def full(self) -> bool:
        return len(self._values) == self.window

    def push(self, value: float) -> float:
        v = value if math.isfinite(value) else 0.0
        self._values.append(v)
        self.total = self.total + v
        if len(self._values) > self.window:
            self.total = self.total - self._values.popleft()
        return self.total


class WindowSums:
    """:class:`WindowSum` over arrays, one sum per element, with the same operations in the same order."""

    def __init__(self, shape: tuple[int, ...], window: int) -> None:
        self.window = window
        self._values = np.zeros((window, *shape))
        self._count = 0
        self.total = np.zeros(shape)

    @property
    def full(self) -> bool:
        return self._count >= self.window

    def push(self, value: NDArray[np.float64]) -> NDArray[np.float64]:
        v = np.where(np.isfinite(value), value, 0.0)
        slot = self._count % self.window
        self.total = self.total + v
        if self._count >= self.window:
            self.total = self.total - self._values[slot]
        self._values[slot] = v
        self._count += 1
        return self.total


def window_sums(values: Iterable[float], window: int) -> list[float]:
    """The trailing ``window`` sum after every value (NaN until the window is full)."""
    acc = WindowSum(window)
    out = []
    for v in values:
        total = acc.push(v)
        out.append(total if acc.full else math.nan)
    return out


def family(channel: str) -> str:
    """``reference`` or ``innovation``."""
    return "reference" if channel in REFERENCE else "innovation"


class Alarming:
    """The channels in alarm on each robot, and which robots have any: asked once per residual, so O(1)."""

    def __init__(self, robots: Iterable[str]) -> None:
        self._of: dict[str, set[str]] = {r: set() for r in robots}
        self._robots: set[str] = set()

    def __bool__(self) -> bool:
        """Whether any channel of any robot is in alarm."""
        return bool(self._robots)

    @property
    def robots(self) -> set[str]:
        """The robots with a channel in alarm (do not change it)."""
        return self._robots

    def has(self, robot: str, channel: str) -> bool:
        return channel in self._of[robot]

    def add(self, robot: str, channel: str) -> None:
        self._of[robot].add(channel)
        self._robots.add(robot)

    def discard(self, robot: str, channel: str) -> None:
        on = self._of[robot]
        on.discard(channel)
        if not on:
            self._robots.discard(robot)

    def end_family(self, robot: str, name: str) -> None:
        """No channel of family ``name`` of ``robot`` is in alarm any more (it is not judged meanwhile)."""
        for c in [c for c in self._of[robot] if family(c) == name]:
            self.discard(robot, c)
