"""Message types exchanged by robots, the diagnoser and the recorder.

Every message is a frozen value object. The robot core produces them, the shells
(the in-process simulator and the Zenoh agent) carry them, and the diagnoser and
the recorder consume them, so a message means the same thing everywhere.

A robot's :class:`Truth`, :class:`State` and :class:`Residual` of one step are one
:class:`Step`. On the wire each receiver gets only what it needs: followers a
:class:`Pose` every step, the diagnoser and the recorder a batch of :class:`Steps`
every few steps (measured: receiving a message costs a Python process about 35 us
of CPU whatever its size, so a 50-robot fleet could not afford three per step).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal, get_args

import numpy as np
from numpy.typing import NDArray

SCHEMA_VERSION = 4

Vec2 = tuple[float, float]
Vec4 = tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class Truth:
    """The robot's simulated plant at step ``k``: what another robot's sensor sees.

    ``x`` is the true state ``[x, y, theta, v]`` at ``t = k Te`` and ``u`` the
    input ``[omega, a]`` actually applied at that step (after actuator faults).
    """

    robot: str
    k: int
    t: float
    x: Vec4
    u: Vec2


@dataclass(frozen=True, slots=True)
class State:
    """The robot's own belief at step ``k``: EKF posterior and commanded input."""

    robot: str
    k: int
    t: float
    x_hat: Vec4
    u: Vec2


@dataclass(frozen=True, slots=True)
class Residual:
    """Both residual families of one robot at step ``k``.

    ``ref`` is the reference residual ``X_hat - X_ref`` (theta wrapped),
    ``innov`` the innovation ``z - C X_prior`` (NaN when no measurement came),
    ``nis`` its normalised square, ``measured`` whether a measurement was used.
    ``truth_err`` is ``X_hat - X`` for evaluation only; the diagnoser never reads it.

    Timing of the step (how fresh its inputs were, how late it ran):

    ``age``
        steps between this step and the newest neighbour message it used,
        ``k - k_used``, the largest over its in-neighbours (0 for a robot without
        any, or before it heard one). The ideal link gives 1.
    ``stale``
        steps by which that message is older than its link allowed:
        ``k - k_used - 1 - d`` with ``d`` the link's emulated delay in steps. Always
        0 in the simulator and in lockstep on unimpaired links; in realtime it
        counts what scheduling and transport added.
    ``age_ms``
        the same age in milliseconds: measured on the wall clock in realtime
        (use time minus send time), ``age Te`` in the simulator and lockstep.
    ``lag_ms``
        wall-clock milliseconds the step started after its tick (0 in the
        simulator and lockstep).

    ``u`` is the command ``[omega, a]`` the robot made this step (its :class:`State`'s, which its
    filter predicts the next step with; NaN where unknown). It does not travel in a residual of
    its own: a :class:`Step` carries it once, as the state's. Identification drives a lost
    actuator's shape with it (``fdi.diagnoser.drives``).
    """

    robot: str
    k: int
    t: float
    ref: Vec4
    innov: Vec2
    nis: float
    measured: bool
    truth_err: Vec4
    age: int = 0
    stale: int = 0
    age_ms: float = 0.0
    lag_ms: float = 0.0
    u: Vec2 = (math.nan, math.nan)


#: The clocks a deployment runs on: paced by the wall clock, or step by step in lockstep.
Clock = Literal["realtime", "lockstep"]


@dataclass(frozen=True, slots=True)
class Step:
    """One robot's whole step: its :class:`Truth`, :class:`State` and :class:`Residual` in one value.

    ``x`` and ``u_applied`` are the truth's, ``x_hat`` and ``u`` the state's, and
    the rest the residual's (with its timing). :meth:`of` packs the three,
    :meth:`truth`, :meth:`state` and :meth:`residual` give them back. Steps
    travel in batches (:class:`Steps`).
    """

    robot: str
    k: int
    t: float
    x: Vec4
    u_applied: Vec2
    x_hat: Vec4
    u: Vec2
    ref: Vec4
    innov: Vec2
    nis: float
    measured: bool
    truth_err: Vec4
    age: int = 0
    stale: int = 0
    age_ms: float = 0.0
    lag_ms: float = 0.0

    @classmethod
    def of(cls, truth: Truth, state: State, residual: Residual) -> Step:
        """The three messages of one step of one robot, as one."""
        r = residual
        return cls(
            r.robot, r.k, r.t, truth.x, truth.u, state.x_hat, state.u, r.ref, r.innov, r.nis, r.measured,
            r.truth_err, r.age, r.stale, r.age_ms, r.lag_ms,
        )  # fmt: skip

    def pose(self) -> Pose:
        return Pose(self.robot, self.k, self.t, self.x, self.u_applied, self.x_hat, self.u)

    def truth(self) -> Truth:
        return Truth(self.robot, self.k, self.t, self.x, self.u_applied)

    def state(self) -> State:
        return State(self.robot, self.k, self.t, self.x_hat, self.u)

    def residual(self) -> Residual:
        return Residual(
            self.robot, self.k, self.t, self.ref, self.innov, self.nis, self.measured, self.truth_err,
            self.age, self.stale, self.age_ms, self.lag_ms, self.u,
        )  # fmt: skip


