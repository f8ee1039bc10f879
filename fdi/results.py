"""What ``fdi.api`` returns: frozen values with numpy arrays, each ``to_dict()`` the JSON its command prints.

- :class:`Run`: one simulated (or recorded) run, with :class:`RobotRun` arrays per robot
  and the calibrated bands;
- :class:`Diagnosis`: the events, the isolation, the detection delays and false alarms;
- :class:`Result`: an experiment's result (``fdi mc``, ``compare``, ``sweep``, ...).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.base.trace import Trace
from fdi.diagnoser.thresholds import Thresholds

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["Diagnosis", "Result", "RobotRun", "Run"]

Array = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RobotRun:
    """One robot's time series, one row per step.

    Attributes
    ----------
    t : (n,) simulation time (s).
    truth : (n, 4) the plant's state ``x, y, theta, v`` (the simulated truth).
    estimate : (n, 4) the EKF's posterior of the same.
    inputs : (n, 2) the commanded ``omega, a``.
    reference : (n, 4) the reference residual ``x_hat - x_ref`` (it propagates downstream).
    innovation : (n, 2) the innovation ``z - C x_prior`` (local to the robot's sensor).
    nis : (n,) the normalised innovation squared (NaN on steps without a measurement).
    """

    robot: str
    t: Array
    truth: Array
    estimate: Array
    inputs: Array
    reference: Array
    innovation: Array
    nis: Array


@dataclass(frozen=True, slots=True)
class Run:
    """One run of a scenario: its trace, the thresholds it is judged against, and its ground truth.

    ``faults`` are the faults that acted (a recording's include those injected at run
    time); ``wall_s`` is how long the simulation took (0 for a recording).
    """

    scenario: Scenario
    thresholds: Thresholds
    trace: Trace
    faults: tuple[Fault, ...]
    wall_s: float = 0.0

    @property
    def robots(self) -> tuple[str, ...]:
        return self.scenario.ids

    def robot(self, robot: str) -> RobotRun:
        """The arrays of ``robot`` (a :class:`KeyError` names the fleet if it is not one of it)."""
        if robot not in self.trace.robots:
            raise KeyError(f"{robot!r} is not a robot of this run; the fleet is {', '.join(self.robots)}")
        rt = self.trace.robots[robot]
        return RobotRun(robot, rt.t(), rt.x(), rt.x_hat(), rt.u(), rt.ref(), rt.innov(), rt.nis())

    def band(self, robot: str, channel: str) -> tuple[float, float]:
        """The calibrated band ``(low, high)`` of one residual channel (``ref_x`` ... ``innov_y``)."""
        b = self.thresholds.band(robot, channel)
        sigma = self.scenario.diagnoser.sigma
        return (b.mean - sigma * b.std, b.mean + sigma * b.std)

    def plot(self, ax: Axes, robot: str | None = None, channel: str = "ref_x") -> Axes:
        """Draw one residual channel of every robot (or of ``robot``) against time on ``ax``, with its band.

        ``channel`` is ``ref_x``, ``ref_y``, ``ref_theta``, ``ref_v``, ``innov_x`` or ``innov_y``.
        """
        from fdi.plots import check_channel, draw_residual

        check_channel(channel)
        for r in (robot,) if robot is not None else self.robots:
            draw_residual(ax, self.robot(r), channel, self.band(r, channel), self.faults)
        return ax

    def plot_files(self, folder: str | Path) -> list[Path]:
        """The paper's figures of this run as PNGs in ``folder`` (trajectories, positions, controls, residuals)."""
        from fdi.plots import plot_all

        sc = self.scenario
        return plot_all(self.trace, sc.path, self.faults, folder, self.thresholds, sc.diagnoser.sigma, sc.name)


@dataclass(frozen=True, slots=True)
class Diagnosis:
    """A diagnosed run; :meth:`to_dict` is ``fdi sim --json``'s object (docs/cli.md has its keys)."""

    summary: dict[str, Any]

    @property
    def isolated(self) -> list[str]:
        """The robots isolated as faulty, in fleet order."""
        return list(self.summary["isolated"])

    @property
    def identified(self) -> list[dict[str, Any]]:
        """Each isolated robot's fault as last identified: ``{robot, kind, target, magnitude, low, high, onset, t}``
        (``kind`` ``unidentified`` where no known shape fitted; docs/detection.md#identification)."""
        found: list[dict[str, Any]] = copy.deepcopy(self.summary.get("identified", []))
        return found

    @property
    def events(self) -> list[dict[str, Any]]:
        """The diagnosis events (``kind``, ``t``, ``robot`` or ``candidates``, ...), in the diagnoser's order."""
        events: list[dict[str, Any]] = copy.deepcopy(self.summary["events"])
        return events

    @property
    def detection_delay_s(self) -> dict[str, float | None]:
        """Per robot, seconds from the fault's onset to its first alarm (None: not detected or not reached)."""
        return dict(self.summary["detection_delay_s"])

    @property
    def false_alarms(self) -> list[dict[str, Any]]:
        """The alarms no injected fault explains."""
        alarms: list[dict[str, Any]] = copy.deepcopy(self.summary["false_alarms"])
        return alarms

    def to_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self.summary)


@dataclass(frozen=True, slots=True)
class Result:
    """An experiment's result: its figures as ``data`` (what the command prints with ``--json``), and its files."""

    kind: str
    data: dict[str, Any]
    files: tuple[Path, ...] = ()

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def to_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self.data)
