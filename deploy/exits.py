"""What a service's exit means for the run: the one place that reads an exit code (as ros2 launch's OnProcessExit).

Pure: :func:`on_exit` takes the service's kind, its exit code and its restart policy
and says what happens next; ``fdi.deploy.services`` acts on it.

=====================  ==========================================================
outcome                when
=====================  ==========================================================
``finished``           a robot (or a robot host) exited 0: it ran to the end of the scenario
``crashed``            a robot exited with :data:`~fdi.errors.EXIT_CRASHED`: its
                       scenario ``crash`` fault fired (never restarted)
``restart``            any other exit, under ``restart = "on-failure"``, while the
                       service has restarts left
``robot_lost``         a robot died for good (or a host, with all its robots):
                       the diagnoser declares each silent, then lost; deploy
                       reports for them and the run goes on
``viewer_lost``        a viewer (the Foxglove or the ROS 2 bridge) died: the run goes on without it
``recorder_lost``      the recorder died: the run goes on, unrecorded from then
``failed_over``        a diagnoser or a router died while another of its kind runs:
                       the run goes on, on the other (``fdi.diagnoser.standby``, ``fdi.deploy.router``)
``fatal``              the (last) router or diagnoser died: the run cannot go on
=====================  ==========================================================
"""

from __future__ import annotations

from typing import Final, Literal, get_args

from fdi.errors import EXIT_CRASHED

__all__ = ["OUTCOMES", "Outcome", "on_exit"]

Outcome = Literal[
    "finished", "crashed", "restart", "robot_lost", "viewer_lost", "recorder_lost", "failed_over", "fatal"
]
OUTCOMES: Final = get_args(Outcome)


def on_exit(kind: str, code: int, restart: str, restarts: int, max_restarts: int, standby: bool = False) -> Outcome:
    """What the exit of a service of ``kind`` with ``code`` means, after ``restarts`` of its ``max_restarts``;
    ``standby``: another service of its kind (a diagnoser, a router) still runs."""
    robots = kind in ("robot", "host")
    if robots and code == 0:
        return "finished"
    if kind == "robot" and code == EXIT_CRASHED:
        return "crashed"
    if restart == "on-failure" and restarts < max_restarts:
        return "restart"
    if robots:
        return "robot_lost"
    if kind in ("foxglove", "ros2"):
        return "viewer_lost"
    if kind == "recorder":
        return "recorder_lost"
    if kind in ("diagnoser", "router") and standby:
        return "failed_over"
    return "fatal"