@dataclass(frozen=True, slots=True)
class Pose:
    """What a follower uses of its neighbour at step ``k``: the truth (sensed) and the state (communicated).

    Published every step, and only by a robot that has followers.
    """

    robot: str
    k: int
    t: float
    x: Vec4
    u_applied: Vec2
    x_hat: Vec4
    u: Vec2

    def truth(self) -> Truth:
        return Truth(self.robot, self.k, self.t, self.x, self.u_applied)

    def state(self) -> State:
        return State(self.robot, self.k, self.t, self.x_hat, self.u)


@dataclass(frozen=True, slots=True)
class Steps:
    """A batch of one robot's consecutive steps, for the diagnoser and the recorder.

    A robot publishes one every ``[deploy] batch`` steps (and what is left when
    it stops), so the receivers that need every step handle a tenth of the
    messages; each step's own timing travels in it.
    """

    robot: str
    steps: tuple[Step, ...]


#: The int columns of a :class:`HostSteps` row: the robot (its index in ``robots``), the step, its timing,
#: and whether it was measured (0 or 1).
HOST_INTS: Final = ("robot", "k", "age", "stale", "measured")
#: The float columns of a :class:`HostSteps` row, each vector flattened in place, and their widths (26 in all).
HOST_FLOATS: Final = ("t", "x", "u_applied", "x_hat", "u", "ref", "innov", "nis", "truth_err", "age_ms", "lag_ms")
HOST_WIDTHS: Final = (1, 4, 2, 4, 2, 4, 2, 1, 4, 1, 1)
#: Where each float column starts in a row.
HOST_AT: Final = {name: sum(HOST_WIDTHS[:i]) for i, name in enumerate(HOST_FLOATS)}


@dataclass(frozen=True, slots=True, eq=False)
class HostSteps:
    """A robot host's batch: the steps of all its robots since its last batch, as columns.

    One message per host and batch instead of one :class:`Steps` per robot, so the
    cost of a message (a publication, a router hop, a decode, a check) is paid once for
    K robots. Each row is one robot's step: ``ints[i]`` holds :data:`HOST_INTS`
    (int64), ``floats[i]`` :data:`HOST_FLOATS` (float64, vectors flattened). A robot's
    rows are consecutive steps; :meth:`split` gives the same steps as one
    :class:`Steps` per robot, which is what every reader that wants steps takes.
    """

    host: str
    robots: tuple[str, ...]
    ints: NDArray[np.int64]  # (M, 5)
    floats: NDArray[np.float64]  # (M, 26)

    def __post_init__(self) -> None:
        m = len(self.ints)
        if self.ints.shape != (m, len(HOST_INTS)) or self.floats.shape != (m, sum(HOST_WIDTHS)):
            shapes = f"{self.ints.shape} and {self.floats.shape}"
            wanted = f"({m}, {len(HOST_INTS)}) and ({m}, {sum(HOST_WIDTHS)})"
            raise ValueError(f"host batch of {self.host!r}: columns of shapes {shapes}, expected {wanted}")

    def _sorted(self) -> tuple[NDArray[np.int64], NDArray[np.float64], list[str], list[tuple[int, int]]]:
        """The rows in robot order, then step order; each row's robot; each robot's ``(first, end)`` rows."""
        order = np.lexsort((self.ints[:, 1], self.ints[:, 0]))
        ints, floats = self.ints[order], self.floats[order]
        names = [self.robots[i] for i in ints[:, 0].tolist()]
        cuts = [0, *(np.flatnonzero(np.diff(ints[:, 0])) + 1).tolist(), len(ints)]
        return ints, floats, names, list(itertools.pairwise(cuts))

    def _values(self) -> tuple[list[str], list[tuple[int, int]], dict[str, list[Any]]]:
        """The rows sorted (:meth:`_sorted`) as Python values: each row's robot, each robot's rows, and every
        field of a step but the robot as a list over the rows (vectors as tuples)."""
        ints, f, names, spans = self._sorted()
        fields: dict[str, list[Any]] = {name: ints[:, j].tolist() for j, name in ((1, "k"), (2, "age"), (3, "stale"))}
        fields["measured"] = (ints[:, 4] == 1).tolist()
        for name, width in zip(HOST_FLOATS, HOST_WIDTHS, strict=True):
            at = HOST_AT[name]
            fields[name] = f[:, at].tolist() if width == 1 else list(map(tuple, f[:, at : at + width].tolist()))
        return names, spans, fields

    def split(self) -> tuple[Steps, ...]:
        """The same steps as one :class:`Steps` per robot: robots in ``robots`` order, steps in order of ``k``."""
        names, spans, v = self._values()
        steps = list(map(Step, names, *(v[name] for name in Step.__slots__[1:])))
        return tuple(Steps(names[a], tuple(steps[a:b])) for a, b in spans)

    def residuals(self) -> list[tuple[str, list[Residual]]]:
        """Each robot's residuals in step order, as :meth:`split`'s ``Step.residual()`` gives them (the
        diagnoser's intake), without building the steps."""
        names, spans, v = self._values()
        out = list(map(Residual, names, *(v[name] for name in Residual.__slots__[1:])))
        return [(names[a], out[a:b]) for a, b in spans]

    def urgent_k(self) -> int:
        """The newest step of the batch that must reach the diagnoser at once (:func:`urgent_step`), or -1."""
        urgent = urgent_rows(self.ints, self.floats)
        return int(self.ints[urgent, 1].max()) if urgent.any() else -1


