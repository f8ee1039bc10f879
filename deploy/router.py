"""The router process: a zenoh-python session in router mode (no zenohd is installable here)."""

from __future__ import annotations

import json
import logging
import threading
from pathlib import Path

from fdi.base.service import install_stop_handlers
from fdi.protocol import keys
from fdi.protocol.transport import open_session, router_config

log = logging.getLogger("fdi.router")


def main(endpoint: str, fleet: str, secure: Path | None = None) -> int:
    """Entry point of ``fdi router``: listen on ``endpoint`` until SIGINT or SIGTERM.

    With ``secure`` (a folder with ``users.txt`` and ``acl.json``, made by deploy)
    only those users connect, each allowed what ``acl.json`` says.
    """

    stop = threading.Event()
    install_stop_handlers(stop)
    conf = router_config(endpoint)
    if secure is not None:
        acl = json.loads((secure / "acl.json").read_text())
        conf = router_config(endpoint, str(secure / "users.txt"), acl)
    with open_session(conf) as session:
        token = session.liveliness().declare_token(keys.liveliness(fleet, "router"))
        log.info("router ready on %s (fleet %s%s)", endpoint, fleet, ", secure" if secure else "")
        while not stop.wait(1.0):
            pass
        token.undeclare()
    log.info("router stopped")
    return 0
