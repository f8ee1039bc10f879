"""Fleet messages as Foxglove channels: the one conversion the export and the live bridge share.

Foxglove (the visualisation app) decodes neither msgpack nor our envelopes, so every
message of the fleet is logged again in encodings it does decode. Per robot ``<r>``:

``/<r>/tf``, ``/<r>/tf_estimate``
    ``foxglove.FrameTransform`` from ``world`` to ``<r>`` (the true body) and to
    ``<r>/estimate`` (its EKF estimate): the 3D panel shows the fleet.
``/<r>/pose``, ``/<r>/pose_estimate``
    ``foxglove.PoseInFrame`` of the same two poses, in ``world``.
``/<r>/residual``
    JSON (``fdi.Residual``): every step's residuals (reference, innovation, NIS),
    truth error and timing, for the Plot panel.
``/<r>/bands``
    JSON (``fdi.Bands``): the calibrated bands ``mean +- sigma std`` of every
    channel, when thresholds are known (the recording does not hold them).

and for the fleet ``/diagnosis`` (JSON ``fdi.Event``), ``/diagnosis/log``
(``foxglove.Log``, for the Log panel), ``/summary`` and one JSON channel per
other key (``/progress``, ``/start``, ``/cmd/<r>``, ``/report/<service>``).

A robot publishes its steps in batches (``Steps``) that arrive at one time: the
residuals are logged for every step, all at the batch's time; the poses and the
bands once per batch, for its newest step (one frame per batch is all a panel can
show at one time). Log times are always the caller's: the recording's own in an
export, the receive time live. Non-finite numbers (an innovation without a
measurement) are written as JSON ``null``.
"""

from __future__ import annotations

import json
import math
import types
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Final, Literal, Union, get_args, get_origin, get_type_hints

import foxglove
from foxglove.channels import FrameTransformChannel, LogChannel, PoseInFrameChannel
from foxglove.messages import FrameTransform, Log, LogLevel, Pose, PoseInFrame, Quaternion, Timestamp, Vector3

from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.messages import Event, HostSteps, Message, Step, Steps, Vec4, batches

__all__ = [
    "ESTIMATE_SUFFIX",
    "RESIDUAL_FIELDS",
    "WORLD",
    "Band",
    "FleetChannels",
    "bands_json",
    "bands_of",
    "bands_schema",
    "event_json",
    "frame_transform",
    "json_bytes",
    "message_json",
    "pose_in_frame",
    "quaternion",
    "residual_json",
    "residual_schema",
    "schema_of",
    "timestamp",
    "topic_of",
]

#: The fixed frame every pose is in.
WORLD: Final = "world"
#: A robot's estimate is the frame ``<robot>/estimate``.
ESTIMATE_SUFFIX: Final = "/estimate"

#: The fields of a ``/<r>/residual`` message, in order: name, JSON type, meaning.
RESIDUAL_FIELDS: Final = (
    ("k", "integer", "step"),
    ("t", "number", "simulation time (s)"),
    ("ref_x", "number", "reference residual X_hat - X_ref, x (m)"),
    ("ref_y", "number", "reference residual, y (m)"),
    ("ref_theta", "number", "reference residual, heading (rad, wrapped)"),
    ("ref_v", "number", "reference residual, speed (m/s)"),
    ("innov_x", "number", "innovation z - C X_prior, x (m); null without a measurement"),
    ("innov_y", "number", "innovation, y (m); null without a measurement"),
    ("nis", "number", "normalised innovation squared"),
    ("measured", "boolean", "whether a measurement was used"),
    ("err_x", "number", "truth error X_hat - X, x (m): evaluation only"),
    ("err_y", "number", "truth error, y (m)"),
    ("err_theta", "number", "truth error, heading (rad)"),
    ("err_v", "number", "truth error, speed (m/s)"),
    ("age", "integer", "steps since the newest neighbour message used"),
    ("stale", "integer", "steps that message is older than its link allowed"),
    ("age_ms", "number", "the same age in milliseconds"),
    ("lag_ms", "number", "how late the step started (ms)"),
)

