"""The msgpack codec: round trips of every message type and strict rejection of everything else."""

from __future__ import annotations

import contextlib
import logging
import math
import re
from dataclasses import replace
from typing import Any, get_args

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.errors import ProtocolError
from fdi.protocol.codec import TYPES, Envelope, RejectCounter, decode, encode, same_message
from fdi.protocol.messages import (
    SCHEMA_VERSION,
    Command,
    CommandAction,
    Event,
    EventKind,
    Flush,
    HostSteps,
    Message,
    Pose,
    Progress,
    Report,
    Residual,
    Start,
    State,
    Step,
    Steps,
    Summary,
    Truth,
)

# --------------------------------------------------------------------------- strategies

floats = st.floats(allow_nan=True, allow_infinity=True)
ints = st.integers(min_value=-(2**63), max_value=2**63 - 1)
names = st.text(min_size=1, max_size=12)
vec2 = st.tuples(floats, floats)
vec4 = st.tuples(floats, floats, floats, floats)
json_values = st.recursive(
    st.none() | st.booleans() | ints | floats | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12,
)
json_dicts = st.dictionaries(st.text(max_size=8), json_values, max_size=5)

messages: st.SearchStrategy[Message] = st.one_of(
    st.builds(Pose, names, ints, floats, vec4, vec2, vec4, vec2),
    names.flatmap(
        lambda robot: st.lists(
            st.builds(
                Step,
                st.just(robot),
                ints,
                floats,
                vec4,
                vec2,
                vec4,
                vec2,
                vec4,
                vec2,
                floats,
                st.booleans(),
                vec4,
                ints,
                ints,
                floats,
                floats,
            ),
            max_size=4,
        ).map(lambda steps: Steps(robot, tuple(steps)))
    ),
    st.builds(
        Event,
        st.sampled_from(get_args(EventKind)),
        floats,
        st.none() | names,
        st.lists(names, max_size=4).map(tuple),
        st.lists(ints, max_size=6).map(tuple),
        st.none() | names,
        floats,
    ),
    st.builds(Command, names, st.sampled_from(get_args(CommandAction)), json_dicts),
    st.builds(Summary, names, json_dicts),
    st.builds(Progress, names, floats, ints, ints, ints),
    st.builds(Flush, ints),
)

STEP = Step(
    "s2",
    5,
    0.05,
    (0.1, 0.2, 0.3, 0.5),
    (0.0, 1.0),
    (0.1, 0.2, 0.3, 0.4),
    (0.0, 0.9),
    (0.1, -0.2, 0.3, 0.0),
    (math.nan, math.nan),
    0.0,
    False,
    (0.0,) * 4,
    3,
    2,
    31.5,
    4.25,
)

EXAMPLES: list[Message] = [
    Pose("s1", 4, 0.04, (0.1, 0.2, 0.3, 0.5), (0.0, 1.0), (0.1, 0.2, 0.3, 0.4), (0.0, 0.9)),
    Steps("s2", (STEP, replace(STEP, k=6, t=0.06, measured=True, nis=1.25))),
    Event("isolated", 15.2, "m", ("m",), (1, 0, 1), "ref_x", 1712.5),
    Command("m", "inject", {"kind": "offset", "target": "x", "magnitude": 0.5, "start": 15.0}),
    Summary("f1", {"detected": True, "delay": 0.31, "events": [{"kind": "alarm", "t": 15.1}]}),
    Progress("diagnoser", 12.5, 1250, 2),
    Start(1712.25, "lockstep"),
    Report("m", {"sent": {"pose": 3000, "steps": 300}, "edges": {}, "crashed": False}),
    Flush(1500),
    HostSteps(
        "host0",
        ("s2", "s3"),
        np.array([[0, 5, 3, 2, 0], [1, 5, 0, 0, 1], [0, 6, 3, 2, 1]], dtype=np.int64),
        np.arange(78, dtype=float).reshape(3, 26),
    ),
]


