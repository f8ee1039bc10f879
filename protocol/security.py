"""Secure mode: one Zenoh user per process, and a router that lets each publish only its own keys.

``fdi up --secure`` makes, per run, a password for every service and for deploy
(:func:`make_credentials`), the router's user dictionary, and an access-control
configuration (:func:`access_control`) that denies everything by default and
then allows:

- everybody (authenticated) to subscribe to the fleet's keys and receive what
  they subscribed to, and to declare its own liveliness token;
- a robot to publish its pose, its steps, its report and progress;
- the diagnoser to publish the diagnosis, the summary, its report and progress;
- the recorder to publish its report, and to answer ``history/*`` (what a
  restarted robot or diagnoser asks for);
- a robot to ask ``history/<itself>``, the diagnoser ``history/diagnosis``;
- deploy (``fdi up`` and ``fdi inject``) to publish the start, commands, and the
  reports of robots that died.

A process without credentials cannot connect, and a robot cannot publish
another robot's pose, a command, a start or a summary (the router drops it).
"""

from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any

from fdi.protocol import keys

__all__ = ["DEPLOY_USER", "Credentials", "access_control", "load_credentials", "make_credentials"]

#: The Zenoh user of ``fdi up`` itself and of ``fdi inject``.
DEPLOY_USER = "deploy"

Credentials = dict[str, str]  # user -> password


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


def access_control(fleet: str, robots: tuple[str, ...]) -> dict[str, Any]:
    """The router's ``access_control`` section for a fleet of ``robots``."""
    f = f"{keys.PREFIX}/{fleet}"
    everyone = ["router", "recorder", "diagnoser", DEPLOY_USER, *robots]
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
    own: dict[str, list[str]] = {
        "diagnoser": [
            keys.diagnosis(fleet),
            keys.summary(fleet),
            keys.progress(fleet),
            keys.report(fleet, "diagnoser"),
        ],
        "recorder": [keys.report(fleet, "recorder"), keys.progress(fleet)],
        "router": [],
    }
    for r in robots:
        own[r] = [keys.pose(fleet, r), keys.steps(fleet, r), keys.report(fleet, r), keys.progress(fleet)]
    # The history a restarted service asks the recorder for (its queryable answers everyone's).
    asks = {"diagnoser": [keys.history(fleet, keys.HISTORY_DIAGNOSIS)]} | {r: [keys.history(fleet, r)] for r in robots}
    rules.append(_rule("recorder-history", ["declare_queryable", "reply"], ["ingress"], [keys.history_all(fleet)]))
    for name, exprs in own.items():
        rules.append(_rule(f"{name}-alive", ["liveliness_token"], ["ingress"], [keys.liveliness(fleet, name)]))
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
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}