_LEVELS: Final[dict[str, LogLevel]] = {
    "isolated": LogLevel.Error,
    "identified": LogLevel.Error,
    "unidentified": LogLevel.Error,
    "recovered": LogLevel.Warning,
    "ambiguous": LogLevel.Error,
    "explained": LogLevel.Info,  # a diagnoser shard's alarms, explained by another shard's isolation
    "lost": LogLevel.Error,
    "detected": LogLevel.Warning,
    "alarm": LogLevel.Warning,
    "silent": LogLevel.Warning,
    "late": LogLevel.Warning,
    "link": LogLevel.Warning,
    "clock": LogLevel.Warning,
    "overload": LogLevel.Warning,
}


# --------------------------------------------------------------------------- values


def _num(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float as None and tuples as lists: what JSON can hold."""
    if isinstance(value, float):
        return _num(value)
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def json_bytes(obj: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON of ``obj``; non-finite floats become null (JSON has no NaN)."""
    return json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False).encode()


def timestamp(log_time_ns: int) -> Timestamp:
    """A Foxglove timestamp from nanoseconds since the epoch."""
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    return Timestamp(sec, nsec)


def quaternion(theta: float) -> Quaternion:
    """A rotation by ``theta`` about z (the robots move in the plane)."""
    return Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2.0), w=math.cos(theta / 2.0))


def frame_transform(parent: str, child: str, x: Vec4, log_time_ns: int) -> FrameTransform:
    """``child`` at the planar state ``x = [x, y, theta, v]`` in ``parent``."""
    return FrameTransform(
        timestamp=timestamp(log_time_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=x[0], y=x[1], z=0.0),
        rotation=quaternion(x[2]),
    )


def pose_in_frame(frame: str, x: Vec4, log_time_ns: int) -> PoseInFrame:
    """The planar state ``x`` as a pose in ``frame``."""
    pose = Pose(position=Vector3(x=x[0], y=x[1], z=0.0), orientation=quaternion(x[2]))
    return PoseInFrame(timestamp=timestamp(log_time_ns), frame_id=frame, pose=pose)


def residual_json(step: Step) -> dict[str, Any]:
    """The ``fdi.Residual`` message of one step (fields :data:`RESIDUAL_FIELDS`)."""
    s = step
    return {
        "k": s.k, "t": s.t,
        "ref_x": s.ref[0], "ref_y": s.ref[1], "ref_theta": s.ref[2], "ref_v": s.ref[3],
        "innov_x": _num(s.innov[0]), "innov_y": _num(s.innov[1]), "nis": _num(s.nis), "measured": s.measured,
        "err_x": s.truth_err[0], "err_y": s.truth_err[1], "err_theta": s.truth_err[2], "err_v": s.truth_err[3],
        "age": s.age, "stale": s.stale, "age_ms": s.age_ms, "lag_ms": s.lag_ms,
    }  # fmt: skip


@dataclass(frozen=True, slots=True)
class Band:
    """One channel's calibrated band: ``lo = mean - sigma std``, ``hi = mean + sigma std``."""

    mean: float
    std: float
    lo: float
    hi: float


def bands_of(thresholds: Thresholds, sigma: float) -> dict[str, dict[str, Band]]:
    """Per robot and channel, the band the diagnoser's plots draw (``sigma`` from the scenario)."""
    out: dict[str, dict[str, Band]] = {}
    for robot, chans in thresholds.bands.items():
        out[robot] = {c: Band(b.mean, b.std, b.mean - sigma * b.std, b.mean + sigma * b.std) for c, b in chans.items()}
    return out


def bands_json(bands: Mapping[str, Band], step: Step, sigma: float) -> dict[str, Any]:
    """The ``fdi.Bands`` message: ``k``, ``t``, ``sigma`` and ``{mean, std, lo, hi}`` per channel."""
    out: dict[str, Any] = {"k": step.k, "t": step.t, "sigma": sigma}
    for c, b in bands.items():
        out[c] = {"mean": b.mean, "std": b.std, "lo": b.lo, "hi": b.hi}
    return out


def event_json(e: Event) -> dict[str, Any]:
    """The ``fdi.Event`` message: every field of the event (lists for tuples)."""
    return {
        "kind": e.kind,
        "t": e.t,
        "robot": e.robot,
        "candidates": list(e.candidates),
        "signature": list(e.signature),
        "channel": e.channel,
        "wall": e.wall,
        "onset": e.onset,
        "size": list(e.size),
    }


