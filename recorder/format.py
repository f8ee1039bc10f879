"""The recording format: what an fdi MCAP file holds, and the constants its writer and readers share.

A recording holds one schema-less msgpack channel per key expression, the
payloads exactly as they came off the wire, an attachment ``scenario.toml`` with
the scenario text and a metadata record ``fdi`` (fleet, scenario name, seed, the
injected faults as JSON and the schema version). Chunks are small (64 KiB) and
each finished chunk is pushed to the operating system at once, so a writer killed
with SIGKILL loses at most the chunk it was filling; ``fdi.recorder.scanner``
reads such a file record by record and stops cleanly at the first incomplete one.
"""

from __future__ import annotations

import struct
from typing import Final

from mcap.well_known import MessageEncoding

__all__ = [
    "CHUNK_SIZE",
    "FOOTER_LENGTH",
    "LIBRARY",
    "MAGIC",
    "MAX_CHUNK_AGE_NS",
    "MESSAGE_ENCODING",
    "RECORD_HEAD",
    "RUN_METADATA",
    "SCENARIO_ATTACHMENT",
    "U32",
]

#: Payloads are stored as they travelled.
MESSAGE_ENCODING: Final = MessageEncoding.MessagePack
#: Uncompressed bytes after which a chunk is finished (and reaches the disk).
CHUNK_SIZE: Final = 64 * 1024
#: Log-time span (ns) after which a chunk is finished even if it is small.
MAX_CHUNK_AGE_NS: Final = 1_000_000_000
#: The attachment holding the scenario's TOML text.
SCENARIO_ATTACHMENT: Final = "scenario.toml"
#: The metadata record describing the run.
RUN_METADATA: Final = "fdi"
#: The ``library`` of the MCAP header.
LIBRARY: Final = "fdi-recorder"
#: MCAP's magic bytes, at both ends of a file.
MAGIC: Final = b"\x89MCAP0\r\n"
#: Opcode and length in front of every record.
RECORD_HEAD: Final = struct.Struct("<BQ")
#: Body length of a footer record.
FOOTER_LENGTH: Final = 8 + 8 + 4
#: MCAP sequence numbers have 32 bits.
U32: Final = 2**32
