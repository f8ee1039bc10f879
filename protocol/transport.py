"""Zenoh session configuration: the one place that builds configs and opens sessions.

Every process of a deployment is a Zenoh ``client`` of one router (a zenoh-python
session in ``router`` mode: no ``zenohd`` is installable here). Multicast scouting
is always off and only loopback endpoints are used.
"""

from __future__ import annotations

import json
import os
import socket
from typing import Any

import zenoh


def _base(mode: str) -> dict[str, Any]:
    return {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # Off: an idle client's network thread used 0.4-0.8 % of a core with it (0 % without), and no
        # message of ours is large enough (3 kB) for zenoh to put it in shared memory anyway.
        "transport": {"shared_memory": {"enabled": False}},
    }


#: The environment variables a secure-mode service finds its Zenoh user and password in.
USER_ENV, PASSWORD_ENV = "FDI_ZENOH_USER", "FDI_ZENOH_PASSWORD"


def router_config(
    endpoint: str, users_file: str | None = None, access_control: dict[str, Any] | None = None
) -> zenoh.Config:
    """A router listening on ``endpoint`` (e.g. ``tcp/127.0.0.1:7447``).

    With ``users_file`` (``user:password`` lines) only those users may connect, and
    ``access_control`` (see :mod:`fdi.protocol.security`) says what each may publish.
    """
    conf = _base("router")
    conf["listen"] = {"endpoints": [endpoint]}
    if users_file is not None:
        conf["transport"]["auth"] = {"usrpwd": {"dictionary_file": users_file}}
    if access_control is not None:
        conf["access_control"] = access_control
    return zenoh.Config.from_json5(json.dumps(conf))


def client_config(endpoint: str, user: str | None = None, password: str | None = None) -> zenoh.Config:
    """A client that connects only to the router at ``endpoint``.

    Its credentials are ``user``/``password`` if given, else ``$FDI_ZENOH_USER`` and
    ``$FDI_ZENOH_PASSWORD`` if set (secure mode: deploy sets them per service).
    """
    conf = _base("client")
    conf["connect"] = {"endpoints": [endpoint]}
    user = user if user is not None else os.environ.get(USER_ENV)
    password = password if password is not None else os.environ.get(PASSWORD_ENV)
    if user and password:
        conf["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    return zenoh.Config.from_json5(json.dumps(conf))


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """``tcp/HOST:PORT`` -> ``(HOST, PORT)``."""
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    if proto != "tcp" or not host or not port.isdigit():
        raise ValueError(f"endpoint: expected tcp/HOST:PORT, got {endpoint!r}")
    return host, int(port)


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session; use it as a context manager so it is always closed."""
    return zenoh.open(conf)
