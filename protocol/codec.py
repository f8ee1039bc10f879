"""The msgpack codec: every payload on the wire is packed and strictly checked here.

A payload is one msgpack map::

    {"v": SCHEMA_VERSION, "type": "pose", "seq": 12, "ts": 1712.5, "body": {...}}

``type`` is one of :data:`TYPES`, ``seq`` the sender's message counter (>= 0),
``ts`` the sender's clock (s, finite) when it sent the message and ``body`` the fields of the
message dataclass by name, vectors as arrays. A batch of :class:`Steps` carries its
steps as rows (arrays of :data:`~fdi.protocol.fields.STEP_ROW` values, in that order),
without field names: a tenth of the bytes; a host's batch (:class:`HostSteps`) carries
its columns as little-endian int64 and float64 bytes. :func:`decode` accepts nothing
else: any other version, type, field set, field type or row shape raises
:class:`ProtocolError` (how each field is checked: :mod:`fdi.protocol.fields`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final, get_args

import msgpack
import numpy as np

from fdi.errors import ProtocolError
from fdi.protocol.fields import (
    Check,
    Mismatch,
    as_float,
    as_int,
    as_opt_float,
    as_opt_str,
    as_str,
    choice,
    float_columns,
    int_columns,
    json_dict,
    make_host_steps,
    make_steps,
    seq_of,
    shown_value,
    step_rows,
    vec,
)
from fdi.protocol.messages import (
    EVENT_KINDS,
    SCHEMA_VERSION,
    Clock,
    Command,
    CommandAction,
    Event,
    Flush,
    HostSteps,
    Message,
    Pose,
    Progress,
    Report,
    Start,
    Step,
    Steps,
    Summary,
)

__all__ = ["SCHEMA_VERSION", "TYPES", "Envelope", "ProtocolError", "RejectCounter", "decode", "encode"]


@dataclass(frozen=True, slots=True)
class Envelope:
    """A decoded payload: schema version, sender's counter and send time, and the message."""

    version: int
    seq: int
    send_time: float
    msg: Message


@dataclass(frozen=True, slots=True)
class _Spec:
    """How one message type travels: its class, how a decoded body makes one, and its body fields in order."""

    name: str
    cls: type
    make: Callable[..., Message]
    fields: tuple[tuple[str, Check], ...]
    names: frozenset[str]


def _spec(name: str, cls: type, *fields: tuple[str, Check], make: Callable[..., Message] | None = None) -> _Spec:
    return _Spec(name, cls, make or cls, fields, frozenset(f for f, _ in fields))


_VEC2, _VEC4 = vec(2), vec(4)

_SPECS: Final[dict[str, _Spec]] = {
    s.name: s
    for s in (
        _spec(
            "pose",
            Pose,
            ("robot", as_str),
            ("k", as_int),
            ("t", as_float),
            ("x", _VEC4),
            ("u_applied", _VEC2),
            ("x_hat", _VEC4),
            ("u", _VEC2),
        ),
        _spec("steps", Steps, ("robot", as_str), ("steps", step_rows), make=make_steps),
        _spec(
            "host_steps",
            HostSteps,
            ("host", as_str),
            ("robots", seq_of(as_str, "an array of strings")),
            ("ints", int_columns),
            ("floats", float_columns),
            make=make_host_steps,
        ),
        _spec(
            "event",
            Event,
            ("kind", choice(EVENT_KINDS)),
            ("t", as_float),
            ("robot", as_opt_str),
            ("candidates", seq_of(as_str, "an array of strings")),
            ("signature", seq_of(as_int, "an array of ints")),
            ("channel", as_opt_str),
            ("wall", as_float),
            ("onset", as_opt_float),
            ("size", seq_of(as_float, "an array of floats")),
        ),
        _spec(
            "command",
            Command,
            ("robot", as_str),
            ("action", choice(get_args(CommandAction))),
            ("fault", json_dict),
        ),
        _spec("summary", Summary, ("fleet", as_str), ("data", json_dict)),
        _spec(
            "progress",
            Progress,
            ("service", as_str),
            ("t", as_float),
            ("k", as_int),
            ("alarms", as_int),
            ("late", as_int),
        ),
        _spec("start", Start, ("t0", as_float), ("clock", choice(get_args(Clock)))),
        _spec("report", Report, ("service", as_str), ("data", json_dict)),
        _spec("flush", Flush, ("k", as_int)),
    )
}

