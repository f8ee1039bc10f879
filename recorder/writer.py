"""Writing a recording: the run's payloads, as they came off the wire, into one MCAP file."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from fdi.errors import RecordingError
from fdi.protocol.messages import SCHEMA_VERSION
from fdi.recorder.format import (
    CHUNK_SIZE,
    LIBRARY,
    MAX_CHUNK_AGE_NS,
    MESSAGE_ENCODING,
    RUN_METADATA,
    SCENARIO_ATTACHMENT,
    U32,
)

__all__ = ["RecordingWriter", "write_run_header"]


class RecordingWriter:
    """Writes one recording file; a context manager that finishes the file on exit.

    Parameters
    ----------
    path : the ``.mcap`` file to create (replaced if it exists).
    chunk_size : uncompressed bytes after which a chunk is finished.
    max_chunk_age_ns : log-time span after which a chunk is finished even if
        small (None: only by size), so a quiet run still reaches the disk.
    compression : chunk compression: lz4 by default. A host's columns of floats (the recorder's bulk) compress
        1.49 times with lz4 at 485 MB/s and 1.72 times with mcap's zstd (level 3) at 99 MB/s; compressing was
        54-60 % of the recorder's CPU on a 2,000-robot fleet with zstd (docs/scale.md, ``benchmarks/profile_fleet.py``).

    Notes
    -----
    Every finished chunk (and every metadata or attachment record) is flushed
    to the operating system right away. Nothing is fsynced: a killed process
    loses only the chunk in progress, a power cut may lose more.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        chunk_size: int = CHUNK_SIZE,
        max_chunk_age_ns: int | None = MAX_CHUNK_AGE_NS,
        compression: CompressionType = CompressionType.LZ4,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size: expected an int >= 1, got {chunk_size!r}")
        self.path = Path(path)
        try:
            self._file: BinaryIO = open(self.path, "wb")  # noqa: SIM115  (closed by close())
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot create: {e.strerror}") from e
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=compression)
            self._writer.start(profile="", library=LIBRARY)
            self._file.flush()
        except BaseException:
            self._file.close()
            raise
        self._max_age = max_chunk_age_ns
        self._channels: dict[str, int] = {}
        self._pos = self._file.tell()
        self._chunk_start: int | None = None
        self._messages = 0
        self._durable = 0
        self._chunks = 0
        self._closed = False

    # -- context manager

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- counters

    @property
    def messages(self) -> int:
        """Messages written so far."""
        return self._messages

    @property
    def durable_messages(self) -> int:
        """Messages in finished chunks: what survives if the process is killed now."""
        return self._durable

    @property
    def chunks(self) -> int:
        """Chunks finished so far."""
        return self._chunks

    @property
    def channels(self) -> dict[str, int]:
        """Channel id per key expression (a copy)."""
        return dict(self._channels)

    # -- writing

    def _check_open(self) -> None:
        if self._closed:
            raise RecordingError(f"{self.path}: recording is closed")

    def _sync(self) -> bool:
        """Push whatever the MCAP writer emitted to the OS; True if it emitted something."""
        pos = self._file.tell()
        if pos == self._pos:
            return False
        self._file.flush()
        self._pos = pos
        return True

    def channel(self, key: str) -> int:
        """The channel id of ``key``, registered on first use."""
        cid = self._channels.get(key)
        if cid is None:
            self._check_open()
            cid = self._writer.register_channel(topic=key, message_encoding=MESSAGE_ENCODING, schema_id=0)
            self._channels[key] = cid
        return cid

    def write(self, key: str, payload: bytes, log_time_ns: int, publish_time_ns: int, sequence: int) -> None:
        """Record one payload received on ``key``.

        Parameters
        ----------
        key : the key expression it came on (one channel per key).
        payload : the msgpack bytes as received.
        log_time_ns : when the recorder received it (ns).
        publish_time_ns : when the sender sent it (ns).
        sequence : the sender's counter (stored modulo 2**32, as MCAP has 32 bits).
        """
        self._check_open()
        if log_time_ns < 0 or publish_time_ns < 0:
            raise RecordingError(f"{self.path}: times must be >= 0 ns, got {log_time_ns}, {publish_time_ns}")
        cid = self.channel(key)
        self._writer.add_message(
            channel_id=cid,
            log_time=log_time_ns,
            data=bytes(payload),
            publish_time=publish_time_ns,
            sequence=sequence % U32,
        )
        self._messages += 1
        if self._sync():
            self._chunk_finished()
            return
        if self._chunk_start is None:
            self._chunk_start = log_time_ns
        elif self._max_age is not None and log_time_ns - self._chunk_start >= self._max_age:
            self.flush()

    def _chunk_finished(self) -> None:
        self._chunks += 1
        self._durable = self._messages
        self._chunk_start = None

    def flush(self) -> None:
        """Finish the chunk in progress now and push it to the OS."""
        self._check_open()
        had = self._messages > self._durable
        self._writer.flush()
        self._pos = self._file.tell()
        if had:
            self._chunk_finished()

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Add a metadata record (string to string)."""
        self._check_open()
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise RecordingError(f"{self.path}: metadata {name!r}: keys and values must be strings, not at {bad!r}")
        self._writer.add_metadata(name=name, data=dict(data))
        self._sync()

    def add_attachment(
        self, name: str, data: bytes, media_type: str, *, log_time_ns: int = 0, create_time_ns: int = 0
    ) -> None:
        """Add an attachment (a named blob)."""
        self._check_open()
        self._writer.add_attachment(
            create_time=create_time_ns, log_time=log_time_ns, name=name, media_type=media_type, data=bytes(data)
        )
        self._sync()

    def close(self) -> None:
        """Finish the file (last chunk, summary, indexes, footer) and close it; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()


def write_run_header(
    writer: RecordingWriter,
    fleet: str,
    scenario_toml: str,
    seed: int,
    faults: list[dict[str, object]],
    *,
    scenario_name: str | None = None,
) -> None:
    """Store what a run was: the scenario text, fleet, seed and injected faults.

    Parameters
    ----------
    writer : the recording, right after it was opened.
    fleet : the fleet name of the key expressions.
    scenario_toml : the scenario file's text, stored as ``scenario.toml``.
    seed : the seed the run used (may differ from the scenario's).
    faults : the injected faults as ``[[faults]]`` tables (``Fault.as_dict()``).
    scenario_name : the scenario's name; read from the TOML ``name`` when None.
    """
    if scenario_name is None:
        try:
            name = tomllib.loads(scenario_toml).get("name", "scenario")
        except tomllib.TOMLDecodeError as e:
            raise RecordingError(f"{writer.path}: scenario text is not valid TOML: {e}") from e
        scenario_name = name if isinstance(name, str) else "scenario"
    try:
        faults_json = json.dumps(faults, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise RecordingError(f"{writer.path}: faults are not JSON-able: {e}") from e
    writer.add_attachment(SCENARIO_ATTACHMENT, scenario_toml.encode(), "application/toml")
    writer.add_metadata(
        RUN_METADATA,
        {
            "fleet": fleet,
            "scenario_name": scenario_name,
            "seed": str(seed),
            "faults_json": faults_json,
            "schema_version": str(SCHEMA_VERSION),
        },
    )
