"""Zenoh session configuration: the one place that builds configs and opens sessions.

Every process of a deployment is a Zenoh ``client`` of one router (a zenoh-python
session in ``router`` mode started by ``fdi up``, or any router it joins with
``--connect``, a ``zenohd`` included). Multicast scouting and gossip are always off:
a client talks to the router it was given and to nothing it discovers. Endpoints are
``tcp/HOST:PORT`` (loopback by default) or ``tls/HOST:PORT``.

A run may start every session from a Zenoh JSON5 configuration file of its own
(``fdi up --zenoh-config FILE``: TLS certificates, timeouts, anything Zenoh reads),
named to every service by ``$FDI_ZENOH_CONFIG``. What fdi needs is then written over
that file, leaf by leaf: the mode, the endpoints, scouting off, shared memory off and,
in secure mode, the credentials and access control. The file's other settings stay as
they are.
"""

from __future__ import annotations

import json
import os
import re
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import zenoh

from fdi.errors import UserError

__all__ = [
    "CONFIG_ENV",
    "PASSWORD_ENV",
    "USER_ENV",
    "client_config",
    "endpoint_address",
    "error_text",
    "free_endpoint",
    "load_config",
    "local_endpoint",
    "open_session",
    "router_config",
]

#: The environment variable naming the Zenoh JSON5 file every session of a run starts from.
CONFIG_ENV = "FDI_ZENOH_CONFIG"

#: The endpoint protocols fdi accepts (TCP, and TLS over TCP: a router's port is a TCP port either way).
PROTOCOLS = ("tcp", "tls")


def _base(mode: str) -> dict[str, Any]:
    return {
        "mode": mode,
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        # Off: an idle client's network thread used 0.4-0.8 % of a core with it (0 % without), and no
        # message of ours is large enough (3 kB) for zenoh to put it in shared memory anyway.
        "transport": {"shared_memory": {"enabled": False}},
    }


