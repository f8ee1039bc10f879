"""Secure mode: one Zenoh user per process, and a router that lets each publish only its own keys.

``fdi up --secure`` makes, per run, a password for every service and for deploy
(:func:`make_credentials`), the router's user dictionary, and an access-control
configuration (:func:`access_control`) that denies everything by default and
then allows:

- everybody (authenticated) to subscribe to the fleet's keys and receive what
  they subscribed to, and to declare its own liveliness token;
- a robot to publish its pose, its steps, its report and progress;
- the diagnoser to publish the diagnosis, the summary, flush requests, its report and progress, and the
  recovery's commands to the robots (``fdi.diagnoser.recovery``); a diagnoser shard its own shard key, and
  (but the first) neither the diagnosis, nor the summary, nor commands;
- the recorder to publish its report, and to answer ``history/*`` (what a
  restarted robot or diagnoser asks for);
- a robot to ask ``history/<itself>``, the diagnoser ``history/diagnosis``;
- deploy (``fdi up`` and ``fdi inject``) to publish the start, commands, and the
  reports of robots that died.

A viewer (the Foxglove bridge) may only read: :func:`with_viewer` adds it.

Two meshed routers (``[deploy] routers = 2``) forward everything to each other. The
second connects to the first as its own user; the first cannot be named by a user
on the second (the connecting side of a Zenoh link learns no username), so it is
named by its Zenoh id, which deploy fixes (:func:`router_zid`). Both read the same
access control, with the link's rule, ``mesh``, for both.

A process without credentials cannot connect, and a robot cannot publish
another robot's pose, a command, a start or a summary (the router drops it).
A fleet split over several ``fdi up``s shares one folder of passwords
(:func:`fleet_credentials`): the router knows only the users it was given.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from fdi.errors import UserError
from fdi.protocol import keys
from fdi.protocol.diagnosers import DIAGNOSER, shard_of

__all__ = [
    "DEPLOY_USER",
    "VIEWERS",
    "Credentials",
    "access_control",
    "fleet_credentials",
    "load_credentials",
    "make_credentials",
    "router_zid",
    "with_viewer",
]

#: The Zenoh user of ``fdi up`` itself and of ``fdi inject``.
DEPLOY_USER = "deploy"

#: The services that may only read the fleet's keys.
VIEWERS = ("foxglove", "ros2")

Credentials = dict[str, str]  # user -> password

#: Everything a router forwards to the router meshed with it, both ways.
MESH_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                 "liveliness_query", "declare_liveliness_subscriber"]  # fmt: skip


def router_zid(fleet: str, name: str) -> str:
    """The fixed Zenoh id (32 hex digits) of a fleet's router ``name``."""
    return "f" + hashlib.sha256(f"{fleet}/{name}".encode()).hexdigest()[:31]


def make_credentials(services: list[str], folder: Path) -> Credentials:
    """A random password per service and for deploy, saved (mode 0600) where only this user reads them."""
    creds = {name: secrets.token_urlsafe(24) for name in [*services, DEPLOY_USER]}
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    for name, text in (
        ("users.txt", "".join(f"{u}:{p}\n" for u, p in creds.items())),
        ("users.json", json.dumps(creds)),
    ):
        path = folder / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
    return creds


def load_credentials(folder: Path) -> Credentials:
    """The credentials :func:`make_credentials` saved."""
    data: Credentials = json.loads((folder / "users.json").read_text())
    return data


