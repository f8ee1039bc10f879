"""The supervisor's pure parts: what an exit means, the exit codes of errors, deploy's reports for the dead."""

from __future__ import annotations

import pytest

from fdi.deploy.exits import OUTCOMES, on_exit
from fdi.errors import (
    EXIT_CRASHED,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    ControlError,
    DeployError,
    FdiError,
    Interrupted,
    ScenarioError,
    ThresholdsError,
    UserError,
)
from fdi.protocol.meaning import RunBounds, problem
from fdi.protocol.messages import Report, robot_report


@pytest.mark.parametrize(
    ("kind", "code", "restart", "restarts", "expected"),
    [
        ("robot", 0, "on-failure", 0, "finished"),  # ran to its end: never restarted
        ("robot", EXIT_CRASHED, "on-failure", 0, "crashed"),  # its scenario crash fault: never restarted
        ("robot", -9, "on-failure", 0, "restart"),
        ("robot", -9, "on-failure", 3, "robot_lost"),  # no restarts left
        ("robot", -9, "no", 0, "robot_lost"),
        ("foxglove", 1, "no", 0, "viewer_lost"),
        ("recorder", -9, "no", 0, "recorder_lost"),
        ("recorder", -9, "on-failure", 1, "restart"),
        ("diagnoser", -9, "no", 0, "fatal"),
        ("router", 0, "no", 0, "fatal"),  # a router has no reason to end before the run
        ("router", -9, "on-failure", 2, "restart"),
    ],
)
def test_what_an_exit_means(kind: str, code: int, restart: str, restarts: int, expected: str) -> None:
    assert on_exit(kind, code, restart, restarts, max_restarts=3) == expected
    assert expected in OUTCOMES


def test_each_error_carries_its_exit_code() -> None:
    assert DeployError.exit_code == EXIT_FAILED and Interrupted.exit_code == EXIT_INTERRUPTED
    for cls in (ScenarioError, ThresholdsError, UserError, ControlError):
        assert cls.exit_code == EXIT_USAGE and issubclass(cls, FdiError)
    e = ScenarioError("faults.robot: unknown robot 'x'").prefixed("--fault-on")
    assert isinstance(e, ScenarioError) and str(e) == "--fault-on: faults.robot: unknown robot 'x'"


def test_the_report_deploy_sends_for_a_dead_robot_passes_the_checks_by_meaning() -> None:
    bounds = RunBounds(0.01, 3000)
    final = robot_report("s1", sent={}, residuals=0, edges={}, timing={}, rejected={}, crashed=True, killed=-9)
    assert problem(final, bounds, 0.0, ("m", "s1")) is None
    assert final.data["crashed"] is True and final.data["killed"] == -9
    # Without its counts a robot's report is refused: the builder is what keeps them.
    assert problem(Report("s1", {"crashed": True}), bounds, 0.0, ("m", "s1")) is not None