def _raw(kind: str = "pose", body: dict[str, Any] | None = None, **top: Any) -> bytes:
    """A payload packed by hand, to say things ``encode`` never would."""
    if body is None:
        body = dict(GOOD_BODIES["pose"])
    obj: dict[str, Any] = {"v": SCHEMA_VERSION, "type": kind, "seq": 1, "ts": 2.0, "body": body}
    obj.update(top)
    out: bytes = msgpack.packb(obj)
    return out


# --------------------------------------------------------------------------- round trips


@given(messages, st.integers(min_value=0, max_value=2**64 - 1), st.floats(allow_nan=False, allow_infinity=False))
@settings(max_examples=300, deadline=None, derandomize=True)
def test_round_trip_every_message_type(msg: Message, seq: int, ts: float) -> None:
    env = decode(encode(msg, seq, ts))
    assert env.version == SCHEMA_VERSION
    assert env.seq == seq
    assert env.send_time == ts
    assert same_message(env.msg, msg), (env.msg, msg)


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_examples_round_trip_with_tuples_and_nan(msg: Message) -> None:
    env = decode(encode(msg, 7, 1.5))
    assert env == Envelope(SCHEMA_VERSION, 7, 1.5, env.msg)
    assert same_message(env.msg, msg)
    for name in ("x", "u", "u_applied", "x_hat", "candidates", "signature", "steps"):
        if hasattr(msg, name):
            assert type(getattr(env.msg, name)) is tuple


def test_every_type_has_an_example() -> None:
    assert sorted(TYPES) == sorted(
        {"pose", "steps", "host_steps", "event", "command", "summary", "progress", "start", "report", "flush"}
    )
    assert len({type(m) for m in EXAMPLES}) == len(TYPES)


def test_ints_are_accepted_where_floats_are_expected() -> None:
    body = dict(GOOD_BODIES["pose"], t=1, x=[0, 1, 2, 3], u_applied=[4, 5])
    env = decode(_raw(body=body, ts=3))
    assert isinstance(env.msg, Pose)
    assert env.msg.truth() == Truth("m", 1, 1.0, (0.0, 1.0, 2.0, 3.0), (4.0, 5.0))
    assert all(type(v) is float for v in (*env.msg.x, *env.msg.u_applied, env.msg.t, env.send_time))


def test_a_step_carries_its_truth_state_and_residual() -> None:
    truth = Truth("s1", 7, 0.07, (1.0, 2.0, 0.3, 0.5), (0.1, 0.2))
    state = State("s1", 7, 0.07, (1.1, 2.1, 0.31, 0.49), (0.11, 0.21))
    residual = Residual(
        "s1", 7, 0.07, (0.1, 0.2, 0.0, 0.0), (0.01, -0.01), 1.5, True, (0.1,) * 4, 1, 0, 10.0, 0.5, u=state.u
    )  # its command is its state's: a step carries it once
    step = Step.of(truth, state, residual)
    batch = decode(encode(Steps("s1", (step,)), 7, 1.0)).msg
    assert isinstance(batch, Steps) and batch.steps == (step,)
    back = batch.steps[0]
    assert (back.truth(), back.state(), back.residual()) == (truth, state, residual)
    pose = decode(encode(step.pose(), 7, 1.0)).msg
    assert isinstance(pose, Pose) and (pose.truth(), pose.state()) == (truth, state)


def test_step_rows_are_checked_one_by_one() -> None:
    row = [1, 0.01, [0.0] * 4, [0.0, 0.0], [0.0] * 4, [0.0, 0.0], [0.0] * 4, [0.0, 0.0], 1.0, True, [0.0] * 4, 1, 0]
    good = [*row, 10.0, 0.0]
    decode(_raw("steps", {"robot": "m", "steps": [good, good]}))
    for rows, expected in (
        ([good, row], "row 1 is list"),
        ([good, [*row, 10.0, "0"]], "row 1, 'lag_ms': a float"),
        ([[*good[:9], 1, *good[10:]]], "row 0, 'measured': a bool"),
        ([[*good[:2], [0.0] * 3, *good[3:]]], "row 0, 'x': an array of 4 floats"),
        ({"k": 1}, "an array of step rows"),
    ):
        with pytest.raises(ProtocolError, match=re.escape(expected)):
            decode(_raw("steps", {"robot": "m", "steps": rows}))