#: The message type names on the wire.
TYPES: Final = tuple(_SPECS)

#: Each message class's type name (the one table, ``_SPECS``, read the other way).
_TYPE_OF: Final[dict[type, str]] = {s.cls: s.name for s in _SPECS.values()}

_TOP_KEYS: Final = frozenset({"v", "type", "seq", "ts", "body"})


def _check_body(spec: _Spec, body: dict[object, object], verb: str) -> list[object]:
    keys = body.keys()
    if keys != spec.names:
        missing = sorted(spec.names - keys)
        extra = sorted(repr(k) for k in keys - spec.names)
        parts = []
        if missing:
            parts.append("missing field(s) " + ", ".join(repr(m) for m in missing))
        if extra:
            parts.append("unexpected field(s) " + ", ".join(extra))
        raise ProtocolError(f"cannot {verb} {spec.name} message: {'; '.join(parts)}")
    values: list[object] = []
    for name, check in spec.fields:
        v = body[name]
        try:
            values.append(check(v))
        except Mismatch as e:
            raise ProtocolError(
                f"cannot {verb} {spec.name} message: field {name!r}: expected {e.expected}, got {shown_value(v)}"
            ) from None
    return values


def _check_seq(seq: object, verb: str) -> int:
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ProtocolError(f"cannot {verb} message: seq: expected an int >= 0, got {shown_value(seq)}")
    return int(seq)


def _check_ts(ts: object, verb: str) -> float:
    try:
        out = as_float(ts)
    except Mismatch:
        out = math.nan
    if not math.isfinite(out):
        raise ProtocolError(f"cannot {verb} message: ts: expected a finite float, got {shown_value(ts)}")
    return out


# --------------------------------------------------------------------------- codec


