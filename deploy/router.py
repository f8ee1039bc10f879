"""The router process: a zenoh-python session in router mode (no zenohd is installable here).

With ``[deploy] routers = 2`` deploy starts a second one, ``router-2``, that connects to
the first (``--mesh``): the two are one bus, and every client lists both, so when
one goes its clients are on the other within milliseconds (``fdi.protocol.transport``).
"""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

from fdi.base.service import install_stop_handlers
from fdi.protocol import keys
from fdi.protocol.security import router_zid
from fdi.protocol.transport import open_session, router_config

log = logging.getLogger("fdi.router")


def main(
    endpoint: str,
    fleet: str,
    secure: Path | None = None,
    mesh: str | None = None,
    name: str = "router",
    fixed_id: bool = False,
) -> int:
    """Entry point of ``fdi router``: listen on ``endpoint`` until SIGINT or SIGTERM.

    With ``secure`` (a folder with ``users.txt`` and ``acl.json``, made by deploy)
    only those users connect, each allowed what ``acl.json`` says. With ``mesh`` it
    connects to the router there (as ``name``, its own user in secure mode); with
    ``fixed_id`` it takes the Zenoh id the router meshed with it names it by.
    """

    stop = threading.Event()
    install_stop_handlers(stop)
    zid = router_zid(fleet, name) if fixed_id else None
    conf = router_config(endpoint, mesh=mesh, zid=zid)
    if secure is not None:
        acl = json.loads((secure / "acl.json").read_text())
        conf = router_config(endpoint, str(secure / "users.txt"), acl, mesh=mesh, zid=zid)
    with open_session(conf) as session:
        token = session.liveliness().declare_token(keys.liveliness(fleet, name))
        log.info("%s ready on %s (fleet %s%s%s)", name, endpoint, fleet, ", secure" if secure else "",
                 f", meshed with {mesh}" if mesh else "")  # fmt: skip
        while not stop.wait(1.0):
            pass
        token.undeclare()
    log.info("router stopped")
    return 0