def _leaves(conf: dict[str, Any], prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``("transport/shared_memory/enabled", False)``, ...: every value of ``conf`` that is not a mapping.

    ``transport/auth/usrpwd`` and ``access_control`` are written whole: a file's own
    users or rules must not survive under fdi's.
    """
    for key, value in conf.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and path not in ("transport/auth/usrpwd", "access_control"):
            yield from _leaves(value, path + "/")
        else:
            yield path, value


#: What Zenoh's configuration errors look like: the Rust source place they end with, a serde error, a JSON5 one.
_RUST_PLACE = re.compile(r"\s+at /\S+\.rs:\d+\.?\s*$")
_JSON_ERROR = re.compile(
    r'JSON error: Message \{ msg: "(.*)", location: Some\(Location \{ line: (\d+), column: (\d+) \}\) \}'
)
_SYNTAX_ERROR = re.compile(r"-->\s*(\d+):(\d+)\n.*\n\s*=\s*([^\n]+)", re.DOTALL)


def error_text(e: Exception) -> str:
    """Zenoh's error text without the Rust source location it ends with; a JSON error as ``line L, column C: ...``."""
    text = _RUST_PLACE.sub("", str(e)).strip()
    if m := _JSON_ERROR.fullmatch(text):
        return f"line {m[2]}, column {m[3]}: {m[1]}"
    if m := _SYNTAX_ERROR.fullmatch(text):  # the JSON5 parser's drawing of the place, in one line
        return f"line {m[1]}, column {m[2]}: {m[3]}"
    return text


def load_config(path: str | Path) -> zenoh.Config:
    """Zenoh's own parse and check of a JSON5 (or JSON, YAML) configuration file.

    Raises
    ------
    UserError
        Naming the file and what Zenoh found wrong in it (unreadable, not JSON5, an
        unknown key, a value of the wrong type).
    """
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as e:
        raise UserError(f"{path}: not a Zenoh configuration: {error_text(e)}") from None


def _config(conf: dict[str, Any], base: str | Path | None) -> zenoh.Config:
    """``conf`` alone, or written over the file ``base`` (default: ``$FDI_ZENOH_CONFIG``, if set)."""
    base = base if base is not None else os.environ.get(CONFIG_ENV) or None
    if base is None:
        return zenoh.Config.from_json5(json.dumps(conf))
    out = load_config(base)
    for key, value in _leaves(conf):
        try:
            out.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            raise UserError(f"{base}: cannot set {key} over it: {error_text(e)}") from None
    return out


#: The environment variables a secure-mode service finds its Zenoh user and password in.
USER_ENV, PASSWORD_ENV = "FDI_ZENOH_USER", "FDI_ZENOH_PASSWORD"


def router_config(
    endpoint: str,
    users_file: str | None = None,
    access_control: dict[str, Any] | None = None,
    base: str | Path | None = None,
    mesh: str | None = None,
    zid: str | None = None,
) -> zenoh.Config:
    """A router listening on ``endpoint`` (e.g. ``tcp/127.0.0.1:7447``).

    With ``users_file`` (``user:password`` lines) only those users may connect, and
    ``access_control`` (see :mod:`fdi.protocol.security`) says what each may publish.
    ``base``: a Zenoh configuration file to start from (default ``$FDI_ZENOH_CONFIG``).
    ``mesh``: the endpoint of another router to connect to (the two are then one bus;
    Zenoh retries it until it answers), as ``$FDI_ZENOH_USER`` in secure mode. ``zid``:
    the router's Zenoh id (hex), fixed so that the router meshed to it can name it in
    its access control (a router that connects learns no username of the one it reaches).
    """
    conf = _base("router")
    conf["listen"] = {"endpoints": [endpoint]}
    if zid is not None:
        conf["id"] = zid
    if mesh is not None:
        conf["connect"] = {"endpoints": [mesh]}
    if users_file is not None:
        usrpwd: dict[str, str] = {"dictionary_file": users_file}
        user, password = os.environ.get(USER_ENV), os.environ.get(PASSWORD_ENV)
        if mesh is not None and user and password:
            usrpwd |= {"user": user, "password": password}
        conf["transport"]["auth"] = {"usrpwd": usrpwd}
    if access_control is not None:
        conf["access_control"] = access_control
    return _config(conf, base)


def client_config(
    endpoint: str, user: str | None = None, password: str | None = None, base: str | Path | None = None
) -> zenoh.Config:
    """A client that connects only to the router at ``endpoint``.

    ``endpoint`` may list several routers of one bus, comma-separated (``[deploy]
    routers = 2``): a Zenoh client is connected to one of them, the first that answers,
    and when it loses that one it tries them all again at once.
    Its credentials are ``user``/``password`` if given, else ``$FDI_ZENOH_USER`` and
    ``$FDI_ZENOH_PASSWORD`` if set (secure mode: deploy sets them per service).
    ``base``: a Zenoh configuration file to start from (default ``$FDI_ZENOH_CONFIG``).
    """
    conf = _base("client")
    conf["connect"] = {"endpoints": endpoint.split(",")}
    user = user if user is not None else os.environ.get(USER_ENV)
    password = password if password is not None else os.environ.get(PASSWORD_ENV)
    if user and password:
        conf["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    return _config(conf, base)


def free_endpoint(host: str = "127.0.0.1") -> str:
    """A TCP endpoint on a port that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        port = s.getsockname()[1]
    return f"tcp/{host}:{port}"


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """``tcp/HOST:PORT`` or ``tls/HOST:PORT`` -> ``(HOST, PORT)`` (an IPv6 host without its brackets)."""
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    if proto not in PROTOCOLS or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"expected tcp/HOST:PORT or tls/HOST:PORT (port 1-65535), got {endpoint!r}")
    return host.removeprefix("[").removesuffix("]"), int(port)


def local_endpoint(endpoint: str) -> str:
    """Where a process on the router's own host reaches a router listening on ``endpoint``.

    A router on every interface (``0.0.0.0`` or ``[::]``) is reached on loopback;
    any other endpoint is itself.
    """
    proto, _, rest = endpoint.partition("/")
    host, _, port = rest.rpartition(":")
    loopback = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}.get(host)
    return f"{proto}/{loopback}:{port}" if loopback else endpoint


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session; use it as a context manager so it is always closed."""
    return zenoh.open(conf)