def test_a_step_batch_of_exact_types_and_one_that_needs_converting_encode_alike() -> None:
    """Rows of exact wire types take the one-check path; numpy floats, ints for floats and lists for vectors
    take the field-by-field one, which converts them: the same payload either way; a bool is no int."""
    import numpy as np

    exact = Step("m", 3, 0.03, (1.0, 2.0, 3.0, 4.0), (0.1, 0.2), (1.0, 2.0, 3.0, 4.0), (0.1, 0.2),
                 (0.0, 0.0, 0.0, 0.0), (math.nan, 0.5), 1.5, True, (0.0, 0.0, 0.0, 0.0), 1, 0, 10.0, 0.0)  # fmt: skip
    converted = replace(exact, t=np.float64(0.03), x=[1, 2.0, 3.0, np.float64(4.0)], lag_ms=0)  # type: ignore[arg-type]
    assert encode(Steps("m", (exact, exact)), 1, 2.0) == encode(Steps("m", (exact, converted)), 1, 2.0)
    back = decode(encode(Steps("m", (converted,)), 1, 2.0)).msg
    assert isinstance(back, Steps) and type(back.steps[0].x) is tuple and back.steps[0].x == exact.x
    with pytest.raises(ProtocolError, match=re.escape("row 0, 'k': an int")):
        encode(Steps("m", (replace(exact, k=True),)), 1, 2.0)


def test_encode_normalises_float_subclasses() -> None:
    class F(float):
        pass

    msg = replace(EXAMPLES[0], t=F(0.5), x=(F(1.0), 2.0, 3.0, 4.0))
    env = decode(encode(msg, 0, 0.0))
    assert isinstance(env.msg, Pose)
    assert type(env.msg.t) is float and env.msg.t == 0.5


def test_encode_rejects_what_decode_would_reject() -> None:
    with pytest.raises(ProtocolError, match=r"pose message: field 'x': expected an array of 4 floats"):
        encode(replace(EXAMPLES[0], x=(1.0, 2.0, 3.0)), 0, 0.0)
    with pytest.raises(ProtocolError, match=r"not a protocol message"):
        # A Truth travels only inside a Pose or a Steps batch.
        encode(Truth("m", 1, 0.0, (1.0, 2.0, 3.0, 4.0), (0.0, 0.0)), 0, 0.0)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match=r"seq: expected an int >= 0"):
        encode(EXAMPLES[0], -1, 0.0)
    with pytest.raises(ProtocolError, match=r"not a protocol message"):
        encode("pose", 0, 0.0)  # type: ignore[arg-type]
    with pytest.raises(ProtocolError, match=r"field 'fault': expected JSON-like data"):
        encode(Command("m", "inject", {"kind": object()}), 0, 0.0)


# --------------------------------------------------------------------------- rejections


def test_wrong_version_is_rejected() -> None:
    with pytest.raises(ProtocolError, match=r"schema version 2 is not 4"):
        decode(_raw(v=2))  # the version with a message per topic instead of poses and batches
    with pytest.raises(ProtocolError, match=r"schema version True is not 4"):
        decode(_raw(v=True))
    with pytest.raises(ProtocolError, match=r"schema version 4.0 is not 4"):
        decode(_raw(v=4.0))


def test_unknown_type_is_rejected() -> None:
    with pytest.raises(ProtocolError, match=r"unknown message type 'residual'"):
        decode(_raw("residual"))  # a version-2 type: residuals now travel inside steps
    with pytest.raises(ProtocolError, match=r"unknown message type 3"):
        decode(_raw(3))  # type: ignore[arg-type]


