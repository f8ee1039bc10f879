"""What a restarted robot (or robot host) takes back from the recorder: its newest step and its counts.

A robot process or a host that ``restart = "on-failure"`` brought back asks the
recorder's queryable (``fdi/<fleet>/history/<robot>``) for each robot it runs; it
resumes each from its last published state and goes on counting from the earlier
process's totals, so a run's counts add up across restarts.
"""

from __future__ import annotations

import zenoh

from fdi.base.scenario import Scenario
from fdi.errors import ProtocolError
from fdi.protocol import history, keys
from fdi.protocol.codec import RejectCounter, decode
from fdi.protocol.meaning import RunBounds, foreign_robots
from fdi.protocol.messages import HostSteps, Report, Step, Steps, batches
from fdi.protocol.receive import receive

__all__ = ["recorded_so_far"]


def recorded_so_far(
    session: zenoh.Session, fleet: str, robot: str, scenario: Scenario, rejects: RejectCounter
) -> tuple[Step | None, int, int]:
    """What the recorder holds of ``robot`` (a restart): its newest recorded step, and its batches and steps counted.

    The answers are checked like any message (on the keys they first travelled on);
    the counts are the earlier process's, so a run's totals add up across restarts.
    """
    bounds = RunBounds(scenario.te, scenario.steps)  # recorded earlier: no freshness
    last: Step | None = None
    n_batches = steps = 0
    for payload in history.ask(session, fleet, robot):
        try:
            msg = decode(payload).msg
        except ProtocolError as e:
            rejects.reject(keys.history(fleet, robot), e)
            continue
        if isinstance(msg, Steps | HostSteps):
            host = msg.host if isinstance(msg, HostSteps) else robot
            if isinstance(msg, HostSteps) and (why := foreign_robots(msg, scenario.hosts())) is not None:
                rejects.reject(keys.history(fleet, robot), ProtocolError(why))
                continue
            env = receive(keys.steps(fleet, host), payload, rejects, bounds)
            mine = [b for b in batches(env.msg) if b.robot == robot] if env is not None else []
            if mine:
                last = mine[-1].steps[-1]
        elif isinstance(msg, Report):
            env = receive(keys.report(fleet, "recorder"), payload, rejects)
            counted = env.msg.data if env is not None and isinstance(env.msg, Report) else {}
            got_batches, got_steps = counted.get("steps"), counted.get("residuals")
            if counted.get("robot") == robot and _count(got_batches) and _count(got_steps):
                assert isinstance(got_batches, int) and isinstance(got_steps, int)
                n_batches, steps = got_batches, got_steps
    return last, n_batches, steps


def _count(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0