def encode(msg: Message, seq: int, send_time: float) -> bytes:
    """Pack a message into one payload.

    Parameters
    ----------
    msg : the message (any member of :data:`fdi.protocol.messages.Message`).
    seq : the sender's message counter, >= 0.
    send_time : the sender's clock (s, finite) when it sends the message.

    Returns
    -------
    bytes
        The msgpack payload; :func:`decode` gives back an equal message.

    Notes
    -----
    Fields go through the same checks as in :func:`decode` (numpy floats become
    floats), so whatever ``encode`` accepts, ``decode`` accepts.
    """
    name = _TYPE_OF.get(type(msg))
    if name is None:
        raise ProtocolError(f"cannot encode {type(msg).__name__}: not a protocol message")
    spec = _SPECS[name]
    values = _check_body(spec, {f: getattr(msg, f) for f in spec.names}, "encode")
    body = {f: v for (f, _), v in zip(spec.fields, values, strict=True)}
    top = {
        "v": SCHEMA_VERSION,
        "type": name,
        "seq": _check_seq(seq, "encode"),
        "ts": _check_ts(send_time, "encode"),
        "body": body,
    }
    try:
        out: bytes = msgpack.packb(top, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as e:
        raise ProtocolError(f"cannot encode {name} message: {e}") from e
    return out


def decode(payload: bytes | bytearray | memoryview) -> Envelope:
    """Unpack and validate one payload.

    Parameters
    ----------
    payload : the bytes received.

    Returns
    -------
    Envelope
        Version, counter, send time and the message (vectors as tuples, ints
        accepted where floats are expected, NaN kept).

    Raises
    ------
    ProtocolError
        On anything but a complete, valid payload of this schema version.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise ProtocolError(f"cannot decode payload: expected bytes, got {type(payload).__name__}")
    try:
        obj = msgpack.unpackb(payload, raw=False, use_list=True, strict_map_key=True)
    except Exception as e:  # msgpack documents that unpackb may raise anything on bad input
        raise ProtocolError(f"cannot decode payload ({len(payload)} bytes): not valid msgpack: {e}") from e
    if not isinstance(obj, dict):
        raise ProtocolError(f"cannot decode payload: expected a msgpack map, got {shown_value(obj)}")
    version = obj.get("v")
    if not isinstance(version, int) or isinstance(version, bool) or version != SCHEMA_VERSION:
        raise ProtocolError(f"cannot decode payload: schema version {version!r} is not {SCHEMA_VERSION}")
    keys = obj.keys()
    if keys != _TOP_KEYS:
        missing = ", ".join(repr(k) for k in sorted(_TOP_KEYS - keys))
        extra = ", ".join(sorted(repr(k) for k in keys - _TOP_KEYS))
        detail = "; ".join(p for p in (missing and f"missing {missing}", extra and f"unexpected {extra}") if p)
        raise ProtocolError(f"cannot decode payload: top-level keys: {detail}")
    kind = obj["type"]
    spec = _SPECS.get(kind) if isinstance(kind, str) else None
    if spec is None:
        raise ProtocolError(f"cannot decode payload: unknown message type {kind!r} (known: {', '.join(TYPES)})")
    seq = _check_seq(obj["seq"], "decode")
    ts = _check_ts(obj["ts"], "decode")
    body = obj["body"]
    if not isinstance(body, dict):
        raise ProtocolError(f"cannot decode {spec.name} message: body: expected a map, got {shown_value(body)}")
    return Envelope(SCHEMA_VERSION, seq, ts, spec.make(*_check_body(spec, body, "decode")))


def same_message(a: Message, b: Message) -> bool:
    """Whether two messages are equal, NaN equal to NaN (for round-trip checks)."""
    if type(a) is not type(b):
        return False
    spec = _SPECS[_TYPE_OF[type(a)]]
    return all(_same(getattr(a, f), getattr(b, f)) for f, _ in spec.fields)


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, tuple | list) and isinstance(b, tuple | list):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray) and isinstance(b, np.ndarray):
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f"))
    if isinstance(a, Step) and isinstance(b, Step):
        return all(_same(getattr(a, f), getattr(b, f)) for f in Step.__slots__)
    return type(a) is type(b) and a == b


# --------------------------------------------------------------------------- rejects

_log = logging.getLogger(__name__)


class RejectCounter:
    """Counts rejected payloads per key expression and logs them without flooding.

    The first rejection on a key is logged at WARNING, then every ``every``-th.

    Parameters
    ----------
    every : log one rejection in this many per key after the first.
    logger : where to log (this module's logger by default).
    """

    def __init__(self, every: int = 100, logger: logging.Logger | None = None) -> None:
        if every < 1:
            raise ValueError(f"every: expected an int >= 1, got {every!r}")
        self._every = every
        self._log = logger if logger is not None else _log
        self._counts: dict[str, int] = {}

    def _count(self, key: str) -> int:
        n = self._counts[key] = self._counts.get(key, 0) + 1
        return n

    def reject(self, key: str, err: ProtocolError) -> None:
        """Count one rejected payload received on ``key``."""
        n = self._count(key)
        if n == 1 or n % self._every == 0:
            self._log.warning("rejected payload #%d on %s: %s", n, key, err)

    def refuse(self, key: str, why: str) -> None:
        """Count a command received on ``key`` that decoded but asks for what cannot be done; logged every time
        (commands are few, and each names what was refused)."""
        self._log.error("refused command #%d on %s: %s", self._count(key), key, why)

    def counts(self) -> dict[str, int]:
        """Rejections so far, per key (a copy)."""
        return dict(self._counts)

    @property
    def total(self) -> int:
        return sum(self._counts.values())
