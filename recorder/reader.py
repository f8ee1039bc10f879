"""Reading a recording back: its scenario, faults, per-robot trace, events and summary.

A properly closed file is read through its index (:class:`IndexedReader`, on
``mcap.reader.make_reader``); a file without a footer (its writer was killed) is
streamed record by record (``fdi.recorder.scanner``) and gives back every
finished chunk. Both paths give the same messages in file order.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, NamedTuple

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata

from fdi.base.fault import Fault
from fdi.base.loader import loads, parse_fault
from fdi.base.scenario import Scenario
from fdi.base.trace import Trace
from fdi.errors import RecordingError, ScenarioError
from fdi.protocol.codec import RejectCounter
from fdi.protocol.messages import Event, HostSteps, Report, Steps, Summary, batches
from fdi.protocol.receive import receive
from fdi.recorder.format import RUN_METADATA, SCENARIO_ATTACHMENT
from fdi.recorder.scanner import DAMAGE, ScanStats, has_footer, scan

__all__ = ["IndexedReader", "RecordedMessage", "Recording", "iter_messages", "read_recording"]

_log = logging.getLogger(__name__)


class IndexedReader:
    """A properly closed recording, read through its summary and index (``mcap.reader.make_reader``).

    Raises
    ------
    RecordingError
        If the reader cannot use the file's end (no footer, no summary, damage).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "rb")  # noqa: SIM115  (closed by close())
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot read: {e.strerror}") from e
        try:
            self._reader = make_reader(self._file)
            if self._reader.get_summary() is None:
                raise RecordingError(f"{self.path}: has no summary section")
        except BaseException as e:
            self._file.close()
            if isinstance(e, DAMAGE) and not isinstance(e, RecordingError):
                raise self._error(e) from e
            raise

    def _error(self, e: BaseException) -> RecordingError:
        return RecordingError(f"{self.path}: mcap reader failed: {type(e).__name__}: {e}")

    def __enter__(self) -> IndexedReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        self._file.close()

    def messages(self) -> Iterator[tuple[Channel, Message]]:
        """Every message with its channel, in file order."""
        try:
            for _, channel, message in self._reader.iter_messages(log_time_order=False):
                yield channel, message
        except DAMAGE as e:
            raise self._error(e) from e

    def attachments(self) -> list[Attachment]:
        try:
            return list(self._reader.iter_attachments())
        except DAMAGE as e:
            raise self._error(e) from e

    def metadata(self) -> list[Metadata]:
        try:
            return list(self._reader.iter_metadata())
        except DAMAGE as e:
            raise self._error(e) from e


class RecordedMessage(NamedTuple):
    """One recorded payload: its key expression, MCAP times (ns), sequence and bytes."""

    key: str
    log_time: int
    publish_time: int
    sequence: int
    payload: bytes


@dataclass(slots=True)
class Recording:
    """A recording read back.

    ``messages`` counts the payloads per key, ``rejected`` those that failed to
    decode (or came on a key they do not belong to); ``complete`` says whether
    the file was properly closed, ``truncated_bytes`` how much of a cut file's
    end could not be used. ``seed`` and ``faults`` are the run's, which may
    differ from ``scenario.seed`` and ``scenario.faults``.
    """

    path: Path
    fleet: str
    scenario: Scenario
    seed: int
    faults: tuple[Fault, ...]
    trace: Trace
    events: list[Event] = field(default_factory=list)
    summary: dict[str, object] | None = None
    messages: dict[str, int] = field(default_factory=dict)
    rejected: int = 0
    complete: bool = True
    truncated_bytes: int = 0
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    @property
    def total(self) -> int:
        """Payloads recorded, all keys together."""
        return sum(self.messages.values())


def _indexed(path: Path) -> IndexedReader | None:
    if not has_footer(path):
        return None
    try:
        return IndexedReader(path)
    except RecordingError as e:
        _log.warning("%s; streaming the records instead", e)
        return None


def _scanned_messages(path: Path, stats: ScanStats) -> Iterator[RecordedMessage]:
    channels: dict[int, Channel] = {}
    for record in scan(path, stats):
        if isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                _log.warning("%s: message on unknown channel %d skipped", path, record.channel_id)
                continue
            yield RecordedMessage(channel.topic, record.log_time, record.publish_time, record.sequence, record.data)
    if stats.stopped is not None:
        _log.warning("%s: %s; %d bytes at the end not used", path, stats.stopped, stats.truncated_bytes)


