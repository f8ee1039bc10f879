"""The in-process reference simulator: the whole fleet, one process, lockstep.

Every robot is a :class:`~fdi.agents.robot.RobotCore`; messages travel through
in-memory links that apply the scenario's impairments in whole steps. A message
of step ``k`` is usable from step ``k + 1 + ceil(delay / Te)`` on; a robot uses the
newest usable message of each in-neighbour (sample and hold). The distributed
lockstep clock reproduces exactly this, and the realtime clock too whenever every
message arrives before the tick that may use it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from fdi.agents.commands import fleet_offsets
from fdi.agents.faults import LinkFaults
from fdi.agents.hostcore import EdgeInputs, HostCore
from fdi.agents.inbox import Inbox, step_timing
from fdi.agents.params import robot_params
from fdi.agents.robot import RobotCore, StepOutput
from fdi.base.scenario import Scenario
from fdi.base.trace import Trace
from fdi.errors import ScenarioError
from fdi.protocol.links import Link, LinkModel
from fdi.protocol.messages import Command

#: Builds the link ``src -> dst`` of a run with the given seed.
LinkFactory = Callable[[Scenario, str, str, int], Link]


def scenario_link(scenario: Scenario, src: str, dst: str, seed: int) -> Link:
    """The scenario's own impairment of ``src -> dst`` (the default :data:`LinkFactory`)."""
    return LinkModel(scenario.link(src, dst), seed, src, dst)


def edge_inbox(scenario: Scenario, src: str, dst: str, seed: int, links: LinkFactory = scenario_link) -> Inbox:
    """The inbox of ``src -> dst`` at ``dst``, with that link's impairment and faults."""
    return Inbox(links(scenario, src, dst, seed), scenario.te, LinkFaults.of(scenario.faults, src, dst))


def inboxes_for(scenario: Scenario, robot: str, seed: int, links: LinkFactory = scenario_link) -> dict[str, Inbox]:
    """One inbox per in-neighbour of ``robot`` (:func:`edge_inbox`)."""
    return {nb: edge_inbox(scenario, nb, robot, seed, links) for nb in scenario.in_neighbours(robot)}


def simulate(
    scenario: Scenario,
    seed: int | None = None,
    on_step: Callable[[int, dict[str, StepOutput]], Iterable[Command] | None] | None = None,
    links: LinkFactory = scenario_link,
    robots_per_host: int | None = None,
) -> Trace:
    """Run the scenario to its end and return every message the robots produced.

    ``links`` replaces the scenario's link model, e.g. to replay the staleness a
    realtime run measured (``benchmarks/input_age.py``). With ``robots_per_host``
    the robots are stepped as robot hosts step them (``fdi.agents.hostcore``, that
    many per host) instead of one scalar core each: the same run, to rounding.
    ``on_step`` sees every step's outputs; the recovery commands it returns
    (``accommodate``, ``restore``, ``route``: an online diagnoser's) act from the next step,
    on hosts as on scalar cores.
    """
    if skewed := [f.robot for f in scenario.faults if f.is_clock]:
        raise ScenarioError(
            f"faults: clock_skew on {skewed[0]} offsets a robot process's wall clock, and the simulator steps on "
            "none: run it with fdi up (the realtime clock)"
        )
    seed = scenario.seed if seed is None else seed
    params = robot_params(scenario)
    cores = {p.id: RobotCore(p, seed, keep=scenario.recovery) for p in params}
    per = robots_per_host or 0
    hosts = [HostCore(params[i : i + per], seed, scenario.recovery) for i in range(0, len(params), per)] if per else []
    host_of = {rid: (host, i) for host in hosts for i, rid in enumerate(host.ids)}
    inboxes = {rid: inboxes_for(scenario, rid, seed, links) for rid in cores}
    trace = Trace.empty(cores)
    te = scenario.te
    offsets = fleet_offsets(scenario)
    for k in range(scenario.steps):
        outputs: dict[str, StepOutput] = {}
        if hosts:
            for host in hosts:
                holds = [inboxes[host.ids[e.dst]][e.src].at(k) for e in host.edges]
                step = host.step(k, EdgeInputs.of([h.msg if h is not None else None for h in holds]))
                for i, rid in enumerate(host.ids):
                    if step.stepped[i]:
                        mine = [h for e, h in zip(host.edges, holds, strict=True) if e.dst == i and h is not None]
                        outputs[rid] = step.output(i, rid, step_timing(k, mine, te))
        else:
            for rid, core in cores.items():
                held = [h for nb in core.inputs if (h := inboxes[rid][nb].at(k)) is not None]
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
        for cmd in (on_step(k, outputs) or ()) if on_step is not None else ():
            boxes = inboxes[cmd.robot]
            if hosts:
                host, i = host_of[cmd.robot]
                host.recover(i, cmd, k * te, offsets)
                inputs = host.inputs[i]
            else:
                cores[cmd.robot].recover(cmd, k * te, offsets)
                inputs = cores[cmd.robot].inputs
            for nb in inputs:  # a route to a robot it did not follow: that link from now on
                if nb not in boxes:
                    boxes[nb] = edge_inbox(scenario, nb, cmd.robot, seed, links)
    return trace
