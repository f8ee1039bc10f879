"""The scenario model: every part of a run's description, as frozen values.

A scenario file (TOML, read by :mod:`fdi.base.loader`; every key in
``docs/scenario.md``) describes the fleet and its graph, the noise, the EKF tuning,
the controller gains, the faults to inject, the link impairments, and how the
diagnoser and the deployment run. These are the values; the packages above give
them behaviour (``fdi.agents.faults`` what a fault does, ``fdi.diagnoser.detectors``
what each detector does).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Final, Literal, cast, get_args

from fdi.base.fault import (
    Fault,
)
from fdi.base.graph import Consensus, dense, graph_edges, graph_table, partition
from fdi.base.path import Sinusoid
from fdi.base.plants import Limits, RosTopics, check_hosted
from fdi.errors import ScenarioError, listed
from fdi.protocol.links import LinkSpec
from fdi.protocol.messages import Clock, Vec2, Vec4

#: The clocks a deployment runs on (``realtime`` or ``lockstep``).
CLOCKS: Final = get_args(Clock)
#: Restart policies of robot services.
RESTART_POLICIES: Final = ("no", "on-failure")
#: How a follower sees its neighbour: its sensed true pose, or its published estimate.
COUPLINGS: Final = ("sensed", "communicated")


# --------------------------------------------------------------------------- robots


@dataclass(frozen=True, slots=True)
class Gains:
    """Controller gains and the singularity guard."""

    kp: float = 1.0
    kd: float = 2.0
    v_min: float = 0.05


@dataclass(frozen=True, slots=True)
class EkfTuning:
    """Noise covariances of the filter: ``Q = q I4``, ``R = r I2``, ``P0 = p0 I4``."""

    q: float = 1e-4
    r: float = 0.02**2
    p0: float = 0.1


#: The paper's tuning (``Q = I4``, ``R = I2``), selectable as ``ekf.preset = "paper"``.
PAPER_TUNING: Final = EkfTuning(q=1.0, r=1.0, p0=0.1)


@dataclass(frozen=True, slots=True)
class RobotSpec:
    """A robot of the fleet: id, initial state ``[x, y, theta, v]``, formation offset, and where its body is.

    ``plant`` is ``sim`` (its process simulates it) or ``ros2`` (a robot on ROS 2, on the
    topics ``ros2``). Only a robot's process heeds it: the in-process simulator, and the
    calibration of thresholds, simulate every robot from the model.
    """

    id: str
    initial: Vec4 = (0.0, 0.0, 0.0, 0.5)
    offset: Vec2 = (0.0, 0.0)
    plant: str = "sim"
    ros2: RosTopics | None = None


@dataclass(frozen=True, slots=True)
class Noise:
    """Standard deviations: plant disturbance per step, position sensor, relative sensing."""

    process: float = 1e-3
    measurement: float = 0.02
    relative: float = 0.0


# --------------------------------------------------------------------------- diagnoser and deployment


#: Selectable detectors; ``fdi.diagnoser.detectors`` says what each one does.
DETECTORS: Final = ("paper", "persistence", "cusum", "isum", "glr")
#: Selectable decision rules; ``fdi.diagnoser.decision`` says what each one does.
DECISIONS: Final = ("local", "table")


@dataclass(frozen=True, slots=True)
class DiagnoserSettings:
    """Detector, decision and calibration parameters.

    Parameters
    ----------
    detector : ``paper`` (the paper's per-sample 3-sigma rule), ``persistence``
        (k consecutive samples beyond 3 sigma), ``cusum`` (CUSUM of the excess beyond
        ``cusum_nu`` sigma on reference residuals, chi-square test of the windowed NIS
        on innovations) or ``isum`` (the default: ``cusum`` plus a CUSUM on each
        innovation component summed over ``isum_window`` samples) or ``glr`` (``isum``
        plus a likelihood-ratio test over the onset on the whitened innovations,
        matched to a sensor offset's response: ``fdi.diagnoser.glr``).
    decision : ``local`` (the default: an innovation alarm isolates its own robot at
        once; reference alarms no local alarm explains go to the table) or ``table``
        (the whole pattern of the window matched against the signature table).
    warmup : seconds skipped at the start, by calibration and by detection.
    decision_window : seconds alarms are latched after the first one before the
        pattern is matched against the signature table.
    decision_window_max : with ``decision = "local"``, how long a pattern of reference
        alarms alone waits for a local alarm while a robot upstream of it could still
        explain it (a fault that shows downstream first).
    clear_after : seconds every residual must stay quiet before ``cleared``.
    persistence : consecutive samples beyond threshold that raise an alarm.
    cusum_nu, cusum_h : reference value (in sigmas) and alarm level (in sigma-samples
        of accumulated excess) of the CUSUM on reference residuals.
    isum_window, isum_nu, isum_h : samples each innovation component is summed over,
        and the reference value and alarm level (in sigmas of the calibrated sum) of
        the two one-sided CUSUMs on that sum (``isum`` detector).
    glr_window, glr_h : onsets (samples back) the ``glr`` test considers, and its
        alarm level (nats of log-likelihood ratio); the thresholds file holds each
        robot's whitening filter and response over that many samples.
    dropout : consecutive steps without a measurement that fire the innovation.
    nis_window, nis_alpha : window length (samples) and false-alarm probability
        of the chi-square test on the summed NIS.
    calibration_runs, calibration_seed : fault-free runs (seeds
        ``calibration_seed + i``) the thresholds are computed from.
    sigma : threshold multiplier (3 as in the paper).
    silence : seconds a robot's residuals may lag the fleet's before it is declared
        ``silent`` (a timing condition: it leaves the evaluation order, nothing is
        blamed). Wall-clock seconds in a realtime run, simulation seconds offline.
    lost_after : seconds after its last residual that a silent robot is declared
        ``lost``; a lost robot is a fault of that robot and goes to the decision.
        Wall-clock seconds in a realtime run, simulation seconds offline.
    late_lag : wall-clock seconds a robot's step may start after its tick before
        the robot is ``late`` (``lag``). A late step with fresh inputs computes what
        the simulator computes, so this only marks a fleet that no longer keeps real time.
    late_stale : steps a sample's inputs may be staler than calibration saw before
        the robot is ``late`` (``stale``).
    late_stale_mean : the same for the mean staleness over ``late_window`` seconds
        (a sustained extra age moves the reference residual; isolated spikes do not).
    late_window : seconds of that mean.
    late_settle : after a late condition ends, seconds every robot it affected
        must keep its reference residuals under ``cusum_nu`` sigma before they are
        judged again (the condition then ends with ``resumed``).
    late_settle_max : they are judged again at the latest this long after it ended.
    overload_share, overload_min : the fleet is ``overload``-ed (it no longer keeps real
        time) while at least this share of its robots, and at least ``overload_min``, are
        ``late`` or ``silent`` at once: every reference residual is then masked, and a
        silent robot is not declared ``lost`` (a starved process is not a crashed one).
    """

    detector: str = "isum"
    decision: str = "local"
    warmup: float = 5.0
    decision_window: float = 2.0
    decision_window_max: float = 5.0
    clear_after: float = 2.0
    persistence: int = 5
    cusum_nu: float = 4.0
    cusum_h: float = 80.0
    isum_window: int = 100
    isum_nu: float = 3.0
    isum_h: float = 20.0
    glr_window: int = 100
    glr_h: float = 20.0
    dropout: int = 10
    nis_window: int = 10
    nis_alpha: float = 1e-6
    calibration_runs: int = 5
    calibration_seed: int = 1000
    sigma: float = 3.0
    silence: float = 0.5
    lost_after: float = 2.0
    late_lag: float = 1.0
    late_stale: int = 10
    late_stale_mean: float = 1.5
    late_window: float = 1.0
    late_settle: float = 0.5
    late_settle_max: float = 10.0
    overload_share: float = 0.25
    overload_min: int = 3


@dataclass(frozen=True, slots=True)
class DeploySettings:
    """How ``fdi up`` runs the scenario.

    ``batch`` is the number of steps a robot sends the diagnoser and the recorder
    in one message (they see a step at most ``batch`` steps later).
    ``robots_per_process`` puts up to that many robots in one OS process, a robot
    host (``fdi.agents.host``); 1 is one process per robot, ``"auto"`` lets ``fdi up``
    pick for the machine it runs on (``fdi.deploy.sizing``; anywhere else it is 1). ``diagnosers`` runs that
    many diagnosers, all judging everything, one publishing (``fdi.diagnoser.standby``);
    ``routers = 2`` two meshed routers, every client listing both (``fdi.deploy.router``). ``diagnoser_shards``
    splits the fleet over that many diagnosers along its graph, each judging its part (``fdi.diagnoser.shards``).
    """

    clock: Clock = "realtime"
    speed: float = 1.0
    restart: str = "no"
    max_restarts: int = 3
    ready_timeout: float = 30.0
    batch: int = 10
    robots_per_process: int | Literal["auto"] = 1
    diagnosers: int = 1
    routers: int = 1
    diagnoser_shards: int = 1


# --------------------------------------------------------------------------- the scenario

#: What a robot host is called: ``host0``, ``host1``, ... in the order of the robots it runs.
HOST_PREFIX = "host"


def check_shards(deploy: DeploySettings, robots: int) -> None:
    """``[deploy] diagnoser_shards``: 1 to the fleet's robots (each shard has ``[deploy] diagnosers``, standbys
    included: ``fdi.protocol.diagnosers``)."""
    if isinstance(n := deploy.diagnoser_shards, bool) or not isinstance(n, int) or not 1 <= n <= robots:
        raise ScenarioError(f"deploy.diagnoser_shards: expected 1 to {robots} (the fleet's robots), got {n!r}")


@dataclass(frozen=True, slots=True)
class Scenario:
    """A validated scenario. Derive variants with the ``with_*`` methods."""

    name: str
    robots: tuple[RobotSpec, ...]
    #: The graph, sparse: row ``i`` holds the indices of the robots robot ``i`` receives from, ascending
    #: (``a_ij = 1``). A fleet of N robots and E edges costs N + E here, never N^2 (:attr:`adjacency`).
    inputs: tuple[tuple[int, ...], ...]
    #: One line on what the scenario is for (``fdi scenarios`` lists it).
    description: str = ""
    seed: int = 1
    duration: float = 30.0
    te: float = 0.01
    coupling: str = "sensed"
    path: Sinusoid = Sinusoid()
    noise: Noise = Noise()
    tuning: EkfTuning = EkfTuning()
    gains: Gains = Gains()
    limits: Limits = Limits()
    consensus: Consensus = Consensus()
    faults: tuple[Fault, ...] = ()
    links: tuple[LinkSpec, ...] = ()
    diagnoser: DiagnoserSettings = DiagnoserSettings()
    deploy: DeploySettings = DeploySettings()
    recovery: bool = False  # ``[recovery] enabled``: the diagnoser acts on what it identifies (fdi.diagnoser.recovery)
    #: Where it was read from (messages name it; two scenarios that differ only there are equal).
    source: str = field(default="<memory>", compare=False)
    #: The robots' ids and each one's index, derived once (a lookup by id is O(1) at any fleet size).
    _ids: tuple[str, ...] = field(init=False, repr=False, compare=False)
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        ids = tuple(r.id for r in self.robots)
        object.__setattr__(self, "_ids", ids)
        object.__setattr__(self, "_index", {r: i for i, r in enumerate(ids)})

    @property
    def ids(self) -> tuple[str, ...]:
        return self._ids

    @property
    def adjacency(self) -> tuple[tuple[int, ...], ...]:
        """The graph as its N x N adjacency matrix, built on each call: for small fleets and their tables only."""
        return dense(self.inputs)

    def hosts(self, k: int | None = None) -> dict[str, tuple[str, ...]]:
        """The robot hosts at ``k`` robots per process (``[deploy] robots_per_process`` by default): each
        host's name and its robots, in scenario order; none at ``k = 1`` (one process per robot).

        A fleet of ``n`` robots gets ``ceil(n / k)`` hosts of nearly equal size (``host0``, ``host1``, ...), so no
        host runs a remainder alone; with diagnoser shards, per shard (:meth:`shards`): a batch goes to one shard.
        """
        per = self.deploy.robots_per_process if k is None else k
        if not isinstance(per, int) or per <= 1:  # "auto" is fdi up's to resolve (it passes K on): none here
            return {}
        out: dict[str, tuple[str, ...]] = {}
        for ids in self.shards():
            count = -(-len(ids) // per)
            size, extra = divmod(len(ids), count)
            at = 0
            for j in range(count):
                n = size + (1 if j < extra else 0)
                out[f"{HOST_PREFIX}{len(out)}"] = ids[at : at + n]
                at += n
        return out

    def shards(self) -> tuple[tuple[str, ...], ...]:
        """The robots of each diagnoser shard (``[deploy] diagnoser_shards``, :func:`~fdi.base.graph.partition`)."""
        n = self.deploy.diagnoser_shards
        return partition(self._ids, self.inputs, n) if n > 1 else (self._ids,)

    @property
    def steps(self) -> int:
        """Number of steps in the run, ``round(duration / te)``."""
        return round(self.duration / self.te)

    def wall_limit(self, clock: str, speed: float) -> float:
        """Generous wall-clock seconds a deployed run may take (paced by ``speed`` only in realtime)."""
        if clock == "lockstep":
            return 5.0 * self.duration + 60.0
        return self.duration / speed + 60.0

    def in_neighbours(self, robot: str) -> tuple[str, ...]:
        """Ids the robot receives from (row ``i`` of the adjacency matrix)."""
        ids = self._ids
        return tuple(ids[j] for j in self.inputs[self._index[robot]])

    @property
    def edges(self) -> tuple[tuple[str, str], ...]:
        """Every communication edge ``(src, dst)`` (``a_ij = 1``: ``i`` receives from ``j``), in fleet order."""
        return graph_edges(self._ids, self.inputs)

    def link(self, src: str, dst: str) -> LinkSpec | None:
        """The impairment of ``src -> dst`` if the scenario sets one."""
        for spec in self.links:
            if spec.src == src and spec.dst == dst:
                return spec
        return None

    def pace(self, clock: str | None = None, speed: float | None = None) -> tuple[Clock, float]:
        """The clock and speed a deployment runs on: those given, else ``[deploy]``'s; checked.

        Raises
        ------
        ScenarioError
            A speed that is not > 0, or a clock the scenario cannot run on: lockstep
            refuses crash and hang faults (a silent robot would stall its
            out-neighbours, which wait for its every step) and clock faults, and
            a robot host's robots share one clock.
        """
        pace_clock = cast(Clock, clock or self.deploy.clock)
        pace_speed = self.deploy.speed if speed is None else speed
        if clock is not None and clock not in CLOCKS:
            raise ScenarioError(f"deploy.clock: expected one of {', '.join(CLOCKS)}, got {clock!r}")
        if not pace_speed > 0:
            raise ScenarioError(f"deploy.speed: expected a number > 0, got {pace_speed:g}")
        if pace_clock == "lockstep":
            silent = [f"{f.kind} on {f.robot}" for f in self.faults if f.is_process]
            if silent:
                raise ScenarioError(
                    f"deploy.clock = lockstep: {', '.join(silent)} needs the realtime clock "
                    "(a silent robot would stall its out-neighbours, which wait for its every step)"
                )
        skewed = [f.robot for f in self.faults if f.is_clock]
        if skewed and pace_clock == "lockstep":
            raise ScenarioError(f"deploy.clock = lockstep: clock_skew on {skewed[0]} needs the realtime clock")
        hosted = [r for robots in self.hosts().values() for r in robots if r in skewed]
        if hosted:
            raise ScenarioError(
                f"faults: clock_skew on {hosted[0]}, a robot of a host, whose robots share one process and its clock "
                "(deploy.robots_per_process = 1 gives each robot a clock of its own)"
            )
        return pace_clock, pace_speed

    def replace(self, changes: Mapping[str, Any] | None = None, /, **keys: Any) -> Scenario:
        """This scenario with some keys changed, checked as a scenario file is.

        Keys are the scenario file's (``docs/scenario.md``), dotted into tables and
        indexed into arrays of tables: ``duration``, ``diagnoser.detector``,
        ``faults[0].start``, ``robots[1].initial``; a whole table or array may be given
        too (``faults=[]``). Top-level keys may be keywords.

        Raises
        ------
        ScenarioError
            A key the scenario format does not have, an index past its array, or a
            value the loader refuses; the message names the key.

        Examples
        --------
        >>> from fdi.base.loader import load
        >>> short = load("paper").replace({"faults[0].start": 6.0}, duration=9.0)
        >>> short.duration, short.faults[0].start
        (9.0, 6.0)
        """
        from fdi.base.loader import edited  # the loader checks the result; it imports this module

        return edited(self, {**(changes or {}), **keys})

    def as_dict(self) -> dict[str, Any]:
        """The scenario as a scenario file's document, every key explicit (:meth:`to_toml` writes it).

        Loading it back (``fdi.base.loader.from_dict``) gives an equal scenario.
        """
        doc: dict[str, Any] = {"name": self.name}
        if self.description:
            doc["description"] = self.description
        doc |= {"seed": self.seed, "duration": self.duration, "te": self.te, "coupling": self.coupling}
        doc |= {"path": asdict(self.path), "noise": asdict(self.noise), "ekf": asdict(self.tuning), "controller":
                asdict(self.gains), "plant": asdict(self.limits),
                "graph": graph_table(self._ids, self.inputs) | self.consensus.as_dict(),
                "diagnoser": asdict(self.diagnoser), "deploy": asdict(self.deploy),
                "recovery": {"enabled": self.recovery}}  # fmt: skip
        doc["robots"] = [_robot_dict(r) for r in self.robots]
        doc["faults"] = [f.as_dict() for f in self.faults]
        doc["links"] = [_link_dict(spec) for spec in self.links]
        return doc

    def to_toml(self) -> str:
        """The scenario as the text of a scenario file (every key explicit)."""
        from fdi.base.tomlout import dumps

        return dumps(self.as_dict())

    def faults_after_end(self) -> tuple[Fault, ...]:
        """The faults that start at or after the run's end: they never act (``fdi`` warns of them)."""
        return tuple(f for f in self.faults if f.start >= self.duration)

    def with_seed(self, seed: int) -> Scenario:
        return replace(self, seed=seed)

    def without_faults(self) -> Scenario:
        return replace(self, faults=())

    def with_faults_on(self, robot: str) -> Scenario:
        """The same faults, moved to ``robot`` (a link fault stays on its edge)."""
        if robot not in self._index:
            raise ScenarioError(f"faults.robot: unknown robot {robot!r}; the fleet is {listed(self.ids)}")
        return replace(self, faults=tuple(f if f.is_link else replace(f, robot=robot) for f in self.faults))

    def with_detector(self, detector: str) -> Scenario:
        """The scenario diagnosed with another detector (one of :data:`DETECTORS`)."""
        if detector not in DETECTORS:
            raise ScenarioError(f"diagnoser.detector: expected one of {', '.join(DETECTORS)}, got {detector!r}")
        return replace(self, diagnoser=replace(self.diagnoser, detector=detector))

    def with_decision(self, decision: str) -> Scenario:
        """The scenario diagnosed with another decision rule (one of :data:`DECISIONS`)."""
        if decision not in DECISIONS:
            raise ScenarioError(f"diagnoser.decision: expected one of {', '.join(DECISIONS)}, got {decision!r}")
        return replace(self, diagnoser=replace(self.diagnoser, decision=decision))

    def ros2_robots(self) -> tuple[str, ...]:
        """The robots on ROS 2 (``plant = "ros2"``), which fdi drives but does not simulate."""
        return tuple(r.id for r in self.robots if r.plant == "ros2")

    def with_robots_per_process(self, k: int) -> Scenario:
        """The scenario with ``k`` robots to an OS process (``[deploy] robots_per_process``, a whole number >= 1)."""
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ScenarioError(f"deploy.robots_per_process: expected a whole number >= 1, got {k!r}")
        check_hosted(self.ros2_robots(), k)
        return replace(self, deploy=replace(self.deploy, robots_per_process=k))

    def with_diagnoser_shards(self, n: int) -> Scenario:
        """The scenario diagnosed by ``n`` shards (``[deploy] diagnoser_shards``)."""
        deploy = replace(self.deploy, diagnoser_shards=n)
        check_shards(deploy, len(self._ids))
        return replace(self, deploy=deploy)

    def with_link(self, spec: LinkSpec) -> Scenario:
        """The scenario with ``spec`` replacing any impairment on the same link."""
        others = tuple(s for s in self.links if (s.src, s.dst) != (spec.src, spec.dst))
        return replace(self, links=(*others, spec))


def _robot_dict(r: RobotSpec) -> dict[str, object]:
    """A robot as the keys of its ``[[robots]]`` table."""
    out: dict[str, object] = {"id": r.id, "initial": list(r.initial), "offset": list(r.offset)}
    if r.ros2 is not None:
        out |= {"plant": r.plant, "ros2": asdict(r.ros2)}
    return out


def _link_dict(spec: LinkSpec) -> dict[str, object]:
    """A link impairment as the keys of a scenario's ``[[links]]`` table."""
    end = {"end": spec.end} if math.isfinite(spec.end) else {}
    return {"from": spec.src, "to": spec.dst, "delay": spec.delay, "jitter": spec.jitter, "loss": spec.loss,
            "start": spec.start} | end  # fmt: skip
