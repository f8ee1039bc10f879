"""``fdi export --rosbag2 DIR``: a recording rewritten as a rosbag2 (MCAP storage, CDR), at its own log times.

The topics are the live bridge's (``fdi.plants.ros2.conventions``): ``/diagnostics`` (every
robot's status once a second of the recording and whenever a level changes),
``/fdi/events`` (each diagnosis event), and per robot ``/<r>/pose`` and
``/<r>/estimate`` (every step). A batch of steps was recorded at one time, so its
steps share that log time; their header stamps are their own due times (``t0 + t``).

Written with ``rosbags`` (pure Python, no ROS install): the folder holds
``metadata.yaml`` and one ``.mcap`` file, the layout ``ros2 bag info`` and
``ros2 bag play`` read. The ROS 2 Jazzy type store gives the message definitions.
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import fdi.plants.ros2.conventions as ros
from fdi.errors import RecordingError
from fdi.foxglove_bridge.export import recording_bands
from fdi.plants.ros2.extra import require_rosbags
from fdi.protocol.codec import RejectCounter
from fdi.protocol.receive import receive
from fdi.recorder.reader import iter_messages, read_recording
from fdi.ros2.topics import FleetTopics

__all__ = ["DIAGNOSTICS_PERIOD_NS", "RosbagResult", "build", "export_rosbag2"]

#: ``/diagnostics`` once a second of the recording (and on every change of a level).
DIAGNOSTICS_PERIOD_NS = 1_000_000_000


@dataclass(slots=True)
class RosbagResult:
    """What an export wrote: messages per topic, payloads that did not decode, the thresholds used."""

    output: Path
    topics: dict[str, int] = field(default_factory=dict)
    rejected: int = 0
    thresholds: Path | None = None
    seconds: float = 0.0

    def describe(self) -> str:
        bands = f"bands from {self.thresholds}" if self.thresholds else "no thresholds: no bands"
        return (
            f"wrote rosbag2 {self.output}: {sum(self.topics.values())} messages on {len(self.topics)} topics "
            f"({self.rejected} payloads that did not decode left out; {bands}) in {self.seconds:.2f} s"
        )


def build(store: Any, msgtype: str, fields: Mapping[str, Any]) -> Any:
    """A rosbags message of ``msgtype`` from plain fields (``fdi.plants.ros2.conventions``), nested types included."""
    from rosbags.interfaces import Nodetype

    cls = store.types[msgtype]
    args = {}
    for name, (kind, spec) in store.fielddefs[msgtype][1]:
        value = fields[name]
        if kind == Nodetype.NAME:
            value = build(store, spec, value)
        elif kind in (Nodetype.SEQUENCE, Nodetype.ARRAY):
            inner_kind, inner = spec[0]
            if inner_kind == Nodetype.NAME:
                value = [build(store, inner, v) for v in value]
            elif inner[0] in ("float64", "double"):
                value = np.asarray(value, dtype=np.float64)
        args[name] = value
    return cls(**args)


def _converted(recording: Path, topics: FleetTopics, rejects: RejectCounter) -> Iterator[tuple[int, str, str, Any]]:
    """Every ROS 2 message of a recording in log order, with its log time."""
    for m in iter_messages(recording):
        env = receive(m.key, m.payload, rejects)
        if env is not None:
            for topic, msgtype, fields in topics.convert(env.msg, m.log_time):
                yield m.log_time, topic, msgtype, fields


def _qos() -> Any:
    """Reliable, volatile, keep last QOS_DEPTH: the profile every topic is offered with (live too)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    never = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, ros.QOS_DEPTH, QosReliability.RELIABLE, QosDurability.VOLATILE,
               never, never, QosLiveliness.AUTOMATIC, never, False)  # fmt: skip


def export_rosbag2(
    recording: str | Path, output: str | Path, thresholds: str | Path | None = None, overwrite: bool = False
) -> RosbagResult:
    """Write the ROS 2 topics of ``recording`` as a rosbag2 folder ``output`` (MCAP storage, CDR).

    Parameters
    ----------
    recording : an fdi recording, properly closed or cut short.
    output : the bag's folder; it must not exist, unless ``overwrite``.
    thresholds : a thresholds file for the bands in the key-values; None: ``thresholds.json`` beside the recording.

    Raises
    ------
    UserError
        rosbags is not installed.
    RecordingError
        The recording cannot be read, or ``output`` exists (without ``overwrite``).
    """
    require_rosbags("fdi export --rosbag2")
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    src, dst = Path(recording), Path(output)
    if dst.exists():
        if not overwrite:
            raise RecordingError(f"{dst}: exists; a rosbag2 export writes a new folder (remove it, or --force)")
        if not (dst / "metadata.yaml").is_file():
            raise RecordingError(f"{dst}: exists and is not a rosbag2 folder (no metadata.yaml); not removing it")
        shutil.rmtree(dst)
    started = time.perf_counter()
    rec = read_recording(src)
    th_path, bands = recording_bands(rec, src, thresholds)
    result = RosbagResult(dst, thresholds=th_path)
    rejects = RejectCounter()
    store = get_typestore(Stores.ROS2_JAZZY)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        connections: dict[str, Any] = {}
        topics = FleetTopics(rec.scenario.ids, bands, DIAGNOSTICS_PERIOD_NS)
        for log_time, topic, msgtype, fields in _converted(src, topics, rejects):
            conn = connections.get(topic)
            if conn is None:
                conn = connections[topic] = writer.add_connection(
                    topic, msgtype, typestore=store, offered_qos_profiles=[_qos()]
                )
            writer.write(conn, log_time, store.serialize_cdr(build(store, msgtype, fields), msgtype))
            result.topics[topic] = result.topics.get(topic, 0) + 1
    result.rejected = rejects.total
    result.seconds = time.perf_counter() - started
    return result
