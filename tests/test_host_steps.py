"""A robot host's batch (HostSteps): one message with every robot's steps as columns, checked as strictly
as the robots' own batches, and read back as the same steps."""

from __future__ import annotations

import re
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.agents.hostcore import EdgeInputs, HostCore, HostTiming
from fdi.agents.params import robot_params
from fdi.base.loader import load
from fdi.errors import ProtocolError
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, decode, encode, same_message
from fdi.protocol.meaning import RunBounds, foreign_robots, problem
from fdi.protocol.messages import HOST_AT, SCHEMA_VERSION, HostSteps, Steps, batches
from fdi.protocol.receive import check, receive

ROBOTS = ("m", "s1", "s2")
BOUNDS = RunBounds(0.01, 3000)


def _batch(steps: int = 3, robots: tuple[str, ...] = ROBOTS, k0: int = 10) -> HostSteps:
    """A plausible batch: each robot's ``steps`` consecutive steps from ``k0``, rows interleaved as a host
    sends them."""
    rows = [(r, k0 + j) for j in range(steps) for r in range(len(robots))]
    ints = np.array([(r, k, 1, 0, 1) for r, k in rows], dtype=np.int64)
    floats = np.random.default_rng(1).random((len(rows), 26))
    floats[:, HOST_AT["t"]] = ints[:, 1] * BOUNDS.te
    return HostSteps("host0", robots, ints, floats)


def _with(batch: HostSteps, ints: Any = None, floats: Any = None) -> HostSteps:
    return HostSteps(
        batch.host, batch.robots, batch.ints if ints is None else ints, batch.floats if floats is None else floats
    )


@given(
    st.integers(min_value=1, max_value=6),
    st.integers(min_value=1, max_value=12),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=30),
)
@settings(max_examples=60, deadline=None, derandomize=True)
def test_a_host_batch_round_trips_bit_for_bit(robots: int, steps: int, values: list[float]) -> None:
    batch = _batch(steps, tuple(f"r{i}" for i in range(robots)))
    floats = batch.floats.copy()
    flat = floats.reshape(-1)
    flat[: len(values)] = values  # NaN, infinities and signed zeros travel as they are
    sent = _with(batch, floats=floats)
    got = decode(encode(sent, 3, 1.5)).msg
    assert isinstance(got, HostSteps) and same_message(got, sent)
    assert got.floats.tobytes() == sent.floats.tobytes() and got.robots == sent.robots


