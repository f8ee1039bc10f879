"""A run's messages gathered per robot, as arrays ready for metrics and plots.

Both the in-process simulator and an MCAP recording produce a :class:`Trace`,
so analysis code never cares where the messages came from.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fdi.protocol.messages import Residual, State, Truth

Array = NDArray[np.float64]


@dataclass(slots=True)
class RobotTrace:
    """The time series of one robot (sorted by step)."""

    truth: list[Truth] = field(default_factory=list)
    state: list[State] = field(default_factory=list)
    residual: list[Residual] = field(default_factory=list)

    def t(self) -> Array:
        return np.array([m.t for m in self.truth])

    def x(self) -> Array:
        return np.array([m.x for m in self.truth]).reshape(-1, 4)

    def u(self) -> Array:
        return np.array([m.u for m in self.state]).reshape(-1, 2)

    def u_t(self) -> Array:
        return np.array([m.t for m in self.state])

    def x_hat(self) -> Array:
        return np.array([m.x_hat for m in self.state]).reshape(-1, 4)

    def r_t(self) -> Array:
        return np.array([m.t for m in self.residual])

    def ref(self) -> Array:
        return np.array([m.ref for m in self.residual]).reshape(-1, 4)

    def innov(self) -> Array:
        return np.array([m.innov for m in self.residual]).reshape(-1, 2)

    def nis(self) -> Array:
        return np.array([m.nis for m in self.residual])


@dataclass(slots=True)
class Trace:
    """All robots of one run, keyed by id in fleet order."""

    robots: dict[str, RobotTrace]

    @classmethod
    def empty(cls, ids: Iterable[str]) -> Trace:
        return cls({rid: RobotTrace() for rid in ids})

    def add(self, msg: Truth | State | Residual) -> None:
        rt = self.robots.setdefault(msg.robot, RobotTrace())
        if isinstance(msg, Truth):
            rt.truth.append(msg)
        elif isinstance(msg, State):
            rt.state.append(msg)
        else:
            rt.residual.append(msg)

    def sort(self) -> None:
        for rt in self.robots.values():
            rt.truth.sort(key=lambda m: m.k)
            rt.state.sort(key=lambda m: m.k)
            rt.residual.sort(key=lambda m: m.k)

    def residuals_in_order(self) -> list[Residual]:
        """Every residual message, ordered by step then fleet order (what a diagnoser sees)."""
        order = {rid: i for i, rid in enumerate(self.robots)}
        out = [m for rt in self.robots.values() for m in rt.residual]
        out.sort(key=lambda m: (m.k, order[m.robot]))
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        return {
            rid: {"truth": len(rt.truth), "state": len(rt.state), "residual": len(rt.residual)}
            for rid, rt in self.robots.items()
        }