def urgent_rows(ints: NDArray[np.int64], floats: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Which rows of a host batch's columns are urgent steps (:func:`urgent_step`, over the rows at once)."""
    urgent: NDArray[np.bool_] = (ints[:, 4] == 1) & (floats[:, HOST_AT["nis"]] > NIS_URGENT)
    return urgent


def batches(msg: object) -> tuple[Steps, ...]:
    """The robots' batches a message carries: a :class:`Steps` itself, a :class:`HostSteps` split, else none."""
    if isinstance(msg, Steps):
        return (msg,)
    if isinstance(msg, HostSteps):
        return msg.split()
    return ()


#: Diagnosis event kinds, in the order that breaks ties at equal simulation time: the timing
#: conditions, then alarms, then verdicts (``fdi.diagnoser.decision`` says what each means).
EventKind = Literal[
    "silent",
    "late",
    "link",
    "clock",
    "lost",
    "overload",
    "resumed",
    "alarm",
    "detected",
    "isolated",
    "ambiguous",
    "explained",
    "identified",
    "unidentified",
    "cleared",
    "recovered",
]
EVENT_KINDS: Final = get_args(EventKind)
#: ``accommodate``, ``restore`` and ``route`` come from the diagnoser's recovery (``fdi.diagnoser.recovery``), the
#: rest deploy's.
CommandAction = Literal["inject", "clear", "stop", "accommodate", "restore", "route"]


def edge_name(sources: Iterable[str], receiver: str | None) -> str:
    """``m->s1``: a ``link`` event's edge (``a|b->s1`` for a receiver with several candidate in-edges)."""
    return "|".join(sources) + f"->{receiver}"


@dataclass(frozen=True, slots=True)
class Event:
    """A diagnosis event; ``t`` is simulation time, ``wall`` the wall clock (0 offline).

    ``identified`` and ``unidentified`` (``fdi.diagnoser.identify``) carry the fault's ``onset``
    (simulation s), and ``identified`` its ``size``: magnitude, low, high (the 95 % interval), in
    the scenario's units, or none (``stuck``, ``dropout``). Its channel is ``kind:target``.
    ``recovered`` (``fdi.diagnoser.recovery``) is an action on its robot: channel ``accommodate kind:target``
    (onset and size those acted on) or ``restore kind:target``; or ``route around LOST`` / ``route back LOST``,
    its ``candidates`` the robots it follows from then on (none: the path).
    """

    kind: EventKind
    t: float
    robot: str | None = None
    candidates: tuple[str, ...] = ()
    signature: tuple[int, ...] = ()
    channel: str | None = None
    wall: float = 0.0
    onset: float | None = None
    size: tuple[float, ...] = ()

    def follows(self) -> str | None:
        """What a re-routed robot follows from a ``route`` action on (``m, s1``; ``the path``); None for any other."""
        if self.kind != "recovered" or not (self.channel or "").startswith("route "):
            return None
        return ", ".join(self.candidates) or "the path"

    def text(self) -> str:
        """One line on the event, as ``fdi up`` prints it (the viewers' log lines too)."""
        who = self.robot or "{" + ", ".join(self.candidates) + "}"
        if self.kind == "link":  # an edge: its source(s), then its receiving end
            who = edge_name(self.candidates, self.robot)
        line = f"t = {self.t:.3f} s {self.kind} {who}"
        if self.channel:
            line += f" channel {self.channel}"
        if self.signature:
            line += f" signature {list(self.signature)}"
        if (follows := self.follows()) is not None:
            line += f" follows {follows}"
        if self.onset is not None:
            line += f" onset {self.onset:.2f} s"
        if len(self.size) == 3:
            line += f" size {self.size[0]:.3g} [{self.size[1]:.3g}, {self.size[2]:.3g}]"
        return line


@dataclass(frozen=True, slots=True)
class Command:
    """A run-time command to one robot: inject or clear a fault, stop, accommodate one (and restore), or route.

    ``fault`` holds the same keys as a ``[[faults]]`` table of a scenario; for ``accommodate`` the
    identified fault (``kind``, ``target``, ``magnitude``, ``onset``: ``fdi.agents.accommodation``); for
    ``route`` the robots to follow, ``{"inputs": [...]}`` (none: the path; ``fdi.agents.commands``).
    """

    robot: str
    action: CommandAction
    fault: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Summary:
    """The diagnoser's final summary of a run: any JSON-able dict."""

    fleet: str
    data: dict[str, object]


@dataclass(frozen=True, slots=True)
class Progress:
    """A service's heartbeat: simulation time ``t``, step ``k``, alarms and late ticks so far."""

    service: str
    t: float
    k: int
    alarms: int
    late: int = 0


@dataclass(frozen=True, slots=True)
class Start:
    """The deployment's start signal: the common wall-clock origin ``t0`` of step 0."""

    t0: float
    clock: Clock


@dataclass(frozen=True, slots=True)
class Report:
    """A service's end-of-run (or periodic) report: counts and measured latencies."""

    service: str
    data: dict[str, object]


#: The counts every robot's end-of-run report carries, with their types (the diagnoser and deploy
#: read them; ``fdi.protocol.meaning`` refuses a robot's report without them).
ROBOT_REPORT_FIELDS: Final = {"sent": dict, "residuals": int, "edges": dict, "timing": dict, "rejected": dict}


def robot_report(
    name: str,
    /,
    *,
    sent: Mapping[str, int],
    residuals: int,
    edges: Mapping[str, object],
    timing: Mapping[str, object],
    rejected: Mapping[str, int],
    crashed: bool,
    **extra: object,
) -> Report:
    """A robot's end-of-run report: what it sent, each in-edge's latency, its timing and rejections.

    ``crashed`` says the robot did not finish its run (its ``crash`` fault, or deploy
    reporting for a robot that died); ``extra`` fields travel as they are.
    """
    data: dict[str, object] = {"sent": dict(sent), "residuals": residuals, "edges": dict(edges),
                               "timing": dict(timing), "rejected": dict(rejected), "crashed": crashed}  # fmt: skip
    return Report(name, data | extra)


#: A step whose NIS is beyond this is urgent (chi-square with 2 degrees of freedom, exceeded by chance
#: once in 1,000 steps: a fault-free robot sends an early batch every 10 s or so).
NIS_URGENT: Final = -2.0 * math.log(1e-3)


def urgent_step(step: Step) -> bool:
    """Whether a step must reach the diagnoser at once: its measurement is far off its prediction."""
    return step.measured and step.nis > NIS_URGENT


@dataclass(frozen=True, slots=True)
class Flush:
    """The diagnoser's request to every robot: send your steps up to step ``k`` now, not with the next batch.

    A robot's residual has left its band at step ``k``; the diagnoser judges in step
    order, so it needs every robot's step ``k`` to decide at once (``fdi.agents.process``).
    """

    k: int


#: What travels on the wire (Truth, State and Residual travel inside a Pose or the Steps of a batch; a host's
#: batch, HostSteps, carries its robots' steps as columns).
Message = Pose | Steps | HostSteps | Event | Command | Summary | Progress | Start | Report | Flush
