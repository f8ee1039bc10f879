"""Consensus reference of a follower: the average of what its in-neighbours do.

Notes
-----
The paper's protocol ``u_i = -P(X_i) sum_j a_ij (X_i - X_j)`` made concrete: the
follower tracks the mean over its in-neighbours ``j`` of

- position ``p_j - o_j + o_i`` (``o`` the formation offsets),
- velocity ``v_j (cos theta_j, sin theta_j)``,
- acceleration ``(a_j cos theta_j - v_j omega_j sin theta_j,
  a_j sin theta_j + v_j omega_j cos theta_j)``,

where ``(x_j, u_j)`` is either the neighbour's sensed true state and applied input
(``sensed`` coupling) or its published estimate and commanded input
(``communicated`` coupling).

Under ``[graph] consensus = "wmsr"`` (``fdi.base.graph``) the mean is W-MSR's instead
(:func:`wmsr`): per coordinate, up to ``f`` of the values above the follower's own (its
estimate, and its input for the acceleration) and ``f`` below it are dropped, the largest
and the smallest, and the rest averaged. A faulty in-neighbour's value, the odd one out,
never steers the follower while no more than ``f`` are faulty.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fdi.base.graph import Consensus
from fdi.base.path import Array, Reference

#: The paper's rule: the mean of the in-neighbours' values.
MEAN = Consensus()


@dataclass(frozen=True, slots=True)
class NeighbourView:
    """What a follower knows of one in-neighbour: state, input and formation offset."""

    x: Array
    u: Array
    offset: Array


def motion(x: Array, u: Array) -> Array:
    """Position, velocity and acceleration ``(..., 6)`` of states ``x`` ``(..., 4)`` under inputs ``u`` ``(..., 2)``."""
    th, v, omega, a = x[..., 2], x[..., 3], u[..., 0], u[..., 1]
    c, s = np.cos(th), np.sin(th)
    return np.stack([x[..., 0], x[..., 1], v * c, v * s, a * c - v * omega * s, a * s + v * omega * c], axis=-1)


def wmsr(values: Array, own: Array, f: int) -> Array:
    """W-MSR's value of every coordinate: ``values`` ``(..., M, C)`` of ``M`` in-neighbours (NaN: not heard), the
    follower's ``own`` ``(..., C)``. Up to ``f`` values above ``own`` (the largest) and ``f`` below (the smallest)
    are dropped and the rest averaged; ``own`` where none is left."""
    ordered = np.sort(values, axis=-2)  # NaN last
    heard = np.isfinite(values).sum(axis=-2)
    above = (values > own[..., None, :]).sum(axis=-2)
    below = (values < own[..., None, :]).sum(axis=-2)
    lo, hi = np.minimum(f, below), heard - np.minimum(f, above)
    rank = np.arange(values.shape[-2])[:, None]
    keep = (rank >= lo[..., None, :]) & (rank < hi[..., None, :])
    kept = keep.sum(axis=-2)
    total = np.where(keep, ordered, 0.0).sum(axis=-2)
    out: Array = np.where(kept > 0, total / np.maximum(kept, 1), own)
    return out


def consensus_reference(
    neighbours: Sequence[NeighbourView], own_offset: Array, rule: Consensus = MEAN, own: Array | None = None
) -> Reference:
    """The follower's reference from its in-neighbours (at least one); under W-MSR ``own`` is the follower's
    :func:`motion` (from its estimate and its last input)."""
    if not neighbours:
        raise ValueError("a follower needs at least one in-neighbour")
    if rule.rule == "wmsr":
        assert own is not None, "W-MSR compares with the follower's own motion"
        values = np.stack([motion(nb.x, nb.u) for nb in neighbours])
        values[:, :2] += own_offset - np.stack([nb.offset for nb in neighbours])
        m = wmsr(values, own, rule.f)
        return Reference(p=m[:2], pdot=m[2:4], pddot=m[4:])
    p = np.zeros(2)
    pdot = np.zeros(2)
    pddot = np.zeros(2)
    for nb in neighbours:
        _, _, theta, v = nb.x
        omega, a = nb.u
        c, s = math.cos(theta), math.sin(theta)
        p += nb.x[:2] - nb.offset + own_offset
        pdot += (v * c, v * s)
        pddot += (a * c - v * omega * s, a * s + v * omega * c)
    n = float(len(neighbours))
    return Reference(p=p / n, pdot=pdot / n, pddot=pddot / n)
