"""Zenoh key expressions of the fleet: the one place that formats and parses them.

Every key lives under ``fdi/<fleet>/``::

    fdi/<fleet>/<robot>/pose        every step: what followers use (true and estimated state)
    fdi/<fleet>/<robot>/steps       every few steps: a batch of whole steps (diagnoser, recorder)
    fdi/<fleet>/diagnosis           diagnosis events
    fdi/<fleet>/cmd/<robot>         run-time commands to one robot
    fdi/<fleet>/summary             the diagnoser's final summary
    fdi/<fleet>/progress            heartbeats of the services
    fdi/<fleet>/start               the deployment's start signal
    fdi/<fleet>/flush               the diagnoser's request: send your steps up to k now
    fdi/<fleet>/report/<service>    a service's report (counts, latencies)
    fdi/<fleet>/alive/<service>     liveliness tokens
    fdi/<fleet>/history/<name>      the recorder's queryable: a robot's last steps, or the diagnosis
    fdi/<fleet>/shard/<diagnoser>   a diagnoser shard's own events, progress and summary ([deploy] diagnoser_shards)

Names may not be empty, contain ``/ * $ ? #`` or whitespace; a robot may not be
called ``cmd``, ``alive``, ``report``, ``history``, ``shard`` or ``diagnosis`` (its keys would read as one of
those).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Final

from fdi.errors import ProtocolError

__all__ = [
    "HISTORY_DIAGNOSIS",
    "PREFIX",
    "RESERVED_ROBOTS",
    "ROBOT_TOPICS",
    "TOPICS",
    "KeyInfo",
    "alive_all",
    "all_keys",
    "check_robot_name",
    "command",
    "diagnosis",
    "flush",
    "history",
    "history_all",
    "liveliness",
    "parse",
    "pose",
    "progress",
    "recorded",
    "report",
    "report_all",
    "shard",
    "shard_all",
    "start",
    "steps",
    "steps_all",
    "summary",
]

PREFIX: Final = "fdi"
#: Topics published by a robot under ``fdi/<fleet>/<robot>/``.
ROBOT_TOPICS: Final = ("pose", "steps")
#: Topics of the whole fleet under ``fdi/<fleet>/``.
FLEET_TOPICS: Final = ("diagnosis", "summary", "progress", "start", "flush")
#: Every topic :func:`parse` can return.
TOPICS: Final = (*ROBOT_TOPICS, *FLEET_TOPICS, "cmd", "alive", "report", "history", "shard")
#: ``history/<name>`` for the diagnosis events (any other name is a robot).
HISTORY_DIAGNOSIS: Final = "diagnosis"

_FORBIDDEN: Final = frozenset("/*$?#")
RESERVED_ROBOTS: Final = frozenset({"cmd", "alive", "report", "history", "shard", HISTORY_DIAGNOSIS})


@dataclass(frozen=True, slots=True)
class KeyInfo:
    """What a key expression names: fleet, robot (or service for ``alive``) and topic."""

    fleet: str
    robot: str | None
    topic: str

    @property
    def service(self) -> str | None:
        """The service of an ``alive`` key (None for other topics)."""
        return self.robot if self.topic == "alive" else None


def _name(value: object, what: str) -> str:
    if not isinstance(value, str):
        raise ProtocolError(f"invalid {what} name {value!r}: expected a string")
    if not value:
        raise ProtocolError(f"invalid {what} name {value!r}: empty")
    bad = sorted({c for c in value if c in _FORBIDDEN or c.isspace()})
    if bad:
        shown = ", ".join(repr(c) for c in bad)
        raise ProtocolError(f"invalid {what} name {value!r}: contains {shown} (no '/', '*', '$', '?', '#', whitespace)")
    return value


def _fleet(fleet: str) -> str:
    return _name(fleet, "fleet")


def _robot(robot: str) -> str:
    _name(robot, "robot")
    if robot in RESERVED_ROBOTS:
        raise ProtocolError(f"invalid robot name {robot!r}: reserved for keys ({', '.join(sorted(RESERVED_ROBOTS))})")
    return robot


def pose(fleet: str, robot: str) -> str:
    """``fdi/<fleet>/<robot>/pose``: one robot's pose of every step, for its followers."""
    return f"{PREFIX}/{_fleet(fleet)}/{_robot(robot)}/pose"


def steps(fleet: str, robot: str) -> str:
    """``fdi/<fleet>/<robot>/steps``: one robot's batches of whole steps."""
    return f"{PREFIX}/{_fleet(fleet)}/{_robot(robot)}/steps"


def diagnosis(fleet: str) -> str:
    """``fdi/<fleet>/diagnosis``."""
    return f"{PREFIX}/{_fleet(fleet)}/diagnosis"


def command(fleet: str, robot: str) -> str:
    """``fdi/<fleet>/cmd/<robot>``."""
    return f"{PREFIX}/{_fleet(fleet)}/cmd/{_robot(robot)}"


def summary(fleet: str) -> str:
    """``fdi/<fleet>/summary``: the diagnoser's final summary."""
    return f"{PREFIX}/{_fleet(fleet)}/summary"


def progress(fleet: str) -> str:
    """``fdi/<fleet>/progress``."""
    return f"{PREFIX}/{_fleet(fleet)}/progress"


