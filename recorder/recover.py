"""Recovering a recording whose writer was killed: rebuild a properly closed file from what survived."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

from mcap.records import Attachment, Channel, Header, McapRecord, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from fdi.errors import RecordingError
from fdi.recorder.format import CHUNK_SIZE, LIBRARY
from fdi.recorder.scanner import ScanStats, scan

__all__ = ["RecoverReport", "recover"]


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What :func:`recover` kept: messages, channels, attachments and metadata records,
    the source's complete chunks, and the bytes at its end it had to drop."""

    messages: int
    channels: int
    chunks_ok: int
    truncated_bytes: int
    attachments: int = 0
    metadata: int = 0

    def describe(self, dst: Path) -> str:
        """One line on what was kept in ``dst`` (``fdi recover`` prints it)."""
        return (
            f"wrote {dst}: {self.messages} messages on {self.channels} channels from {self.chunks_ok} complete chunks "
            f"({self.truncated_bytes} bytes of an unfinished record dropped)"
        )


def recover(src: str | Path, dst: str | Path, *, chunk_size: int = CHUNK_SIZE) -> RecoverReport:
    """Rewrite every complete record of ``src`` into a new, properly closed ``dst``.

    Parameters
    ----------
    src : a recording, typically without footer (its writer was killed).
    dst : the file to write (replaced if it exists; must not be ``src``).
    chunk_size : chunk size of the new file.

    Returns
    -------
    RecoverReport

    Notes
    -----
    ``src`` is streamed record by record and the copy stops cleanly at the first
    incomplete or damaged record; channels, schemas, messages, metadata and
    attachments are written again in file order by a fresh writer, which then
    writes the summary, indexes and footer. A closed file is copied whole.
    """
    s, d = Path(src), Path(dst)
    if d.exists() and s.exists() and os.path.samefile(s, d):
        raise RecordingError(f"{d}: recover would overwrite its source; choose another destination")
    stats = ScanStats()
    records = scan(s, stats)
    first = next(records, None)  # raises RecordingError before dst is created if src is not MCAP
    profile = first.profile if isinstance(first, Header) else ""
    rest: Iterable[McapRecord] = records if first is None or isinstance(first, Header) else chain([first], records)
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    messages = attachments = metadata = 0
    with open(d, "wb") as f:
        writer = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        writer.start(profile=profile, library=f"{LIBRARY} (recovered)")
        for record in rest:
            if isinstance(record, Schema):
                if record.id not in schemas:
                    schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.id not in channels:
                    schema_id = schemas.get(record.schema_id, 0) if record.schema_id else 0
                    channels[record.id] = writer.register_channel(
                        topic=record.topic,
                        message_encoding=record.message_encoding,
                        schema_id=schema_id,
                        metadata=dict(record.metadata),
                    )
            elif isinstance(record, Message):
                cid = channels.get(record.channel_id)
                if cid is None:
                    continue  # a message before its channel: not produced by a valid writer
                writer.add_message(
                    channel_id=cid,
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                messages += 1
            elif isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                metadata += 1
            elif isinstance(record, Attachment):
                writer.add_attachment(
                    create_time=record.create_time,
                    log_time=record.log_time,
                    name=record.name,
                    media_type=record.media_type,
                    data=record.data,
                )
                attachments += 1
        writer.finish()
    return RecoverReport(
        messages=messages,
        channels=len(channels),
        chunks_ok=stats.chunks_ok,
        truncated_bytes=stats.truncated_bytes,
        attachments=attachments,
        metadata=metadata,
    )