def test_top_level_keys_are_exact() -> None:
    with pytest.raises(ProtocolError, match=r"unexpected 'extra'"):
        decode(_raw(extra=1))
    obj = msgpack.unpackb(_raw())
    del obj["seq"]
    with pytest.raises(ProtocolError, match=r"missing 'seq'"):
        decode(msgpack.packb(obj))


@pytest.mark.parametrize(
    ("field", "value", "expected"),
    [
        ("seq", -1, "an int >= 0"),
        ("seq", 1.0, "an int >= 0"),
        ("seq", True, "an int >= 0"),
        ("ts", "now", "a finite float"),
        ("ts", math.nan, "a finite float"),
        ("ts", math.inf, "a finite float"),
        ("body", [1, 2], "a map"),
    ],
)
def test_wrong_envelope_field_types(field: str, value: Any, expected: str) -> None:
    with pytest.raises(ProtocolError, match=expected):
        decode(_raw(**{field: value}))


def test_missing_body_field_is_rejected() -> None:
    body = dict(GOOD_BODIES["pose"])
    del body["u"]
    with pytest.raises(ProtocolError, match=r"pose message: missing field\(s\) 'u'"):
        decode(_raw(body=body))


def test_extra_body_field_is_rejected() -> None:
    body = dict(GOOD_BODIES["pose"], z=1)
    with pytest.raises(ProtocolError, match=r"pose message: unexpected field\(s\) 'z'"):
        decode(_raw(body=body))


GOOD_BODIES: dict[str, dict[str, Any]] = {
    "pose": {
        "robot": "m",
        "k": 1,
        "t": 0.01,
        "x": [0.0, 0.0, 0.0, 0.5],
        "u_applied": [0.0, 0.0],
        "x_hat": [0.0, 0.0, 0.0, 0.5],
        "u": [0.0, 0.0],
    },
    "event": {
        "kind": "alarm",
        "t": 1.0,
        "robot": None,
        "candidates": [],
        "signature": [],
        "channel": None,
        "wall": 0.0,
        "onset": None,
        "size": [],
    },
    "command": {"robot": "m", "action": "inject", "fault": {}},
    "summary": {"fleet": "f", "data": {}},
    "progress": {"service": "diagnoser", "t": 1.0, "k": 100, "alarms": 0, "late": 0},
}


@pytest.mark.parametrize(
    ("kind", "field", "value", "expected"),
    [
        ("pose", "t", "0.01", "field 't': expected a float, got str '0.01'"),
        ("pose", "t", None, "field 't': expected a float"),
        ("pose", "k", 1.0, "field 'k': expected an int, got float"),
        ("pose", "k", True, "field 'k': expected an int, got bool"),
        ("pose", "robot", 1, "field 'robot': expected a string"),
        ("pose", "robot", b"m", "field 'robot': expected a string, got bytes"),
        ("pose", "x", [0.0, 0.0, 0.0], "field 'x': expected an array of 4 floats"),
        ("pose", "x", [0.0, 0.0, 0.0, 0.0, 0.0], "field 'x': expected an array of 4 floats"),
        ("pose", "x", [0.0, 0.0, "a", 0.0], "field 'x': expected an array of 4 floats"),
        ("pose", "x", [0.0, 0.0, True, 0.0], "field 'x': expected an array of 4 floats"),
        ("pose", "u", [0.0], "field 'u': expected an array of 2 floats"),
        ("pose", "u", {"a": 1}, "field 'u': expected an array of 2 floats"),
        ("event", "kind", "panic", "field 'kind': expected one of 'silent'"),
        ("event", "candidates", ["m", 1], "field 'candidates': expected an array of strings"),
        ("event", "signature", [1, 0.5], "field 'signature': expected an array of ints"),
        ("event", "signature", [True], "field 'signature': expected an array of ints"),
        ("event", "robot", 3, "field 'robot': expected a string or nil"),
        ("event", "onset", "15 s", "field 'onset': expected a float"),
        ("event", "size", [0.5, "wide"], "field 'size': expected an array of floats"),
        ("command", "action", "reboot", "field 'action': expected one of 'inject', 'clear', 'stop'"),
        ("command", "fault", [], "field 'fault': expected a map"),
        ("command", "fault", {"kind": b"\x00"}, "field 'fault': expected JSON-like data"),
        ("summary", "data", {"a": {1: 2}}, "int is not allowed for map key"),
        ("progress", "alarms", 1.5, "field 'alarms': expected an int"),
    ],
)
def test_wrong_field_type_is_rejected(kind: str, field: str, value: Any, expected: str) -> None:
    body = dict(GOOD_BODIES[kind])
    decode(_raw(kind, body))  # the good body decodes
    body[field] = value
    with pytest.raises(ProtocolError, match=re.escape(expected)):
        decode(_raw(kind, body))