def test_a_host_batch_splits_into_the_steps_the_robots_would_have_sent() -> None:
    """What a host publishes (``HostStep.columns``), split, is each robot's ``Step`` field for field and type for
    type, as ``HostStep.rows().step`` builds it, and its residuals the steps' residuals: through faults (NaN
    innovations, a hang, a crash) and any order of rows."""
    faults = [
        {"robot": "s2", "kind": "dropout", "start": 3.0, "end": 6.5},
        {"robot": "m", "kind": "hang", "start": 8.6, "end": 9.0},
        {"robot": "s1", "kind": "crash", "start": 20.0},
    ]
    scenario = load("paper").replace(faults=faults)
    core = HostCore(robot_params(scenario), scenario.seed)
    inputs = EdgeInputs.empty(len(core.edges))
    n = len(core.ids)
    for k0 in range(0, scenario.steps - 10, 290):
        columns, expected = [], {r: [] for r in core.ids}
        for k in range(k0, k0 + 4):
            step = core.step(k, inputs)
            timing = HostTiming(np.arange(n) + k % 3, np.arange(n) % 2, np.linspace(0.5, 9.5, n))
            rows = np.flatnonzero(step.stepped)[::-1]  # any order of rows
            columns.append(step.columns(rows, timing, 0.25))
            built = step.rows()
            for i in rows.tolist():
                expected[core.ids[i]].append(built.step(i, core.ids[i], timing.of(i, 0.25)))
        ints = np.concatenate([c[0] for c in columns])
        floats = np.concatenate([c[1] for c in columns])
        got = decode(encode(HostSteps("host0", core.ids, ints, floats), 0, 0.0)).msg
        assert isinstance(got, HostSteps)
        split = got.split()
        assert [b.robot for b in split] == [r for r in core.ids if expected[r]]
        for b in split:
            assert repr(b.steps) == repr(tuple(expected[b.robot])), (k0, b.robot)  # repr: NaN equals NaN, float types
        # The diagnoser's intake: the same residuals, without the steps.
        residuals = [(r, [s.residual() for s in expected[r]]) for r in core.ids if expected[r]]
        assert repr(got.residuals()) == repr(residuals)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda b: {"ints": b.ints[:, :4].tobytes()}, r"ints: bytes of rows of 5 int64"),
        (lambda b: {"floats": b.floats[:-1].tobytes()}, r"9 rows of ints but 8 of floats"),
        (lambda b: {"robots": ["m", "m", "s2"]}, r"robots must be distinct"),
        (lambda b: {"ints": _set(b.ints, 4, 0, 3).tobytes()}, r"row 4: robot index 3 is not one of its 3 robots"),
        (lambda b: {"ints": _set(b.ints, 2, 4, 2).tobytes()}, r"row 2: measured is 2, expected 0 or 1"),
        (lambda b: {"floats": b"\x00" * 7}, r"floats: bytes of rows of 26 float64"),
        (lambda b: {"ints": "abc"}, r"field 'ints'"),
    ],
    ids=["short rows", "rows disagree", "same robot twice", "robot out of range", "measured 2", "ragged", "not bytes"],
)
def test_a_malformed_host_batch_is_refused_saying_why(change: Any, message: str) -> None:
    batch = _batch()
    body = {"host": "host0", "robots": list(ROBOTS), "ints": batch.ints.tobytes(), "floats": batch.floats.tobytes()}
    body |= change(batch)
    payload = msgpack.packb({"v": SCHEMA_VERSION, "type": "host_steps", "seq": 0, "ts": 1.0, "body": body})
    with pytest.raises(ProtocolError, match=message):
        decode(payload)


def _set(a: Any, row: int, col: int, value: int) -> Any:
    out = a.copy()
    out[row, col] = value
    return out


@pytest.mark.parametrize(
    ("ints", "floats", "message"),
    [
        ({(4, 1): 3000}, {}, r"^s1: step 3000 outside the run's 0..2999"),
        ({}, {(5, HOST_AT["t"]): 0.5}, r"^s2: step 11 at t = 0.5, not k \* te = 0.11"),
        ({}, {(3, HOST_AT["x"] + 2): np.nan}, r"^m: step 11: a state, input or reference residual that is not finite"),
        ({}, {(7, HOST_AT["nis"]): -1.0}, r"^s1: step 12: measured, but the innovation or NIS"),
        ({(0, 3): -1}, {}, r"^m: step 10: negative or non-finite timing"),
        ({}, {(8, HOST_AT["lag_ms"]): np.inf}, r"^s2: step 12: negative or non-finite timing"),
        ({(7, 1): 13}, {(7, HOST_AT["t"]): 0.13}, r"^s1: steps of one robot must be consecutive, and step 13 is not"),
    ],
    ids=["outside the run", "wrong time", "NaN state", "negative NIS", "negative stale", "infinite lag", "gap"],
)
def test_an_impossible_host_batch_names_its_robot(ints: dict[Any, int], floats: dict[Any, float], message: str) -> None:
    batch = _batch()
    i, f = batch.ints.copy(), batch.floats.copy()
    for at, v in ints.items():
        i[at] = v
    for at, v in floats.items():
        f[at] = v
    assert problem(batch, BOUNDS, 0.0) is None
    assert problem(_with(batch, i, f), BOUNDS, 0.0) is not None
    assert re.search(message, problem(_with(batch, i, f), BOUNDS, 0.0) or "")


