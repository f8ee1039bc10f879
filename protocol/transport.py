"""Zenoh session configuration: the one place that builds configs and opens sessions.

Every process of a deployment is a Zenoh ``client`` of one router (a zenoh-python
session in ``router`` mode: no ``zenohd`` is installable here). Multicast scouting
is always off and only loopback endpoints are used.
"""

from __future__ import annotations

import json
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


def router_config(endpoint: str) -> zenoh.Config:
    """A router listening on ``endpoint`` (e.g. ``tcp/127.0.0.1:7447``)."""
    conf = _base("router")
    conf["listen"] = {"endpoints": [endpoint]}
    return zenoh.Config.from_json5(json.dumps(conf))


def client_config(endpoint: str) -> zenoh.Config:
    """A client that connects only to the router at ``endpoint``."""
    conf = _base("client")
    conf["connect"] = {"endpoints": [endpoint]}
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