def _rule(rid: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def access_control(
    fleet: str,
    robots: tuple[str, ...],
    hosts: Mapping[str, tuple[str, ...]] | None = None,
    diagnosers: tuple[str, ...] = ("diagnoser",),
    routers: tuple[str, ...] = ("router",),
) -> dict[str, Any]:
    """The router's ``access_control`` section for a fleet of ``robots``.

    With ``hosts`` (a robot host's name and the robots it runs), the robots of a
    host are not users: the host is, and it may publish its robots' keys and
    declare their liveliness tokens, and nobody else's. Every one of ``diagnosers``
    (a standby beside the first) may publish what a diagnoser publishes.
    """
    f = f"{keys.PREFIX}/{fleet}"
    hosts = dict(hosts or {})
    hosted = {r for rs in hosts.values() for r in rs}
    alone = tuple(r for r in robots if r not in hosted)
    everyone = ["router", "recorder", *diagnosers, DEPLOY_USER, *alone, *hosts]
    rules = [
        # Subscribing and receiving is open to every authenticated process of the fleet.
        _rule("read", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], ["ingress"],
              [f"{f}/**"]),
        # What the router sends a client: messages, and the declarations (subscribers, tokens) it forwards.
        _rule("receive", ["put", "delete", "reply", "query", "declare_subscriber", "declare_queryable",
                          "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
              ["egress"], [f"{f}/**"]),
        _rule("deploy-put", ["put"], ["ingress"], [keys.start(fleet), f"{f}/cmd/*", keys.report_all(fleet)]),
        _rule("deploy-alive", ["liveliness_token"], ["ingress"], [keys.liveliness(fleet, DEPLOY_USER)]),
    ]  # fmt: skip
    policies = [
        {"rules": ["read", "receive"], "subjects": everyone},
        {"rules": ["deploy-put", "deploy-alive"], "subjects": [DEPLOY_USER]},
    ]
    # A diagnoser shard's own key (``[deploy] diagnoser_shards``); the fleet's diagnosis, summary and the
    # recovery's commands (fdi.diagnoser.recovery) are the first diagnoser's and its standbys', not a later shard's.
    own: dict[str, list[str]] = {
        d: [keys.shard(fleet, shard_of(d)), keys.flush(fleet), keys.progress(fleet), keys.report(fleet, d)]
        + ([] if shard_of(d) != DIAGNOSER else [keys.diagnosis(fleet), keys.summary(fleet), f"{f}/cmd/*"])
        for d in diagnosers
    }
    own |= {"recorder": [keys.report(fleet, "recorder"), keys.progress(fleet)], "router": []}
    runs = {r: (r,) for r in alone} | hosts  # each robot's user, or its host's: the robots it publishes for
    for user, rs in runs.items():
        own[user] = [e for r in rs for e in (keys.pose(fleet, r), keys.steps(fleet, r), keys.report(fleet, r))]
        if user in hosts:  # a host's batch of all its robots' steps
            own[user].append(keys.steps(fleet, user))
        own[user].append(keys.progress(fleet))
    # The history a restarted service asks the recorder for (its queryable answers everyone's).
    asks = {d: [keys.history(fleet, keys.HISTORY_DIAGNOSIS)] for d in diagnosers}
    asks |= {user: [keys.history(fleet, r) for r in rs] for user, rs in runs.items()}
    rules.append(_rule("recorder-history", ["declare_queryable", "reply"], ["ingress"], [keys.history_all(fleet)]))
    for name, exprs in own.items():
        tokens = [keys.liveliness(fleet, r) for r in hosts.get(name, ())] + [keys.liveliness(fleet, name)]
        rules.append(_rule(f"{name}-alive", ["liveliness_token"], ["ingress"], tokens))
        names = [f"{name}-alive"]
        if exprs:
            rules.append(_rule(f"{name}-put", ["put"], ["ingress"], exprs))
            names.append(f"{name}-put")
        if name in asks:
            rules.append(_rule(f"{name}-ask", ["query"], ["ingress"], asks[name]))
            names.append(f"{name}-ask")
        if name == "recorder":
            names.append("recorder-history")
        policies.append({"rules": names, "subjects": [name]})
    subjects = [{"id": name, "usernames": [name]} for name in everyone]
    if len(routers) > 1:  # the link between meshed routers: the later ones by user, the first by its id
        rules.append(_rule("mesh", MESH_MESSAGES, ["ingress", "egress"], [f"{f}/**"]))
        subjects += [{"id": name, "usernames": [name]} for name in routers[1:]]
        subjects.append({"id": "first-router", "zids": [router_zid(fleet, routers[0])]})
        policies.append({"rules": ["mesh"], "subjects": [*routers[1:], "first-router"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def with_viewer(acl: dict[str, Any], fleet: str, name: str) -> dict[str, Any]:
    """``acl`` (:func:`access_control`) with one more user that may only read (a viewer such as the Foxglove bridge).

    It joins the policy that subscribes and receives, and may declare its own
    liveliness token (its readiness); it may publish nothing.
    """
    rule = f"{name}-alive"
    acl["rules"].append(_rule(rule, ["liveliness_token"], ["ingress"], [keys.liveliness(fleet, name)]))
    reading = next(p for p in acl["policies"] if "read" in p["rules"])
    reading["subjects"].append(name)
    acl["policies"].append({"rules": [rule], "subjects": [name]})
    acl["subjects"].append({"id": name, "usernames": [name]})
    return acl


def fleet_credentials(
    folder: Path,
    services: list[str],
    fleet: str,
    robots: tuple[str, ...],
    shared: Path | None,
    router: bool,
    hosts: Mapping[str, tuple[str, ...]] | None = None,
    diagnosers: tuple[str, ...] = ("diagnoser",),
    routers: tuple[str, ...] = ("router",),
) -> Credentials:
    """The password of every service of a fleet and deploy's, and (where the router runs) its access control.

    A whole fleet makes them in ``folder`` (its run folder's ``secrets/``). The parts of a
    split fleet share one folder, ``shared``: the first part makes it, for every service
    and every viewer, the others read it, and ``folder`` links to it (where the router
    and ``fdi inject`` look). With ``router``, ``acl.json`` is written beside them: the
    router reads it when it starts.

    Raises
    ------
    UserError
        ``shared`` cannot be read, or lacks a password for a service of this fleet.
    """
    names = list(services)
    if shared is None:
        creds = make_credentials(names, folder)
    else:
        names += [v for v in VIEWERS if v not in names]
        exists = (shared / "users.json").exists()
        creds = _shared_credentials(shared, names) if exists else make_credentials(names, shared)
        folder.symlink_to(shared, target_is_directory=True)
    if router:
        acl = access_control(fleet, robots, hosts, diagnosers, routers)
        for viewer in (n for n in names if n in VIEWERS):
            acl = with_viewer(acl, fleet, viewer)
        (folder / "acl.json").write_text(json.dumps(acl, indent=2))
    return creds


def _shared_credentials(folder: Path, names: list[str]) -> Credentials:
    """The passwords another part of the fleet made in ``folder``; every service of this fleet must have one."""
    try:
        creds = load_credentials(folder)
    except (OSError, ValueError) as e:
        raise UserError(f"{folder / 'users.json'}: cannot read it: {e}") from None
    missing = [n for n in [*names, DEPLOY_USER] if n not in creds]
    if missing:
        raise UserError(
            f"{folder / 'users.json'} has no password for {', '.join(missing)}: made for another "
            "fleet? Give every part a copy of the same folder, or remove it to make a new one"
        )
    return creds