def test_non_map_payloads_are_rejected() -> None:
    for obj in ([1, 2], 3, "truth", None, b"bytes"):
        with pytest.raises(ProtocolError, match="expected a msgpack map"):
            decode(msgpack.packb(obj))
    with pytest.raises(ProtocolError, match="expected bytes, got str"):
        decode("payload")  # type: ignore[arg-type]


def test_trailing_bytes_are_rejected() -> None:
    with pytest.raises(ProtocolError, match="not valid msgpack"):
        decode(encode(EXAMPLES[0], 0, 0.0) + b"\x00")


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_prefix_of_a_payload_is_rejected(msg: Message) -> None:
    payload = encode(msg, 123456, 1712.5)
    for n in range(len(payload)):
        with pytest.raises(ProtocolError):
            decode(payload[:n])
    decode(payload)


@given(st.binary(max_size=300))
@settings(max_examples=500, deadline=None, derandomize=True)
def test_random_bytes_raise_only_protocol_error(data: bytes) -> None:
    try:
        env = decode(data)
    except ProtocolError:
        return
    assert isinstance(env, Envelope)


@given(st.sampled_from(EXAMPLES), st.data())
@settings(max_examples=500, deadline=None, derandomize=True)
def test_mutated_payloads_raise_only_protocol_error(msg: Message, data: st.DataObject) -> None:
    payload = bytearray(encode(msg, 5, 1.0))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    try:
        env = decode(bytes(payload))
    except ProtocolError:
        return
    assert isinstance(env, Envelope)


msgpack_values = st.recursive(
    st.none() | st.booleans() | ints | floats | st.text(max_size=5) | st.binary(max_size=5),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=5),
    max_leaves=10,
)


@given(st.sampled_from(TYPES), st.dictionaries(st.sampled_from(["robot", "k", "t", "x", "u", "kind"]), msgpack_values))
@settings(max_examples=150, deadline=None, derandomize=True)
def test_random_bodies_raise_only_protocol_error(kind: str, body: dict[str, Any]) -> None:
    with contextlib.suppress(ProtocolError):
        decode(_raw(kind, body))


# --------------------------------------------------------------------------- rejects


def test_reject_counter_counts_per_key_and_logs_sparingly(caplog: pytest.LogCaptureFixture) -> None:
    counter = RejectCounter()
    err = ProtocolError("field 'x': expected an array of 4 floats")
    with caplog.at_level(logging.WARNING, logger="protocol.codec"):
        for _ in range(250):
            counter.reject("fdi/f/m/truth", err)
        counter.reject("fdi/f/s1/state", ProtocolError("schema version 2 is not 1"))
    assert counter.counts() == {"fdi/f/m/truth": 250, "fdi/f/s1/state": 1}
    assert counter.total == 251
    logged = [r.getMessage() for r in caplog.records]
    assert len(logged) == 4  # first, 100th and 200th on one key, first on the other
    assert all("fdi/f/m/truth" in m and "array of 4 floats" in m for m in logged[:3])
    assert "#100" in logged[1] and "#200" in logged[2]
    assert "fdi/f/s1/state" in logged[3] and "schema version 2" in logged[3]
    counter.counts().clear()
    assert counter.total == 251  # counts() is a copy
