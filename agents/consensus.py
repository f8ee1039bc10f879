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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fdi.base.path import Array, Reference


@dataclass(frozen=True, slots=True)
class NeighbourView:
    """What a follower knows of one in-neighbour: state, input and formation offset."""

    x: Array
    u: Array
    offset: Array


def consensus_reference(neighbours: Sequence[NeighbourView], own_offset: Array) -> Reference:
    """The follower's reference from its in-neighbours (at least one)."""
    if not neighbours:
        raise ValueError("a follower needs at least one in-neighbour")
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