def message_json(msg: Message) -> dict[str, Any]:
    """Any other message as JSON: its dataclass fields by name."""
    return {f.name: _finite(getattr(msg, f.name)) for f in fields(msg)}


# --------------------------------------------------------------------------- schemas


def _json_type(hint: Any) -> dict[str, Any]:
    origin = get_origin(hint)
    if origin is Literal:
        return {"type": "string", "enum": [str(a) for a in get_args(hint)]}
    if origin in (Union, types.UnionType):
        inner = [a for a in get_args(hint) if a is not type(None)]
        return _json_type(inner[0]) if len(inner) == 1 else {}
    if origin is tuple:
        args = [a for a in get_args(hint) if a is not Ellipsis]
        return {"type": "array", "items": _json_type(args[0])} if args else {"type": "array"}
    if origin is dict or hint is dict:
        return {"type": "object"}
    simple = {bool: "boolean", int: "integer", float: "number", str: "string"}
    return {"type": simple[hint]} if hint in simple else {}


def schema_of(cls: type) -> dict[str, Any]:
    """The JSON schema (``fdi.<Class>``) of a message dataclass, from its field types."""
    hints = get_type_hints(cls)
    props = {f.name: _json_type(hints[f.name]) for f in fields(cls)}
    return {"title": f"fdi.{cls.__name__}", "type": "object", "properties": props}


def residual_schema() -> dict[str, Any]:
    """The JSON schema ``fdi.Residual`` (:data:`RESIDUAL_FIELDS`)."""
    props = {name: {"type": kind, "description": text} for name, kind, text in RESIDUAL_FIELDS}
    return {"title": "fdi.Residual", "type": "object", "properties": props}


def bands_schema(channels: Iterable[str]) -> dict[str, Any]:
    """The JSON schema ``fdi.Bands`` for bands of ``channels``."""
    band = {"type": "object", "properties": {p: {"type": "number"} for p in ("mean", "std", "lo", "hi")}}
    props: dict[str, Any] = {"k": {"type": "integer"}, "t": {"type": "number"}, "sigma": {"type": "number"}}
    props |= {c: band for c in channels}
    return {"title": "fdi.Bands", "type": "object", "properties": props}


def topic_of(key: str) -> str:
    """The Foxglove topic of a key other than a robot's steps: ``fdi/<fleet>/report/m`` -> ``/report/m``."""
    return "/" + key.split("/", 2)[2]


# --------------------------------------------------------------------------- channels


class _RobotChannels:
    """The channels of one robot."""

    def __init__(self, robot: str, context: foxglove.Context, bands: Mapping[str, Band] | None) -> None:
        self.robot = robot
        self.tf = FrameTransformChannel(f"/{robot}/tf", context=context)
        self.tf_estimate = FrameTransformChannel(f"/{robot}/tf_estimate", context=context)
        self.pose = PoseInFrameChannel(f"/{robot}/pose", context=context)
        self.pose_estimate = PoseInFrameChannel(f"/{robot}/pose_estimate", context=context)
        self.residual = foxglove.Channel(f"/{robot}/residual", schema=residual_schema(), context=context)
        self.bands = None
        if bands is not None:
            self.bands = foxglove.Channel(f"/{robot}/bands", schema=bands_schema(bands), context=context)

    def all(self) -> list[Any]:
        chans: list[Any] = [self.tf, self.tf_estimate, self.pose, self.pose_estimate, self.residual]
        return chans + ([self.bands] if self.bands is not None else [])