def liveliness(fleet: str, service: str) -> str:
    """``fdi/<fleet>/alive/<service>``: the liveliness token of one service."""
    return f"{PREFIX}/{_fleet(fleet)}/alive/{_name(service, 'service')}"


def start(fleet: str) -> str:
    """``fdi/<fleet>/start``: the deployment's start signal."""
    return f"{PREFIX}/{_fleet(fleet)}/start"


def flush(fleet: str) -> str:
    """``fdi/<fleet>/flush``: the diagnoser asks every robot for its steps up to a step, now."""
    return f"{PREFIX}/{_fleet(fleet)}/flush"


def report(fleet: str, service: str) -> str:
    """``fdi/<fleet>/report/<service>``: one service's report."""
    return f"{PREFIX}/{_fleet(fleet)}/report/{_name(service, 'service')}"


def history(fleet: str, name: str) -> str:
    """``fdi/<fleet>/history/<name>``: what the recorder answers a restarted service with.

    ``name`` is a robot (its newest batch of steps and what was recorded of it) or
    :data:`HISTORY_DIAGNOSIS` (every diagnosis event so far).
    """
    return f"{PREFIX}/{_fleet(fleet)}/history/{_name(name, 'history')}"


def history_all(fleet: str) -> str:
    """``fdi/<fleet>/history/*``: the recorder's queryable."""
    return f"{PREFIX}/{_fleet(fleet)}/history/*"


def shard(fleet: str, diagnoser: str) -> str:
    """``fdi/<fleet>/shard/<diagnoser>``: a diagnoser shard's own events, its progress and its summary, in order."""
    return f"{PREFIX}/{_fleet(fleet)}/shard/{_name(diagnoser, 'diagnoser')}"


def shard_all(fleet: str) -> str:
    """``fdi/<fleet>/shard/*``: every diagnoser shard's (what each shard hears the others on)."""
    return f"{PREFIX}/{_fleet(fleet)}/shard/*"


def report_all(fleet: str) -> str:
    """``fdi/<fleet>/report/*``: every service's report."""
    return f"{PREFIX}/{_fleet(fleet)}/report/*"


def steps_all(fleet: str) -> str:
    """``fdi/<fleet>/*/steps``: every robot's batches (what the diagnoser subscribes to)."""
    return f"{PREFIX}/{_fleet(fleet)}/*/steps"


def recorded(fleet: str) -> tuple[str, ...]:
    """What the recorder subscribes to: everything of the fleet but the poses (the batches hold them)."""
    f = _fleet(fleet)
    return (
        steps_all(f),
        *(f"{PREFIX}/{f}/{topic}" for topic in FLEET_TOPICS),
        f"{PREFIX}/{f}/cmd/*",
        report_all(f),
    )


def check_robot_name(robot: str) -> str:
    """Return ``robot`` if it can be used in key expressions, else raise ProtocolError."""
    return _robot(robot)


def all_keys(fleet: str) -> str:
    """``fdi/<fleet>/**``: everything of one fleet (what the recorder subscribes to)."""
    return f"{PREFIX}/{_fleet(fleet)}/**"


def alive_all(fleet: str) -> str:
    """``fdi/<fleet>/alive/*``: every liveliness token of one fleet."""
    return f"{PREFIX}/{_fleet(fleet)}/alive/*"


@lru_cache(maxsize=4096)
def parse(key: str) -> KeyInfo:
    """Invert the formatters above.

    Parameters
    ----------
    key : a concrete key expression (no wildcards).

    Returns
    -------
    KeyInfo
        ``robot`` is None for fleet topics and holds the service for ``alive``.

    Raises
    ------
    ProtocolError
        If ``key`` is not one the formatters produce.
    """
    if not isinstance(key, str):
        raise ProtocolError(f"invalid key {key!r}: expected a string")
    parts = key.split("/")
    if len(parts) not in (3, 4) or parts[0] != PREFIX:
        raise ProtocolError(f"invalid key {key!r}: expected {PREFIX}/<fleet>/<topic> or {PREFIX}/<fleet>/<a>/<b>")
    try:
        fleet = _fleet(parts[1])
        if len(parts) == 3:
            if parts[2] not in FLEET_TOPICS:
                raise ProtocolError(f"unknown fleet topic {parts[2]!r} (known: {', '.join(FLEET_TOPICS)})")
            return KeyInfo(fleet, None, parts[2])
        a, b = parts[2], parts[3]
        if a == "cmd":
            return KeyInfo(fleet, _robot(b), "cmd")
        if a == "alive":
            return KeyInfo(fleet, _name(b, "service"), "alive")
        if a == "report":
            return KeyInfo(fleet, _name(b, "service"), "report")
        if a == "history":
            return KeyInfo(fleet, _name(b, "history"), "history")
        if a == "shard":
            return KeyInfo(fleet, _name(b, "diagnoser"), "shard")
        if b not in ROBOT_TOPICS:
            raise ProtocolError(f"unknown robot topic {b!r} (known: {', '.join(ROBOT_TOPICS)})")
        return KeyInfo(fleet, _robot(a), b)
    except ProtocolError as e:
        raise ProtocolError(f"invalid key {key!r}: {e}") from None
