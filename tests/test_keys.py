"""Key expressions: formatting, parsing back, and refusing names that would break them."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.errors import ProtocolError
from fdi.protocol import keys
from fdi.protocol.keys import KeyInfo, parse
from fdi.protocol.messages import Command, Event, Pose, Progress, Step, Steps, Summary
from fdi.protocol.receive import check

FORBIDDEN = "/*$?#"
good_names = st.text(
    alphabet=st.characters(blacklist_categories=("Cs", "Zs", "Zl", "Zp", "Cc"), blacklist_characters=FORBIDDEN),
    min_size=1,
    max_size=12,
).filter(lambda s: not any(c.isspace() for c in s))
robots = good_names.filter(lambda s: s not in keys.RESERVED_ROBOTS)


def test_formats() -> None:
    assert keys.pose("f1", "m") == "fdi/f1/m/pose"
    assert keys.steps("f1", "m") == "fdi/f1/m/steps"
    assert keys.steps_all("f1") == "fdi/f1/*/steps"
    assert keys.diagnosis("f1") == "fdi/f1/diagnosis"
    assert keys.command("f1", "s2") == "fdi/f1/cmd/s2"
    assert keys.summary("f1") == "fdi/f1/summary"
    assert keys.progress("f1") == "fdi/f1/progress"
    assert keys.liveliness("f1", "diagnoser") == "fdi/f1/alive/diagnoser"
    assert keys.all_keys("f1") == "fdi/f1/**"
    assert keys.alive_all("f1") == "fdi/f1/alive/*"


@given(good_names, robots)
@settings(max_examples=200, deadline=None, derandomize=True)
def test_parse_inverts_every_formatter(fleet: str, robot: str) -> None:
    assert parse(keys.pose(fleet, robot)) == KeyInfo(fleet, robot, "pose")
    assert parse(keys.steps(fleet, robot)) == KeyInfo(fleet, robot, "steps")
    assert parse(keys.command(fleet, robot)) == KeyInfo(fleet, robot, "cmd")
    for topic, ffmt in (("diagnosis", keys.diagnosis), ("summary", keys.summary), ("progress", keys.progress)):
        assert parse(ffmt(fleet)) == KeyInfo(fleet, None, topic)
    alive = parse(keys.liveliness(fleet, robot))
    assert alive == KeyInfo(fleet, robot, "alive")
    assert alive.service == robot
    assert parse(keys.pose(fleet, robot)).service is None


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "what?", "#1", "a b", "tab\t", "new\nline", "\u00a0nbsp"])
def test_bad_names_are_rejected_by_name(bad: str) -> None:
    for fmt in (keys.diagnosis, keys.summary, keys.progress, keys.all_keys, keys.alive_all):
        with pytest.raises(ProtocolError, match=rf"invalid fleet name {re.escape(repr(bad))}"):
            fmt(bad)
    for rfmt in (keys.pose, keys.steps, keys.command):
        with pytest.raises(ProtocolError, match=rf"invalid robot name {re.escape(repr(bad))}"):
            rfmt("f1", bad)
        with pytest.raises(ProtocolError, match=rf"invalid fleet name {re.escape(repr(bad))}"):
            rfmt(bad, "m")
    with pytest.raises(ProtocolError, match=rf"invalid service name {re.escape(repr(bad))}"):
        keys.liveliness("f1", bad)


@pytest.mark.parametrize("reserved", sorted(keys.RESERVED_ROBOTS))
def test_reserved_robot_names_are_rejected(reserved: str) -> None:
    with pytest.raises(ProtocolError, match=rf"invalid robot name '{reserved}': reserved"):
        keys.pose("f1", reserved)
    assert keys.liveliness("f1", "cmd") == "fdi/f1/alive/cmd"  # services may use them
    assert keys.diagnosis("cmd") == "fdi/cmd/diagnosis"  # and fleets


def test_non_string_names_are_rejected() -> None:
    with pytest.raises(ProtocolError, match=r"invalid robot name 3: expected a string"):
        keys.steps("f1", 3)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("key", "reason"),
    [
        ("fdi/f1", "expected fdi/<fleet>/<topic>"),
        ("fdi/f1/m/pose/x", "expected fdi/<fleet>/<topic>"),
        ("zenoh/f1/diagnosis", "expected fdi/<fleet>/<topic>"),
        ("fdi/f1/pose", "unknown fleet topic 'pose'"),
        ("fdi/f1/m/step", "unknown robot topic 'step'"),
        ("fdi//diagnosis", "invalid fleet name ''"),
        ("fdi/f 1/diagnosis", "invalid fleet name 'f 1'"),
        ("fdi/f1/*/steps", "invalid robot name '*'"),
        ("fdi/f1/m/truth", "unknown robot topic 'truth'"),
        ("fdi/f1/cmd/", "invalid robot name ''"),
        ("fdi/f1/cmd/alive", "invalid robot name 'alive': reserved"),
        ("fdi/f1/alive/**", "invalid service name '**'"),
        ("fdi/f1/**", "unknown fleet topic '**'"),
    ],
)
def test_parse_rejects_foreign_keys(key: str, reason: str) -> None:
    with pytest.raises(ProtocolError, match=rf"invalid key {re.escape(repr(key))}.*{re.escape(reason)}"):
        parse(key)


def step(robot: str, k: int = 1) -> Step:
    x = (0.0, 0.0, 0.0, 0.5)
    return Step(robot, k, 0.01 * k, x, (0.0, 0.0), x, (0.0, 0.0), x, (0.0, 0.0), 1.0, True, x)


def test_check_matches_messages_to_their_keys() -> None:
    pose = step("m").pose()
    batch = Steps("m", (step("m", 1), step("m", 2)))
    assert check(keys.pose("f1", "m"), pose) == KeyInfo("f1", "m", "pose")
    assert check(keys.steps("f1", "m"), batch) == KeyInfo("f1", "m", "steps")
    assert check(keys.diagnosis("f1"), Event("alarm", 1.0, "m")).topic == "diagnosis"
    assert check(keys.command("f1", "m"), Command("m", "stop")).robot == "m"
    assert check(keys.summary("f1"), Summary("f1", {})).topic == "summary"
    assert check(keys.progress("f1"), Progress("diagnoser", 1.0, 100, 0)).topic == "progress"
    with pytest.raises(ProtocolError, match=r"carries Pose, got Event"):
        check(keys.pose("f1", "m"), Event("alarm", 1.0, "m"))
    with pytest.raises(ProtocolError, match=r"carries Steps or HostSteps, got Pose"):
        check(keys.steps("f1", "m"), pose)
    with pytest.raises(ProtocolError, match=r"robot 'm''s, got a message of robot 's1'"):
        check(keys.pose("f1", "m"), step("s1").pose())
    with pytest.raises(ProtocolError, match=r"robot 'm''s, got a message of robot 's1'"):
        check(keys.steps("f1", "m"), Steps("s1", (step("s1"),)))
    with pytest.raises(ProtocolError, match=r"carries no message"):
        check(keys.liveliness("f1", "m"), pose)
    with pytest.raises(ProtocolError, match=r"robot 'm''s"):
        check(keys.command("f1", "m"), Command("s1", "stop"))


def test_receive_checks_payload_against_its_key_and_counts_rejections() -> None:
    from fdi.protocol.codec import RejectCounter, encode
    from fdi.protocol.receive import receive

    rejects = RejectCounter()
    msg: Pose = step("m").pose()
    env = receive(keys.pose("f", "m"), encode(msg, 1, 2.0), rejects)
    assert env is not None and env.msg == msg and env.send_time == 2.0
    assert receive(keys.diagnosis("f"), encode(msg, 1, 2.0), rejects) is None  # a Pose on the diagnosis key
    assert receive(keys.pose("f", "s1"), encode(msg, 1, 2.0), rejects) is None  # m's message on s1's key
    assert receive(keys.pose("f", "m"), b"\x00garbage", rejects) is None
    assert rejects.counts() == {keys.diagnosis("f"): 1, keys.pose("f", "s1"): 1, keys.pose("f", "m"): 1}