class FleetChannels:
    """Every Foxglove channel of one fleet on one SDK context, and how each fleet message is logged on them.

    Parameters
    ----------
    context : the SDK context the sink (an MCAP writer, a WebSocket server) is attached to.
    robots : the fleet; their channels exist from the start (a robot not listed gets them on its first batch).
    bands : per robot and channel, the calibrated bands (:func:`bands_of`); None: no ``/<r>/bands``.
    sigma : the multiplier the bands were made with (reported in each ``fdi.Bands`` message).

    ``counts`` holds the messages logged per topic.
    """

    def __init__(
        self,
        context: foxglove.Context,
        robots: tuple[str, ...],
        bands: Mapping[str, Mapping[str, Band]] | None = None,
        sigma: float = 3.0,
    ) -> None:
        self.context = context
        self.bands = bands
        self.sigma = sigma
        self.counts: dict[str, int] = {}
        self._robots: dict[str, _RobotChannels] = {}
        for r in robots:
            self._robot(r)
        self.diagnosis = foxglove.Channel("/diagnosis", schema=schema_of(Event), context=context)
        self.diagnosis_log = LogChannel("/diagnosis/log", context=context)
        self._other: dict[str, foxglove.Channel] = {}

    def _robot(self, robot: str) -> _RobotChannels:
        chans = self._robots.get(robot)
        if chans is None:
            bands = self.bands.get(robot) if self.bands is not None else None
            chans = self._robots[robot] = _RobotChannels(robot, self.context, bands)
        return chans

    def _count(self, topic: str, n: int = 1) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + n

    def channels(self) -> list[Any]:
        """Every channel made so far."""
        out: list[Any] = [self.diagnosis, self.diagnosis_log, *self._other.values()]
        for chans in self._robots.values():
            out += chans.all()
        return out

    def watched(self) -> bool:
        """Whether any sink is subscribed to any channel (live: whether a viewer is connected)."""
        return any(c.has_sinks() for c in self.channels())

    def log(self, key: str, msg: Message, log_time_ns: int) -> None:
        """Log one fleet message that came on ``key`` at ``log_time_ns`` on its channels."""
        if isinstance(msg, Steps | HostSteps):
            for batch in batches(msg):
                self.log_steps(batch, log_time_ns)
        elif isinstance(msg, Event):
            self.log_event(msg, log_time_ns)
        else:
            self.log_other(key, msg, log_time_ns)

    def log_steps(self, msg: Steps, log_time_ns: int) -> None:
        """A batch: every step's residuals; the newest step's poses and the robot's bands."""
        if not msg.steps:
            return
        chans = self._robot(msg.robot)
        for step in msg.steps:
            chans.residual.log(json_bytes(residual_json(step)), log_time=log_time_ns)
        self._count(chans.residual.topic(), len(msg.steps))
        last = msg.steps[-1]
        r = msg.robot
        est = r + ESTIMATE_SUFFIX
        chans.tf.log(frame_transform(WORLD, r, last.x, log_time_ns), log_time=log_time_ns)
        chans.tf_estimate.log(frame_transform(WORLD, est, last.x_hat, log_time_ns), log_time=log_time_ns)
        chans.pose.log(pose_in_frame(WORLD, last.x, log_time_ns), log_time=log_time_ns)
        chans.pose_estimate.log(pose_in_frame(WORLD, last.x_hat, log_time_ns), log_time=log_time_ns)
        for c in (chans.tf, chans.tf_estimate, chans.pose, chans.pose_estimate):
            self._count(c.topic())
        if chans.bands is not None and self.bands is not None:
            chans.bands.log(json_bytes(bands_json(self.bands[r], last, self.sigma)), log_time=log_time_ns)
            self._count(chans.bands.topic())

    def log_event(self, e: Event, log_time_ns: int) -> None:
        """A diagnosis event: as ``fdi.Event`` JSON and as a ``foxglove.Log`` line."""
        self.diagnosis.log(json_bytes(event_json(e)), log_time=log_time_ns)
        line = Log(
            timestamp=timestamp(log_time_ns),
            level=_LEVELS.get(e.kind, LogLevel.Info),
            message=e.text(),
            name="diagnoser",
        )
        self.diagnosis_log.log(line, log_time=log_time_ns)
        self._count(self.diagnosis.topic())
        self._count(self.diagnosis_log.topic())

    def log_other(self, key: str, msg: Message, log_time_ns: int) -> None:
        """Any other message, as JSON on the topic its key names (:func:`topic_of`)."""
        topic = topic_of(key)
        chan = self._other.get(topic)
        if chan is None:
            chan = self._other[topic] = foxglove.Channel(topic, schema=schema_of(type(msg)), context=self.context)
        chan.log(json_bytes(message_json(msg)), log_time=log_time_ns)
        self._count(topic)

    def close(self) -> None:
        """Close every channel (a live server unadvertises them)."""
        for c in self.channels():
            c.close()
