"""How each field of a wire message is checked: scalars, vectors, JSON maps, the rows of a robot's
batch and the columns of a host's batch.

A check takes the value as the sender has it (to encode) or as msgpack gave it back
(to decode) and returns what goes on the wire or into the message, or raises
:class:`Mismatch` saying what was expected; :mod:`fdi.protocol.codec` adds the
message and the field to the error.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Final

import numpy as np

from fdi.errors import ProtocolError, shown
from fdi.protocol.messages import HOST_INTS, HOST_WIDTHS, HostSteps, Step, Steps

__all__ = [
    "STEP_ROW", "Check", "Mismatch", "as_bool", "as_float", "as_int", "as_opt_float", "as_opt_str", "as_str", "choice",
    "float_columns", "int_columns", "json_dict", "make_host_steps", "make_steps", "seq_of", "shown_value",
    "step_rows", "vec",
]  # fmt: skip


class Mismatch(Exception):
    """A value does not have the expected type; ``expected`` says what was wanted."""

    def __init__(self, expected: str) -> None:
        super().__init__(expected)
        self.expected = expected


Check = Callable[[object], object]


def as_float(v: object) -> float:
    if type(v) is float:
        return v
    if isinstance(v, float):
        return float(v)
    if isinstance(v, int) and not isinstance(v, bool):
        return float(v)
    raise Mismatch("a float")


def as_int(v: object) -> int:
    if isinstance(v, int) and not isinstance(v, bool):
        return int(v)
    raise Mismatch("an int")


def as_bool(v: object) -> bool:
    if isinstance(v, bool):
        return v
    raise Mismatch("a bool")


def as_str(v: object) -> str:
    if isinstance(v, str):
        return v
    raise Mismatch("a string")


def as_opt_float(v: object) -> float | None:
    return None if v is None else as_float(v)


def as_opt_str(v: object) -> str | None:
    if v is None or isinstance(v, str):
        return v
    raise Mismatch("a string or nil")


def vec(n: int) -> Check:
    expected = f"an array of {n} floats"

    def check(v: object) -> tuple[float, ...]:
        if not isinstance(v, list | tuple) or len(v) != n:
            raise Mismatch(expected)
        if all(type(e) is float for e in v):
            return tuple(v)
        try:
            return tuple(as_float(e) for e in v)
        except Mismatch:
            raise Mismatch(expected) from None

    return check


def seq_of(item: Callable[[object], object], expected: str) -> Check:
    def check(v: object) -> tuple[object, ...]:
        if not isinstance(v, list | tuple):
            raise Mismatch(expected)
        try:
            return tuple(item(e) for e in v)
        except Mismatch:
            raise Mismatch(expected) from None

    return check


def choice(options: tuple[str, ...]) -> Check:
    expected = "one of " + ", ".join(repr(o) for o in options)

    def check(v: object) -> str:
        if isinstance(v, str) and v in options:
            return v
        raise Mismatch(expected)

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
                raise Mismatch(f"a map with string keys at {where}, got key {shown_value(k)}")
            _json_value(e, f"{where}.{k}")
        return
    raise Mismatch(f"JSON-like data (nil, bool, int, float, string, array, map) at {where}, got {shown_value(v)}")


def json_dict(v: object) -> dict[str, object]:
    if not isinstance(v, dict):
        raise Mismatch("a map")
    _json_value(v, "")
    return v


def shown_value(v: object) -> str:
    return shown(v, 60, kind=True)


#: The fields of a :class:`Step` in a row of a :class:`Steps` batch (the robot is the batch's).
STEP_ROW: Final = (
    "k", "t", "x", "u_applied", "x_hat", "u", "ref", "innov", "nis", "measured", "truth_err",
    "age", "stale", "age_ms", "lag_ms",
)  # fmt: skip


def _row_checks() -> tuple[Check, ...]:
    v2, v4 = vec(2), vec(4)
    kinds = {"k": as_int, "age": as_int, "stale": as_int, "measured": as_bool, "u_applied": v2, "u": v2, "innov": v2}
    kinds |= {"x": v4, "x_hat": v4, "ref": v4, "truth_err": v4}
    return tuple(kinds.get(name, as_float) for name in STEP_ROW)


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


def step_rows(v: object) -> tuple[tuple[object, ...], ...]:
    """Steps (to encode) or rows (decoded) -> checked rows, one tuple of :data:`STEP_ROW` values each."""
    if not isinstance(v, list | tuple):
        raise Mismatch("an array of step rows")
    rows = []
    for i, row in enumerate(v):
        if isinstance(row, Step):
            row = (row.k, row.t, row.x, row.u_applied, row.x_hat, row.u, row.ref, row.innov, row.nis,
                   row.measured, row.truth_err, row.age, row.stale, row.age_ms, row.lag_ms)  # fmt: skip
        if type(row) in (tuple, list) and (exact := _exact_row(row)) is not None:
            rows.append(exact)
            continue
        if not isinstance(row, list | tuple) or len(row) != len(STEP_ROW):
            raise Mismatch(
                f"step rows of {len(STEP_ROW)} values ({', '.join(STEP_ROW)}); row {i} is {shown_value(row)}"
            )
        try:
            rows.append(tuple(check(e) for check, e in zip(_ROW_CHECKS, row, strict=True)))
        except Mismatch as e:
            name = next(n for n, c, e2 in zip(STEP_ROW, _ROW_CHECKS, row, strict=True) if not _passes(c, e2))
            raise Mismatch(f"step rows; row {i}, {name!r}: {e.expected}") from None
    return tuple(rows)


def _passes(check: Check, value: object) -> bool:
    try:
        check(value)
    except Mismatch:
        return False
    return True


def make_steps(robot: str, rows: tuple[tuple[object, ...], ...]) -> Steps:
    return Steps(robot, tuple(Step(robot, *row) for row in rows))  # type: ignore[arg-type]


# --------------------------------------------------------------------------- a host's batch: columns

_INT_WIDTH, _FLOAT_WIDTH = len(HOST_INTS), sum(HOST_WIDTHS)


def _columns(width: int, dtype: str, what: str) -> Check:
    """An array of ``width`` columns (to encode: any array-like) or its little-endian bytes (decoded) -> bytes."""
    row_bytes = width * 8
    expected = f"{what}: bytes of rows of {width} {dtype} values (a multiple of {row_bytes} bytes, at least one row)"

    def check(v: object) -> bytes:
        if isinstance(v, np.ndarray):
            if v.ndim != 2 or v.shape[1] != width or not len(v):
                raise Mismatch(expected)
            return np.ascontiguousarray(v, dtype=f"<{dtype[0]}8").tobytes()
        if not isinstance(v, bytes) or not v or len(v) % row_bytes:
            raise Mismatch(expected)
        return v

    return check


int_columns: Final = _columns(_INT_WIDTH, "int64", "ints")
float_columns: Final = _columns(_FLOAT_WIDTH, "float64", "floats")


def make_host_steps(host: str, robots: tuple[str, ...], ints: bytes, floats: bytes) -> HostSteps:
    """A decoded host batch, its columns checked against each other and against ``robots``."""
    i = np.frombuffer(ints, dtype="<i8").reshape(-1, _INT_WIDTH)
    f = np.frombuffer(floats, dtype="<f8").reshape(-1, _FLOAT_WIDTH)

    def refuse(why: str) -> ProtocolError:
        return ProtocolError(f"cannot decode host_steps message of {host!r}: {why}")

    if len(i) != len(f):
        raise refuse(f"{len(i)} rows of ints but {len(f)} of floats")
    if len(set(robots)) != len(robots) or not robots:
        raise refuse(f"robots must be distinct and at least one, got {shown_value(list(robots))}")
    if (bad := (i[:, 0] < 0) | (i[:, 0] >= len(robots))).any():
        row = int(np.argmax(bad))
        raise refuse(f"row {row}: robot index {int(i[row, 0])} is not one of its {len(robots)} robots")
    if (bad := (i[:, 4] != 0) & (i[:, 4] != 1)).any():
        row = int(np.argmax(bad))
        raise refuse(f"row {row}: measured is {int(i[row, 4])}, expected 0 or 1")
    return HostSteps(host, robots, i, f)
