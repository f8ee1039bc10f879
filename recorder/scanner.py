"""Scanning a recording record by record: every finished chunk of any file, even one whose writer was killed."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Final

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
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

from fdi.errors import RecordingError
from fdi.recorder.format import FOOTER_LENGTH, MAGIC, RECORD_HEAD

__all__ = ["DAMAGE", "ScanStats", "has_footer", "scan"]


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
DAMAGE: Final = (McapError, struct.error, ValueError, EOFError, RuntimeError, zstandard.ZstdError)


def has_footer(path: str | Path) -> bool:
    """Whether the file ends with a footer record and the closing magic (a properly closed file)."""
    p = Path(path)
    tail = len(MAGIC) + RECORD_HEAD.size + FOOTER_LENGTH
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
    opcode, length = RECORD_HEAD.unpack_from(data)
    return data.endswith(MAGIC) and opcode == Opcode.FOOTER and length == FOOTER_LENGTH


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
            head = f.read(RECORD_HEAD.size)
            if len(head) < RECORD_HEAD.size:
                st.stopped = f"incomplete record head at byte {pos}" if head else "file ends without a footer"
                return
            opcode, length = RECORD_HEAD.unpack(head)
            if length > st.size - pos - RECORD_HEAD.size:
                st.stopped = f"incomplete record (opcode 0x{opcode:02x}, {length} bytes) at byte {pos}"
                return
            body = f.read(length)
            try:
                records = _parse(opcode, body, chunks)
            except DAMAGE as e:
                st.stopped = f"damaged record (opcode 0x{opcode:02x}) at byte {pos}: {e}"
                return
            pos += RECORD_HEAD.size + length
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
