"""What deploy itself says on the bus: the start, the reports of robots that died, faults owed to restarted robots.

In secure mode these are the keys the router lets only deploy publish
(``fdi.protocol.security``).
"""

from __future__ import annotations

import time

import zenoh

from fdi.base.fault import Fault
from fdi.protocol import keys
from fdi.protocol.codec import encode
from fdi.protocol.messages import Clock, Command, Report, Start, robot_report

__all__ = ["report_for_dead", "send_fault", "send_start"]


def send_start(session: zenoh.Session, fleet: str, t0: float, clock: Clock) -> None:
    """The fleet's start: every process steps on ``t0`` (wall clock) as the origin of step 0."""
    session.put(keys.start(fleet), encode(Start(t0, clock), 0, time.time()))


def report_for_dead(session: zenoh.Session, fleet: str, robot: str, t: float, code: int) -> None:
    """Speak for a robot that died at scenario time ``t`` with exit ``code``: nothing more will come from it.

    Two reports, as the robot would have sent them: the ground truth (a ``crash`` fault
    at ``t``, to within the 0.2 s deploy's loop polls) and its end-of-run report, empty
    and ``crashed``, so the diagnoser can end the run.
    """
    truth = Report(robot, {"injected": Fault(robot, "crash", start=t).as_dict()})
    block = zenoh.CongestionControl.BLOCK  # never dropped on a busy link: the run's end waits for them
    session.put(keys.report(fleet, robot), encode(truth, 0, time.time()), congestion_control=block)
    final = robot_report(robot, sent={}, residuals=0, edges={}, timing={}, rejected={}, crashed=True,
                         killed=code, by="deploy")  # fmt: skip
    session.put(keys.report(fleet, robot), encode(final, 0, time.time()), congestion_control=block)


def send_fault(session: zenoh.Session, fleet: str, robot: str, fault: dict[str, object]) -> None:
    """Inject ``fault`` into ``robot`` (a restarted robot is sent the faults injected into it before)."""
    session.put(keys.command(fleet, robot), encode(Command(robot, "inject", fault), 0, time.time()))