def test_without_a_measurement_a_host_batch_may_carry_nan_innovations() -> None:
    batch = _batch()
    i, f = batch.ints.copy(), batch.floats.copy()
    i[4, 4] = 0
    f[4, HOST_AT["innov"] : HOST_AT["nis"] + 1] = np.nan
    assert problem(_with(batch, i, f), BOUNDS, 0.0) is None
    i[4, 4] = 1
    assert "measured, but" in (problem(_with(batch, i, f), BOUNDS, 0.0) or "")


def test_a_host_batch_belongs_on_its_hosts_key_and_carries_its_robots_only() -> None:
    batch = _batch()
    payload = encode(batch, 0, 1.0)
    assert check(keys.steps("f", "host0"), batch).robot == "host0"
    rejects = RejectCounter()
    assert receive(keys.steps("f", "host1"), payload, rejects) is None  # another host's key
    assert receive(keys.steps("f", "m"), payload, rejects) is None  # a robot's key
    assert rejects.total == 2 and "got a batch of host 'host0'" in repr(_last_error(keys.steps("f", "host1"), payload))
    plan = {"host0": ("m", "s1"), "host1": ("s2",)}
    assert foreign_robots(batch, plan) == "a batch of 'host0' with 's2', not a robot of that host"
    assert foreign_robots(batch, {"host0": ROBOTS}) is None
    assert foreign_robots(batch, {}) is not None  # a run without hosts takes no host batch


def _last_error(key: str, payload: bytes) -> ProtocolError | None:
    try:
        check(key, decode(payload).msg)
    except ProtocolError as e:
        return e
    return None


def test_every_reader_takes_a_host_batch_as_its_robots_batches() -> None:
    batch = _batch()
    split = batches(batch)
    assert [b.robot for b in split] == list(ROBOTS) and all(len(b.steps) == 3 for b in split)
    assert all([s.k for s in b.steps] == [10, 11, 12] for b in split)
    single = Steps("m", split[0].steps)
    assert batches(single) == (single,) and batches(object()) == ()
    f = batch.floats.copy()
    f[:, HOST_AT["nis"]] = 1.0
    assert _with(batch, floats=f).urgent_k() == -1
    f[4, HOST_AT["nis"]] = 50.0  # s1's step 11: far off its prediction
    assert _with(batch, floats=f).urgent_k() == 11


def test_a_restarted_robot_of_a_host_resumes_from_its_hosts_recorded_batch(monkeypatch: pytest.MonkeyPatch) -> None:
    """What the recorder answers a restarted host for each robot: the host's newest batch (its robot's last step
    taken) and the counts; a batch of another host that claims the robot is refused, as is a forged count."""
    from fdi.agents import resume
    from fdi.protocol.messages import Report

    scenario = load("paper").with_robots_per_process(2)  # host0: m, s1; host1: s2
    assert scenario.hosts() == {"host0": ("m", "s1"), "host1": ("s2",)}
    own = _batch(3, ("m", "s1"), k0=40)
    counted = Report("recorder", {"robot": "s1", "steps": 5, "residuals": 43})
    answers = {"s1": [encode(own, 0, 1.0), encode(counted, 0, 1.0)]}
    monkeypatch.setattr(resume.history, "ask", lambda session, fleet, name: answers[name])
    rejects = RejectCounter()
    last, batches_sent, steps = resume.recorded_so_far(None, "f", "s1", scenario, rejects)  # type: ignore[arg-type]
    assert last is not None and (last.robot, last.k) == ("s1", 42) and (batches_sent, steps) == (5, 43)
    assert rejects.total == 0
    forged = HostSteps(
        "host1", ("s1",), own.ints[own.ints[:, 0] == 1] * [0, 1, 1, 1, 1], own.floats[own.ints[:, 0] == 1]
    )
    answers["s1"] = [encode(forged, 0, 1.0), encode(Report("recorder", {"robot": "s1", "steps": -1}), 0, 1.0)]
    last, batches_sent, steps = resume.recorded_so_far(None, "f", "s1", scenario, rejects)  # type: ignore[arg-type]
    assert last is None and (batches_sent, steps) == (0, 0)
    assert rejects.counts() == {keys.history("f", "s1"): 1}  # the foreign batch; the bad count is ignored
