"""Key expressions: formatting, parsing back, and refusing names that would break them."""

from __future__ import annotations

import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fdi.errors import ProtocolError
from fdi.protocol import keys
from fdi.protocol.keys import KeyInfo, parse
from fdi.protocol.messages import Command, Event, Progress, Summary, Truth
from fdi.protocol.receive import check

FORBIDDEN = "/*$?#"
good_names = st.text(
    alphabet=st.characters(blacklist_categories=("Cs", "Zs", "Zl", "Zp", "Cc"), blacklist_characters=FORBIDDEN),
    min_size=1,
    max_size=12,
).filter(lambda s: not any(c.isspace() for c in s))
robots = good_names.filter(lambda s: s not in ("cmd", "alive"))


def test_formats() -> None:
    assert keys.truth("f1", "m") == "fdi/f1/m/truth"
    assert keys.state("f1", "m") == "fdi/f1/m/state"
    assert keys.residual("f1", "s1") == "fdi/f1/s1/residual"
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
    for topic, fmt in (("truth", keys.truth), ("state", keys.state), ("residual", keys.residual)):
        assert parse(fmt(fleet, robot)) == KeyInfo(fleet, robot, topic)
    assert parse(keys.command(fleet, robot)) == KeyInfo(fleet, robot, "cmd")
    for topic, ffmt in (("diagnosis", keys.diagnosis), ("summary", keys.summary), ("progress", keys.progress)):
        assert parse(ffmt(fleet)) == KeyInfo(fleet, None, topic)
    alive = parse(keys.liveliness(fleet, robot))
    assert alive == KeyInfo(fleet, robot, "alive")
    assert alive.service == robot
    assert parse(keys.truth(fleet, robot)).service is None


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "$x", "what?", "#1", "a b", "tab\t", "new\nline", "\u00a0nbsp"])
def test_bad_names_are_rejected_by_name(bad: str) -> None:
    for fmt in (keys.diagnosis, keys.summary, keys.progress, keys.all_keys, keys.alive_all):
        with pytest.raises(ProtocolError, match=rf"invalid fleet name {re.escape(repr(bad))}"):
            fmt(bad)
    for rfmt in (keys.truth, keys.state, keys.residual, keys.command):
        with pytest.raises(ProtocolError, match=rf"invalid robot name {re.escape(repr(bad))}"):
            rfmt("f1", bad)
        with pytest.raises(ProtocolError, match=rf"invalid fleet name {re.escape(repr(bad))}"):
            rfmt(bad, "m")
    with pytest.raises(ProtocolError, match=rf"invalid service name {re.escape(repr(bad))}"):
        keys.liveliness("f1", bad)


@pytest.mark.parametrize("reserved", ["cmd", "alive"])
def test_reserved_robot_names_are_rejected(reserved: str) -> None:
    with pytest.raises(ProtocolError, match=rf"invalid robot name '{reserved}': reserved"):
        keys.truth("f1", reserved)
    assert keys.liveliness("f1", "cmd") == "fdi/f1/alive/cmd"  # services may use them
    assert keys.diagnosis("cmd") == "fdi/cmd/diagnosis"  # and fleets


def test_non_string_names_are_rejected() -> None:
    with pytest.raises(ProtocolError, match=r"invalid robot name 3: expected a string"):
        keys.truth("f1", 3)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("key", "reason"),
    [
        ("fdi/f1", "expected fdi/<fleet>/<topic>"),
        ("fdi/f1/m/truth/x", "expected fdi/<fleet>/<topic>"),
        ("zenoh/f1/diagnosis", "expected fdi/<fleet>/<topic>"),
        ("fdi/f1/pose", "unknown fleet topic 'pose'"),
        ("fdi/f1/m/pose", "unknown robot topic 'pose'"),
        ("fdi//diagnosis", "invalid fleet name ''"),
        ("fdi/f 1/diagnosis", "invalid fleet name 'f 1'"),
        ("fdi/f1/*/truth", "invalid robot name '*'"),
        ("fdi/f1/cmd/", "invalid robot name ''"),
        ("fdi/f1/cmd/alive", "invalid robot name 'alive': reserved"),
        ("fdi/f1/alive/**", "invalid service name '**'"),
        ("fdi/f1/**", "unknown fleet topic '**'"),
    ],
)
def test_parse_rejects_foreign_keys(key: str, reason: str) -> None:
    with pytest.raises(ProtocolError, match=rf"invalid key {re.escape(repr(key))}.*{re.escape(reason)}"):
        parse(key)


def test_check_matches_messages_to_their_keys() -> None:
    truth = Truth("m", 1, 0.01, (0.0, 0.0, 0.0, 0.5), (0.0, 0.0))
    assert check(keys.truth("f1", "m"), truth) == KeyInfo("f1", "m", "truth")
    assert check(keys.diagnosis("f1"), Event("alarm", 1.0, "m")).topic == "diagnosis"
    assert check(keys.command("f1", "m"), Command("m", "stop")).robot == "m"
    assert check(keys.summary("f1"), Summary("f1", {})).topic == "summary"
    assert check(keys.progress("f1"), Progress("diagnoser", 1.0, 100, 0)).topic == "progress"
    with pytest.raises(ProtocolError, match=r"carries State, got Truth"):
        check(keys.state("f1", "m"), truth)
    with pytest.raises(ProtocolError, match=r"robot 'm''s, got a message of robot 's1'"):
        check(keys.truth("f1", "m"), Truth("s1", 1, 0.01, (0.0, 0.0, 0.0, 0.5), (0.0, 0.0)))
    with pytest.raises(ProtocolError, match=r"carries no message"):
        check(keys.liveliness("f1", "m"), truth)
    with pytest.raises(ProtocolError, match=r"robot 'm''s"):
        check(keys.command("f1", "m"), Command("s1", "stop"))


def test_receive_checks_payload_against_its_key_and_counts_rejections() -> None:
    from fdi.protocol.codec import RejectCounter, encode
    from fdi.protocol.keys import residual, truth
    from fdi.protocol.messages import Truth
    from fdi.protocol.receive import receive

    rejects = RejectCounter()
    msg = Truth("m", 1, 0.01, (0.0, 0.0, 0.0, 0.5), (0.0, 0.0))
    env = receive(truth("f", "m"), encode(msg, 1, 2.0), rejects)
    assert env is not None and env.msg == msg and env.send_time == 2.0
    assert receive(residual("f", "m"), encode(msg, 1, 2.0), rejects) is None  # a Truth on a residual key
    assert receive(truth("f", "s1"), encode(msg, 1, 2.0), rejects) is None  # m's message on s1's key
    assert receive(truth("f", "m"), b"\x00garbage", rejects) is None
    assert rejects.counts() == {residual("f", "m"): 1, truth("f", "s1"): 1, truth("f", "m"): 1}
