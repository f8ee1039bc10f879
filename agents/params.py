"""Fixed parameters of one robot, read off the scenario: everything its core needs for a run.

A plain value object with no numerical dependencies, so building it never imports filterpy.
"""

from __future__ import annotations

from dataclasses import dataclass

from fdi.base.fault import Fault
from fdi.base.graph import Consensus
from fdi.base.path import Sinusoid
from fdi.base.plants import Limits
from fdi.base.scenario import EkfTuning, Gains, Scenario
from fdi.protocol.messages import Vec2, Vec4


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
    limits: Limits = Limits()
    consensus: Consensus = Consensus()


def robot_params(scenario: Scenario) -> tuple[RobotParams, ...]:
    """The fixed description of every robot, in fleet order."""
    offsets = {r.id: r.offset for r in scenario.robots}
    out = []
    for i, r in enumerate(scenario.robots):
        nbs = scenario.in_neighbours(r.id)
        out.append(
            RobotParams(
                id=r.id,
                index=i,
                x0=r.initial,
                offset=r.offset,
                te=scenario.te,
                path=scenario.path,
                gains=scenario.gains,
                tuning=scenario.tuning,
                process_std=scenario.noise.process,
                measurement_std=scenario.noise.measurement,
                relative_std=scenario.noise.relative,
                coupling=scenario.coupling,
                neighbours=nbs,
                neighbour_offsets=tuple(offsets[n] for n in nbs),
                faults=tuple(f for f in scenario.faults if f.robot == r.id),
                limits=scenario.limits,
                consensus=scenario.consensus,
            )
        )
    return tuple(out)