def iter_messages(path: str | Path, stats: ScanStats | None = None) -> Iterator[RecordedMessage]:
    """Every recorded payload in file order, from a closed or a cut file.

    Parameters
    ----------
    path : the recording.
    stats : filled in when the file had to be streamed (left as is otherwise).

    Yields
    ------
    RecordedMessage
        ``(key, log_time, publish_time, sequence, payload)``.
    """
    p = Path(path)
    indexed = _indexed(p)
    if indexed is None:
        yield from _scanned_messages(p, stats if stats is not None else ScanStats())
        return
    with indexed:
        for channel, m in indexed.messages():
            yield RecordedMessage(channel.topic, m.log_time, m.publish_time, m.sequence, m.data)


def _header(path: Path, indexed: IndexedReader | None) -> tuple[list[Attachment], list[Metadata]]:
    if indexed is not None:
        return indexed.attachments(), indexed.metadata()
    attachments: list[Attachment] = []
    metadata: list[Metadata] = []
    for record in scan(path, chunks=False):
        if isinstance(record, Attachment):
            attachments.append(record)
        elif isinstance(record, Metadata):
            metadata.append(record)
    return attachments, metadata


_Run = tuple[str, Scenario, int, tuple[Fault, ...]]


def _run(path: Path, attachments: list[Attachment], metadata: list[Metadata]) -> _Run:
    text = next((a.data for a in attachments if a.name == SCENARIO_ATTACHMENT), None)
    meta = next((m.metadata for m in reversed(metadata) if m.name == RUN_METADATA), None)
    if text is None:
        raise RecordingError(f"{path}: no attachment {SCENARIO_ATTACHMENT!r}: not an fdi recording")
    if meta is None:
        raise RecordingError(f"{path}: no metadata {RUN_METADATA!r}: not an fdi recording")
    try:
        scenario = loads(text.decode(), source=str(path))
        fleet = meta["fleet"]
        seed = int(meta["seed"])
        raw_faults = json.loads(meta["faults_json"])
        if not isinstance(raw_faults, list):
            raise ValueError("faults_json is not a JSON array")
        faults = tuple(parse_fault(f, scenario.ids, source=f"{path}: faults_json") for f in raw_faults)
    except ScenarioError as e:
        raise RecordingError(f"{path}: stored run header is invalid: {e}") from e
    except (KeyError, ValueError, TypeError, UnicodeDecodeError) as e:
        raise RecordingError(f"{path}: metadata {RUN_METADATA!r} is invalid: {type(e).__name__}: {e}") from e
    return fleet, scenario, seed, faults


def read_recording(path: str | Path) -> Recording:
    """Read a recording: run header, decoded messages gathered into a trace, events and summary.

    Parameters
    ----------
    path : the ``.mcap`` file, properly closed or cut short.

    Returns
    -------
    Recording
        With the trace sorted by step. Payloads that do not decode are counted
        in ``rejected`` (and logged), never raised.

    Raises
    ------
    RecordingError
        If the file is not an MCAP file or has no run header.
    """
    p = Path(path)
    indexed = _indexed(p)
    stats = ScanStats()
    try:
        attachments, metadata = _header(p, indexed)
        fleet, scenario, seed, faults = _run(p, attachments, metadata)
        rec = Recording(p, fleet, scenario, seed, faults, Trace.empty(scenario.ids), complete=indexed is not None)
        rec.metadata = {m.name: dict(m.metadata) for m in metadata}
        rejects = RejectCounter()
        injected: list[Fault] = []
        if indexed is not None:
            source: Iterator[RecordedMessage] = (
                RecordedMessage(c.topic, m.log_time, m.publish_time, m.sequence, m.data) for c, m in indexed.messages()
            )
        else:
            source = _scanned_messages(p, stats)
        for item in source:
            rec.messages[item.key] = rec.messages.get(item.key, 0) + 1
            env = receive(item.key, item.payload, rejects)
            if env is None:
                continue
            msg = env.msg
            if isinstance(msg, Steps | HostSteps):
                for batch in batches(msg):
                    for step in batch.steps:
                        rec.trace.add(step.truth())
                        rec.trace.add(step.state())
                        rec.trace.add(step.residual())
            elif isinstance(msg, Event):
                rec.events.append(msg)
            elif isinstance(msg, Summary):
                rec.summary = msg.data
            elif isinstance(msg, Report) and isinstance(raw := msg.data.get("injected"), dict):
                try:
                    injected.append(parse_fault(raw, scenario.ids, source=f"{p}: {item.key}"))
                except ScenarioError as e:
                    _log.warning("ignoring a malformed injected fault: %s", e)
    finally:
        if indexed is not None:
            indexed.close()
    # The scenario as it was run: the run's seed, its faults and those injected at run time.
    rec.faults = rec.faults + tuple(injected)
    rec.scenario = replace(rec.scenario, seed=rec.seed, faults=rec.faults)
    rec.trace.sort()
    rec.rejected = rejects.total
    rec.truncated_bytes = stats.truncated_bytes if indexed is None else 0
    return rec
