"""What a robot does with the commands sent to it: a fault to inject, and a route to follow.

An ``inject`` command's fault is checked as a scenario's ``[[faults]]`` table is
(:func:`commanded_fault`), and refused, counted on the robot's command key, if it is not one.

**Re-routing**: a follower told to follow other robots than its in-neighbours, or the path.

When the diagnoser declares a robot ``lost`` (silent for ``lost_after`` s, not in an overload),
its recovery (``fdi.diagnoser.recovery``) re-routes each of the robot's followers to the lost
robot's nearest healthy in-neighbours, or to the path if it had none: a ``route`` command whose
``fault`` holds ``{"inputs": [robot, ...]}``. The follower then builds its consensus reference
from those robots' poses (their formation offsets from the scenario) and drops the lost one.
A route back to its own in-neighbours undoes it when the lost robot is heard again.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence

from fdi.base.fault import LINK_KINDS, Fault
from fdi.base.loader import parse_fault
from fdi.base.scenario import Scenario
from fdi.errors import ScenarioError
from fdi.protocol.messages import Command

__all__ = ["commanded_fault", "fleet_offsets", "route_of"]

log = logging.getLogger("fdi.agent")


def commanded_fault(
    cmd: Command, robot: str, k: int, scenario: Scenario, refuse: Callable[[str], None] | None = None
) -> Fault | None:
    """The fault an ``inject`` command asks ``robot`` for at step ``k`` (from now unless it says); None if invalid.

    An invalid one is dropped and told to ``refuse`` (a receiver's :meth:`RejectCounter.refuse` for its command key:
    counted with the payloads it rejected), or logged: a command is input like any other.
    """
    refuse = refuse if refuse is not None else lambda why: log.error("refused fault command: %s", why)
    fault = dict(cmd.fault)
    fault.setdefault("to" if fault.get("kind") in LINK_KINDS else "robot", robot)
    fault.setdefault("start", k * scenario.te)
    try:
        f = parse_fault(fault, scenario.ids, f"command to {robot}", scenario.edges)
    except ScenarioError as e:
        refuse(f"fault: {e}")
        return None
    if f.robot != robot:  # a link fault acts at its receiver: the command goes to ``to``
        refuse(f"fault: a fault on {f.edge} sent to {robot}")
        return None
    log.info("injecting %s at t = %.2f s", f, k * scenario.te)
    return f


def fleet_offsets(scenario: Scenario) -> dict[str, tuple[float, float]]:
    """Every robot's formation offset, by id: what a re-routed follower needs of the robots it is told to follow."""
    return {r.id: (float(r.offset[0]), float(r.offset[1])) for r in scenario.robots}


def route_of(cmd: Command, robot: str, offsets: Mapping[str, Sequence[float]]) -> tuple[str, ...]:
    """The robots a ``route`` command to ``robot`` says to follow (``offsets``: the fleet's); ValueError naming the
    bad value if it is not a list of distinct other robots of the fleet."""
    inputs = cmd.fault.get("inputs")
    if not isinstance(inputs, list) or not all(isinstance(r, str) for r in inputs):
        raise ValueError(f"route: expected inputs = a list of robot ids, got {inputs!r}")
    unknown = [r for r in inputs if r not in offsets]
    if unknown:
        raise ValueError(f"route: {unknown[0]!r} is not a robot of the fleet")
    if robot in inputs or len(set(inputs)) != len(inputs):
        raise ValueError(f"route: {robot} cannot follow {inputs} (itself, or one robot twice)")
    return tuple(inputs)
