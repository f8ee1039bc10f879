"""Receiving a payload: decode it and check that it belongs on the key it came on.

Every Zenoh callback of every process goes through :func:`receive`, so a malformed
or misplaced message is counted, logged with its key, and never reaches (nor
crashes) its receiver.
"""

from __future__ import annotations

import time
from typing import Final

from fdi.errors import ProtocolError
from fdi.protocol.codec import Envelope, RejectCounter, decode
from fdi.protocol.keys import KeyInfo, parse
from fdi.protocol.meaning import RunBounds, problem, stale_send
from fdi.protocol.messages import (
    Command,
    Event,
    Flush,
    HostSteps,
    Message,
    Pose,
    Progress,
    Report,
    Start,
    Steps,
    Summary,
)

__all__ = ["TOPIC_TYPES", "check", "receive"]

#: The message types each topic carries (``alive`` carries none: it is a liveliness token). A host's
#: batch travels on the host's own ``steps`` key (``fdi/<fleet>/<host>/steps``).
TOPIC_TYPES: Final[dict[str, tuple[type, ...]]] = {
    "pose": (Pose,),
    "steps": (Steps, HostSteps),
    "diagnosis": (Event,),
    "cmd": (Command,),
    "summary": (Summary,),
    "progress": (Progress,),
    "start": (Start,),
    "report": (Report,),
    "flush": (Flush,),
    "shard": (Event, Progress, Summary),
}


def check(key: str, msg: Message) -> KeyInfo:
    """Parse ``key`` and check that ``msg`` belongs on it (type, and robot for robot keys).

    Raises
    ------
    ProtocolError
        If the key is invalid or carries another kind of message or robot.
    """
    info = parse(key)
    expected = TOPIC_TYPES.get(info.topic, ())
    if not isinstance(msg, expected):
        wanted = " or ".join(t.__name__ for t in expected) or "no message"
        raise ProtocolError(f"key {key!r} carries {wanted}, got {type(msg).__name__}")
    if info.topic == "shard":  # its events name robots; its progress names the shard
        if isinstance(msg, Progress) and msg.service != info.robot:
            raise ProtocolError(f"key {key!r} is diagnoser {info.robot!r}'s, got the progress of {msg.service!r}")
        return info
    if isinstance(msg, HostSteps):
        if msg.host != info.robot:
            raise ProtocolError(f"key {key!r} is {info.robot!r}'s, got a batch of host {msg.host!r}")
        return info
    robot = getattr(msg, "robot", None) if info.robot is not None else None
    if robot is not None and robot != info.robot:
        raise ProtocolError(f"key {key!r} is robot {info.robot!r}'s, got a message of robot {robot!r}")
    return info


def receive(
    key: str,
    payload: bytes,
    rejects: RejectCounter,
    bounds: RunBounds | None = None,
    robots: tuple[str, ...] = (),
) -> Envelope | None:
    """Decode a payload that arrived on ``key`` and check it belongs there (:func:`check`).

    With ``bounds`` (the receiver's run) it is also checked by meaning
    (:func:`fdi.protocol.meaning.problem`: finite values, a step inside the run,
    a plausible start time, a robot's report with its counts) and, if the bounds
    say so, refused when stamped outside the run (:func:`~fdi.protocol.meaning.stale_send`; the
    first ``Start`` it accepts tells when the run began, and its own backlog is not refused). What fails is
    counted and logged with its key by ``rejects`` and None is returned: a
    malformed or impossible message never reaches, nor crashes, its receiver.
    """
    try:
        env = decode(payload)
        check(key, env.msg)
        if bounds is not None:
            now = time.time()
            why = stale_send(env.send_time, now, bounds) or problem(env.msg, bounds, now, robots)
            if why is not None:
                raise ProtocolError(why)
            if bounds.fresh_s is not None and isinstance(env.msg, Start):
                bounds.start.saw(env.msg.t0)
    except ProtocolError as e:
        rejects.reject(key, e)
        return None
    return env
