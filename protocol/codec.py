"""The msgpack codec: every payload on the wire is packed and strictly checked here.

A payload is one msgpack map::

    {"v": SCHEMA_VERSION, "type": "pose", "seq": 12, "ts": 1712.5, "body": {...}}

``type`` is one of :data:`TYPES`, ``seq`` the sender's message counter (>= 0),
``ts`` the sender's clock (s, finite) when it sent the message and ``body`` the fields of the
message dataclass by name, vectors as arrays. A batch of :class:`Steps` carries its
steps as rows (arrays of :data:`STEP_ROW` values, in that order), without field
names: a tenth of the bytes. :func:`decode` accepts nothing else: any other
version, type, field set, field type or row shape raises :class:`ProtocolError`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, get_args

import msgpack

from fdi.errors import ProtocolError, shown
from fdi.protocol.messages import (
    EVENT_KINDS,
    SCHEMA_VERSION,
    Clock,
    Command,
    CommandAction,
    Event,
    Flush,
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


# --------------------------------------------------------------------------- field checks


class _Mismatch(Exception):
    """A value does not have the expected type; ``expected`` says what was wanted."""

    def __init__(self, expected: str) -> None:
        super().__init__(expected)
        self.expected = expected


_Check = Callable[[object], object]


def _float(v: object) -> float:
    if type(v) is float:
        return v
    if isinstance(v, float):
        return float(v)
    if isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    raise _Mismatch("a float")


def _int(v: object) -> int:
    if isinstance(v, int) and not isinstance(v, bool):
        return int(v)
    raise _Mismatch("an int")


def _bool(v: object) -> bool:
    if isinstance(v, bool):
        return v
    raise _Mismatch("a bool")


def _str(v: object) -> str:
    if isinstance(v, str):
        return v
    raise _Mismatch("a string")


def _opt_str(v: object) -> str | None:
    if v is None or isinstance(v, str):
        return v
    raise _Mismatch("a string or nil")


def _vec(n: int) -> _Check:
    expected = f"an array of {n} floats"

    def check(v: object) -> tuple[float, ...]:
        if not isinstance(v, list | tuple) or len(v) != n:
            raise _Mismatch(expected)
        if all(type(e) is float for e in v):
            return tuple(v)
        try:
            return tuple(_float(e) for e in v)
        except _Mismatch:
            raise _Mismatch(expected) from None

    return check


def _seq_of(item: Callable[[object], object], expected: str) -> _Check:
    def check(v: object) -> tuple[object, ...]:
        if not isinstance(v, list | tuple):
            raise _Mismatch(expected)
        try:
            return tuple(item(e) for e in v)
        except _Mismatch:
            raise _Mismatch(expected) from None

    return check


def _choice(options: tuple[str, ...]) -> _Check:
    expected = "one of " + ", ".join(repr(o) for o in options)

    def check(v: object) -> str:
        if isinstance(v, str) and v in options:
            return v
        raise _Mismatch(expected)

    return check


def _json_value(v: object, where: str) -> None:
    if v is None or isinstance(v, bool | int | str):
        return
    if isinstance(v, float):
        return
    if isinstance(v, list | tuple):
        for i, e in enumerate(v):
            _json_value(e, f"{where}[{i}]")
        return
    if isinstance(v, dict):
        for k, e in v.items():
            if not isinstance(k, str):
                raise _Mismatch(f"a map with string keys at {where}, got key {_shown(k)}")
            _json_value(e, f"{where}.{k}")
        return
    raise _Mismatch(f"JSON-like data (nil, bool, int, float, string, array, map) at {where}, got {_shown(v)}")


def _json_dict(v: object) -> dict[str, object]:
    if not isinstance(v, dict):
        raise _Mismatch("a map")
    _json_value(v, "")
    return v


def _shown(v: object) -> str:
    return shown(v, 60, kind=True)


#: The fields of a :class:`Step` in a row of a :class:`Steps` batch (the robot is the batch's).
STEP_ROW: Final = (
    "k", "t", "x", "u_applied", "x_hat", "u", "ref", "innov", "nis", "measured", "truth_err",
    "age", "stale", "age_ms", "lag_ms",
)  # fmt: skip


def _row_checks() -> tuple[_Check, ...]:
    v2, v4 = _vec(2), _vec(4)
    kinds = {"k": _int, "age": _int, "stale": _int, "measured": _bool, "u_applied": v2, "u": v2, "innov": v2}
    kinds |= {"x": v4, "x_hat": v4, "ref": v4, "truth_err": v4}
    return tuple(kinds.get(name, _float) for name in STEP_ROW)


_ROW_CHECKS: Final = _row_checks()


#: The lengths of a step row's vectors (x, u_applied, x_hat, u, ref, innov, truth_err), and its exact types.
_ROW_VECTORS: Final = (4, 2, 4, 2, 4, 2, 4)
_INT, _FLOAT, _ARRAYS = {int}, {float}, {tuple, list}


def _exact_row(row: tuple[Any, ...] | list[Any]) -> tuple[object, ...] | None:
    """A row whose values all have their exact wire types, checked at once (4-5 times cheaper than
    :data:`_ROW_CHECKS` one by one: 39 against 177 us a batch of 10); None sends it through those checks."""
    if len(row) != len(STEP_ROW):
        return None
    k, t, x, ua, xh, u, ref, innov, nis, measured, terr, age, stale, age_ms, lag_ms = row
    vectors = (x, ua, xh, u, ref, innov, terr)
    if (
        set(map(type, (k, age, stale))) != _INT
        or type(measured) is not bool
        or not set(map(type, vectors)) <= _ARRAYS
        or tuple(map(len, vectors)) != _ROW_VECTORS
        or set(map(type, (t, nis, age_ms, lag_ms, *x, *ua, *xh, *u, *ref, *innov, *terr))) != _FLOAT
    ):
        return None
    return (k, t, tuple(x), tuple(ua), tuple(xh), tuple(u), tuple(ref), tuple(innov), nis, measured,
            tuple(terr), age, stale, age_ms, lag_ms)  # fmt: skip


def _step_rows(v: object) -> tuple[tuple[object, ...], ...]:
    """Steps (to encode) or rows (decoded) -> checked rows, one tuple of :data:`STEP_ROW` values each."""
    if not isinstance(v, list | tuple):
        raise _Mismatch("an array of step rows")
    rows = []
    for i, row in enumerate(v):
        if isinstance(row, Step):
            row = (row.k, row.t, row.x, row.u_applied, row.x_hat, row.u, row.ref, row.innov, row.nis,
                   row.measured, row.truth_err, row.age, row.stale, row.age_ms, row.lag_ms)  # fmt: skip
        if type(row) in (tuple, list) and (exact := _exact_row(row)) is not None:
            rows.append(exact)
            continue
        if not isinstance(row, list | tuple) or len(row) != len(STEP_ROW):
            raise _Mismatch(f"step rows of {len(STEP_ROW)} values ({', '.join(STEP_ROW)}); row {i} is {_shown(row)}")
        try:
            rows.append(tuple(check(e) for check, e in zip(_ROW_CHECKS, row, strict=True)))
        except _Mismatch as e:
            name = next(n for n, c, e2 in zip(STEP_ROW, _ROW_CHECKS, row, strict=True) if not _passes(c, e2))
            raise _Mismatch(f"step rows; row {i}, {name!r}: {e.expected}") from None
    return tuple(rows)


def _passes(check: _Check, value: object) -> bool:
    try:
        check(value)
    except _Mismatch:
        return False
    return True


def _make_steps(robot: str, rows: tuple[tuple[object, ...], ...]) -> Steps:
    return Steps(robot, tuple(Step(robot, *row) for row in rows))  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True)
class _Spec:
    """How one message type travels: its class, how a decoded body makes one, and its body fields in order."""

    name: str
    cls: type
    make: Callable[..., Message]
    fields: tuple[tuple[str, _Check], ...]
    names: frozenset[str]


def _spec(name: str, cls: type, *fields: tuple[str, _Check], make: Callable[..., Message] | None = None) -> _Spec:
    return _Spec(name, cls, make or cls, fields, frozenset(f for f, _ in fields))


_VEC2, _VEC4 = _vec(2), _vec(4)

_SPECS: Final[dict[str, _Spec]] = {
    s.name: s
    for s in (
        _spec(
            "pose",
            Pose,
            ("robot", _str),
            ("k", _int),
            ("t", _float),
            ("x", _VEC4),
            ("u_applied", _VEC2),
            ("x_hat", _VEC4),
            ("u", _VEC2),
        ),
        _spec("steps", Steps, ("robot", _str), ("steps", _step_rows), make=_make_steps),
        _spec(
            "event",
            Event,
            ("kind", _choice(EVENT_KINDS)),
            ("t", _float),
            ("robot", _opt_str),
            ("candidates", _seq_of(_str, "an array of strings")),
            ("signature", _seq_of(_int, "an array of ints")),
            ("channel", _opt_str),
            ("wall", _float),
        ),
        _spec(
            "command",
            Command,
            ("robot", _str),
            ("action", _choice(get_args(CommandAction))),
            ("fault", _json_dict),
        ),
        _spec("summary", Summary, ("fleet", _str), ("data", _json_dict)),
        _spec("progress", Progress, ("service", _str), ("t", _float), ("k", _int), ("alarms", _int), ("late", _int)),
        _spec("start", Start, ("t0", _float), ("clock", _choice(get_args(Clock)))),
        _spec("report", Report, ("service", _str), ("data", _json_dict)),
        _spec("flush", Flush, ("k", _int)),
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
        except _Mismatch as e:
            raise ProtocolError(
                f"cannot {verb} {spec.name} message: field {name!r}: expected {e.expected}, got {_shown(v)}"
            ) from None
    return values


def _check_seq(seq: object, verb: str) -> int:
    if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
        raise ProtocolError(f"cannot {verb} message: seq: expected an int >= 0, got {_shown(seq)}")
    return int(seq)


def _check_ts(ts: object, verb: str) -> float:
    try:
        out = _float(ts)
    except _Mismatch:
        out = math.nan
    if not math.isfinite(out):
        raise ProtocolError(f"cannot {verb} message: ts: expected a finite float, got {_shown(ts)}")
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
        raise ProtocolError(f"cannot decode payload: expected a msgpack map, got {_shown(obj)}")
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
        raise ProtocolError(f"cannot decode {spec.name} message: body: expected a map, got {_shown(body)}")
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

    def reject(self, key: str, err: ProtocolError) -> None:
        """Count one rejected payload received on ``key``."""
        n = self._counts.get(key, 0) + 1
        self._counts[key] = n
        if n == 1 or n % self._every == 0:
            self._log.warning("rejected payload #%d on %s: %s", n, key, err)

    def counts(self) -> dict[str, int]:
        """Rejections so far, per key (a copy)."""
        return dict(self._counts)

    @property
    def total(self) -> int:
        return sum(self._counts.values())
