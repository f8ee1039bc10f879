"""The diagnosers' names, as their liveliness tokens, shard keys and access rules carry them.

``[deploy] diagnosers = D`` runs a first diagnoser and ``D - 1`` standbys beside it;
``[deploy] diagnoser_shards = S`` cuts the fleet over ``S`` shards. Together, every shard has
its first diagnoser and its standbys:

=========  ====================  =========================
shard      first                 standbys
=========  ====================  =========================
1          ``diagnoser``         ``diagnoser-2``, ...
2          ``diagnoser-s2``      ``diagnoser-s2-2``, ...
=========  ====================  =========================

A name's *shard* (the first's name) is what it publishes for: the shard key
``fdi/<fleet>/shard/<shard>``, and, for the first shard, the fleet's diagnosis. Its *rank*
orders it among its shard's diagnosers: the lowest-ranked one alive publishes
(``fdi.diagnoser.standby``).
"""

from __future__ import annotations

import re

__all__ = [
    "DIAGNOSER", "diagnoser_names", "diagnoser_rank", "diagnoser_role", "diagnoser_services", "shard_names", "shard_of",
]  # fmt: skip

#: The first diagnoser's name (the first shard's).
DIAGNOSER = "diagnoser"

_ROLE = re.compile(r"(diagnoser(?:-s([0-9]+))?)(?:-([0-9]+))?")


def diagnoser_names(n: int) -> tuple[str, ...]:
    """The names of ``n`` diagnosers of one shard, in rank order (the lowest rank alive publishes)."""
    return (DIAGNOSER, *(f"{DIAGNOSER}-{i}" for i in range(2, n + 1)))


def shard_names(n: int) -> tuple[str, ...]:
    """The first diagnosers of ``n`` shards: ``diagnoser`` (the first shard's, which merges the fleet's diagnosis),
    then ``diagnoser-s2``, ``diagnoser-s3``, ..."""
    return (DIAGNOSER, *(f"{DIAGNOSER}-s{i}" for i in range(2, n + 1)))


def diagnoser_services(shards: int, per_shard: int) -> tuple[str, ...]:
    """Every diagnoser of ``shards`` shards of ``per_shard`` diagnosers each: shard by shard, each shard's first,
    then its standbys (``diagnoser``, ``diagnoser-2``, ``diagnoser-s2``, ``diagnoser-s2-2``, ...)."""
    return tuple(s if r == 1 else f"{s}-{r}" for s in shard_names(shards) for r in range(1, per_shard + 1))


def diagnoser_role(name: str) -> tuple[str, int] | None:
    """A diagnoser's shard (its first's name) and rank in it (1: the first); None for a name no diagnoser has."""
    m = _ROLE.fullmatch(name)
    if m is None or any(n is not None and int(n) < 2 for n in (m.group(2), m.group(3))):
        return None  # diagnoser-s1 is diagnoser, diagnoser-1 diagnoser itself: neither is a name
    return m.group(1), int(m.group(3) or 1)


def shard_of(name: str) -> str:
    """The shard a diagnoser publishes for (:func:`diagnoser_role`); any other name is its own."""
    role = diagnoser_role(name)
    return role[0] if role is not None else name


def diagnoser_rank(name: str) -> int | None:
    """The rank of an unsharded diagnoser's name (``diagnoser`` is 1, ``diagnoser-2`` 2, ...); None for any other."""
    role = diagnoser_role(name)
    return role[1] if role is not None and role[0] == DIAGNOSER else None
