"""MCAP recording files: writing a run's payloads and scanning the records of any file, even a cut one.

A recording holds one schema-less msgpack channel per key expression, the
payloads exactly as they came off the wire, an attachment ``scenario.toml`` with
the scenario text and a metadata record ``fdi`` (fleet, scenario name, seed and
the injected faults as JSON). Chunks are small (64 KiB) and each finished chunk
is pushed to the operating system at once, so a writer killed with SIGKILL loses
at most the chunk it was filling; :func:`scan` reads such a file record by record
and stops cleanly at the first incomplete one.
"""

from __future__ import annotations

import json
import struct
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, Final

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

from protocol.messages import SCHEMA_VERSION

__all__ = [
    "CHUNK_SIZE",
    "MAGIC",
    "MESSAGE_ENCODING",
    "RUN_METADATA",
    "SCENARIO_ATTACHMENT",
    "IndexedReader",
    "RecordingError",
    "RecordingWriter",
    "ScanStats",
    "has_footer",
    "scan",
    "write_run_header",
]

MESSAGE_ENCODING: Final = MessageEncoding.MessagePack
#: Uncompressed bytes after which a chunk is finished (and reaches the disk).
CHUNK_SIZE: Final = 64 * 1024
#: Log-time span (ns) after which a chunk is finished even if it is small.
MAX_CHUNK_AGE_NS: Final = 1_000_000_000
SCENARIO_ATTACHMENT: Final = "scenario.toml"
RUN_METADATA: Final = "fdi"
LIBRARY: Final = "fdi-recorder"
MAGIC: Final = b"\x89MCAP0\r\n"

_U32: Final = 2**32
_RECORD_HEAD: Final = struct.Struct("<BQ")
_FOOTER_LENGTH: Final = 8 + 8 + 4


class RecordingError(ValueError):
    """A recording cannot be read or written; the message names the file."""


# --------------------------------------------------------------------------- writing


class RecordingWriter:
    """Writes one recording file; a context manager that finishes the file on exit.

    Parameters
    ----------
    path : the ``.mcap`` file to create (replaced if it exists).
    chunk_size : uncompressed bytes after which a chunk is finished.
    max_chunk_age_ns : log-time span after which a chunk is finished even if
        small (None: only by size), so a quiet run still reaches the disk.
    compression : chunk compression (zstd by default).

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
        compression: CompressionType = CompressionType.ZSTD,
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
            sequence=sequence % _U32,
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


# --------------------------------------------------------------------------- scanning


@dataclass(slots=True)
class ScanStats:
    """What a :func:`scan` found: filled in while it runs, final once it is exhausted.

    ``good_bytes`` is the offset just after the last complete record, ``size``
    the file size, ``footer`` whether the file ended properly and ``stopped``
    why the scan stopped early (None when it read the whole file).
    """

    size: int = 0
    good_bytes: int = 0
    chunks_ok: int = 0
    footer: bool = False
    stopped: str | None = None

    @property
    def truncated_bytes(self) -> int:
        return self.size - self.good_bytes


# Errors a complete but damaged record can raise while mcap parses it.
_DAMAGE: Final = (McapError, struct.error, ValueError, EOFError, RuntimeError, zstandard.ZstdError)


def has_footer(path: str | Path) -> bool:
    """Whether the file ends with a footer record and the closing magic (a properly closed file)."""
    p = Path(path)
    tail = len(MAGIC) + _RECORD_HEAD.size + _FOOTER_LENGTH
    try:
        with open(p, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            if size < len(MAGIC) + tail:
                return False
            f.seek(size - tail)
            data = f.read(tail)
    except OSError as e:
        raise RecordingError(f"{p}: cannot read: {e.strerror}") from e
    opcode, length = _RECORD_HEAD.unpack_from(data)
    return data.endswith(MAGIC) and opcode == Opcode.FOOTER and length == _FOOTER_LENGTH


def _parse(opcode: int, body: bytes, chunks: bool) -> list[McapRecord]:
    stream = ReadDataStream(BytesIO(body))
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    if opcode == Opcode.CHUNK:
        if not chunks:
            return []
        return list(breakup_chunk(Chunk.read(stream), validate_crc=True))
    if opcode == Opcode.CHANNEL:
        return [Channel.read(stream)]
    if opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    if opcode == Opcode.METADATA:
        return [Metadata.read(stream)]
    if opcode == Opcode.ATTACHMENT:
        return [Attachment.read(stream)]
    if opcode == Opcode.HEADER:
        return [Header.read(stream)]
    if opcode == Opcode.DATA_END:
        return [DataEnd.read(stream)]
    if opcode == Opcode.FOOTER:
        return [Footer.read(stream)]
    return []  # indexes, statistics, summary offsets: rebuilt by any writer


def scan(path: str | Path, stats: ScanStats | None = None, *, chunks: bool = True) -> Iterator[McapRecord]:
    """Every record of an MCAP file in file order, chunks opened, up to the first incomplete one.

    Parameters
    ----------
    path : the file; it may lack its end (a killed writer) or be cut anywhere.
    stats : filled in as the scan goes (see :class:`ScanStats`).
    chunks : open chunks (False skips them: metadata and attachments only).

    Yields
    ------
    McapRecord
        Header, Schema, Channel, Message, Metadata, Attachment, DataEnd and
        Footer records; the records of a chunk only if the whole chunk is there
        and its CRC matches. Index and summary records are skipped.

    Notes
    -----
    A record is read only if its 9-byte head and all ``length`` bytes it
    announces are in the file, so a huge length from a cut file never turns
    into a huge allocation.
    """
    st = stats if stats is not None else ScanStats()
    p = Path(path)
    try:
        f = open(p, "rb")  # noqa: SIM115  (closed in finally, across yields)
    except OSError as e:
        raise RecordingError(f"{p}: cannot read: {e.strerror}") from e
    try:
        f.seek(0, 2)
        st.size = f.tell()
        f.seek(0)
        if f.read(len(MAGIC)) != MAGIC:
            raise RecordingError(f"{p}: not an MCAP file (bad magic)")
        pos = st.good_bytes = len(MAGIC)
        while True:
            head = f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                st.stopped = f"incomplete record head at byte {pos}" if head else "file ends without a footer"
                return
            opcode, length = _RECORD_HEAD.unpack(head)
            if length > st.size - pos - _RECORD_HEAD.size:
                st.stopped = f"incomplete record (opcode 0x{opcode:02x}, {length} bytes) at byte {pos}"
                return
            body = f.read(length)
            try:
                records = _parse(opcode, body, chunks)
            except _DAMAGE as e:
                st.stopped = f"damaged record (opcode 0x{opcode:02x}) at byte {pos}: {e}"
                return
            pos += _RECORD_HEAD.size + length
            st.good_bytes = pos
            if opcode == Opcode.CHUNK:
                st.chunks_ok += 1
            yield from records
            if opcode == Opcode.FOOTER:
                if f.read(len(MAGIC)) == MAGIC:
                    st.good_bytes = pos + len(MAGIC)
                    st.footer = True
                else:
                    st.stopped = "footer without closing magic"
                return
    finally:
        f.close()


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
            if isinstance(e, _DAMAGE) and not isinstance(e, RecordingError):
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
        except _DAMAGE as e:
            raise self._error(e) from e

    def attachments(self) -> list[Attachment]:
        try:
            return list(self._reader.iter_attachments())
        except _DAMAGE as e:
            raise self._error(e) from e

    def metadata(self) -> list[Metadata]:
        try:
            return list(self._reader.iter_metadata())
        except _DAMAGE as e:
            raise self._error(e) from e
