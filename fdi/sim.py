"""The in-process reference simulator: the whole fleet, one process, lockstep.

Every robot is a :class:`~agents.robot.RobotCore`; messages travel through
in-memory links that apply the scenario's impairments in whole steps. A message
of step ``k`` is usable from step ``k + 1 + ceil(delay / Te)`` on; a robot uses the
newest usable message of each in-neighbour (sample and hold). The distributed
lockstep clock reproduces exactly this, and the realtime clock too whenever every
message arrives before the tick that may use it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from agents.inbox import Inbox, step_timing
from agents.robot import RobotCore, StepOutput
from fdi.scenario import Scenario
from fdi.trace import Trace
from protocol.links import DIAGNOSER, Link, LinkModel
from protocol.messages import Residual

#: Builds the link ``src -> dst`` of a run with the given seed.
LinkFactory = Callable[[Scenario, str, str, int], Link]


def scenario_link(scenario: Scenario, src: str, dst: str, seed: int) -> Link:
    """The scenario's own impairment of ``src -> dst`` (the default :data:`LinkFactory`)."""
    return LinkModel(scenario.link(src, dst), seed, src, dst)


def inboxes_for(scenario: Scenario, robot: str, seed: int, links: LinkFactory = scenario_link) -> dict[str, Inbox]:
    """One inbox per in-neighbour of ``robot``, with that link's impairment."""
    return {nb: Inbox(links(scenario, nb, robot, seed), scenario.te) for nb in scenario.in_neighbours(robot)}


def simulate(
    scenario: Scenario,
    seed: int | None = None,
    on_step: Callable[[int, dict[str, StepOutput]], None] | None = None,
    links: LinkFactory = scenario_link,
) -> Trace:
    """Run the scenario to its end and return every message the robots produced.

    ``links`` replaces the scenario's link model, e.g. to replay the staleness a
    realtime run measured (``benchmarks/input_age.py``).
    """
    seed = scenario.seed if seed is None else seed
    cores = {p.id: RobotCore(p, seed) for p in scenario.robot_params()}
    inboxes = {rid: inboxes_for(scenario, rid, seed, links) for rid in cores}
    trace = Trace.empty(cores)
    te = scenario.te
    for k in range(scenario.steps):
        outputs: dict[str, StepOutput] = {}
        for rid, core in cores.items():
            held = [h for box in inboxes[rid].values() if (h := box.at(k)) is not None]
            out = core.step(k, {h.msg.robot: h.msg for h in held}, step_timing(k, held, te))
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


def diagnoser_feed(scenario: Scenario, residuals: Iterable[Residual], seed: int | None = None) -> list[Residual]:
    """The residuals as the diagnoser receives them over its robot -> diagnoser links.

    Loss is drawn per message in each robot's step order, exactly as the
    diagnoser process draws it on arrival. Delay and jitter only change when a
    message arrives, which a watermark-ordered diagnosis does not see.
    """
    seed = scenario.seed if seed is None else seed
    links = {r: LinkModel(scenario.link(r, DIAGNOSER), seed, r, DIAGNOSER) for r in scenario.ids}
    return [m for m in residuals if links[m.robot].extra_delay(m.t) is not None]
