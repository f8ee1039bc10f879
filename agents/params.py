"""Fixed parameters of a robot: EKF tuning and the robot's whole description.

Plain value objects with no numerical dependencies, so the scenario loader (and
the diagnoser and recorder processes that read scenarios) never import filterpy.
"""

from __future__ import annotations

from dataclasses import dataclass

from agents.controller import Gains
from agents.faults import Fault
from agents.trajectory import Sinusoid
from protocol.messages import Vec2, Vec4

COUPLINGS = ("sensed", "communicated")


@dataclass(frozen=True, slots=True)
class EkfTuning:
    """Noise covariances of the filter: ``Q = q I4``, ``R = r I2``, ``P0 = p0 I4``."""

    q: float = 1e-4
    r: float = 0.02**2
    p0: float = 0.1


#: The paper's tuning (``Q = I4``, ``R = I2``), selectable as ``ekf.preset = "paper"``.
PAPER_TUNING = EkfTuning(q=1.0, r=1.0, p0=0.1)


@dataclass(frozen=True, slots=True)
class RobotParams:
    """Everything fixed about one robot for a run.

    ``neighbours`` are the ids of its in-neighbours (row ``i`` of the adjacency
    matrix), ``neighbour_offsets`` their formation offsets in the same order.
    """

    id: str
    index: int
    x0: Vec4
    offset: Vec2
    te: float
    path: Sinusoid
    gains: Gains
    tuning: EkfTuning
    process_std: float
    measurement_std: float
    relative_std: float
    coupling: str
    neighbours: tuple[str, ...]
    neighbour_offsets: tuple[Vec2, ...]
    faults: tuple[Fault, ...] = ()
