"""The in-process reference simulator: the whole fleet, one process, lockstep.

Every robot is a :class:`~agents.robot.RobotCore`; messages travel through
in-memory links that apply the scenario's impairments in whole steps. A message
of step ``k`` is usable from step ``k + 1 + ceil(delay / Te)`` on; a robot uses the
newest usable message of each in-neighbour (sample and hold). The distributed
lockstep clock reproduces exactly this.
"""

from __future__ import annotations

from collections.abc import Callable

from agents.robot import NeighbourMsg, RobotCore, StepOutput
from fdi.scenario import Scenario
from fdi.trace import Trace
from protocol.links import LinkModel, delay_steps


class Inbox:
    """What one robot holds of one in-neighbour, fed in the sender's step order.

    Parameters
    ----------
    link : the impairment draws of this link (receiver side).
    te : step length, to turn delays into whole steps.
    """

    def __init__(self, link: LinkModel, te: float) -> None:
        self.link = link
        self.te = te
        self._pending: list[tuple[int, int, NeighbourMsg]] = []  # (usable_from, k, msg)
        self.latest: NeighbourMsg | None = None
        self.lost = 0

    def offer(self, msg: NeighbourMsg) -> None:
        """A message of the neighbour arrived (in step order)."""
        extra = self.link.extra_delay(msg.t)
        if extra is None:
            self.lost += 1
            return
        self._pending.append((msg.k + 1 + delay_steps(extra, self.te), msg.k, msg))

    def at(self, k: int) -> NeighbourMsg | None:
        """The newest message usable at step ``k`` (sample and hold)."""
        if not self._pending:
            return self.latest
        if self._pending[-1][0] <= k and len(self._pending) == 1:
            usable, mk, msg = self._pending.pop()
            if self.latest is None or mk > self.latest.k:
                self.latest = msg
            return self.latest
        keep = []
        for usable, mk, msg in self._pending:
            if usable <= k:
                if self.latest is None or mk > self.latest.k:
                    self.latest = msg
            else:
                keep.append((usable, mk, msg))
        self._pending = keep
        return self.latest


def inboxes_for(scenario: Scenario, robot: str, seed: int) -> dict[str, Inbox]:
    """One inbox per in-neighbour of ``robot``, with that link's impairment."""
    return {
        nb: Inbox(LinkModel(scenario.link(nb, robot), seed, nb, robot), scenario.te)
        for nb in scenario.in_neighbours(robot)
    }


def simulate(
    scenario: Scenario,
    seed: int | None = None,
    on_step: Callable[[int, dict[str, StepOutput]], None] | None = None,
) -> Trace:
    """Run the scenario to its end and return every message the robots produced."""
    seed = scenario.seed if seed is None else seed
    cores = {p.id: RobotCore(p, seed) for p in scenario.robot_params()}
    inboxes = {rid: inboxes_for(scenario, rid, seed) for rid in cores}
    trace = Trace.empty(cores)
    for k in range(scenario.steps):
        outputs: dict[str, StepOutput] = {}
        for rid, core in cores.items():
            inputs = {nb: m for nb, box in inboxes[rid].items() if (m := box.at(k)) is not None}
            out = core.step(k, inputs)
            if out is not None:
                outputs[rid] = out
        for out in outputs.values():
            trace.add(out.truth)
            trace.add(out.state)
            trace.add(out.residual)
        for rid, boxes in inboxes.items():
            for nb, box in boxes.items():
                if nb in outputs:
                    box.offer(cores[rid].consumes(outputs[nb]))
        if on_step is not None:
            on_step(k, outputs)
    return trace
