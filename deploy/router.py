"""The router process: a zenoh-python session in router mode (no zenohd is installable here)."""

from __future__ import annotations

import logging
import threading

from fdi.base.service import install_stop_handlers
from fdi.protocol import keys
from fdi.protocol.transport import open_session, router_config

log = logging.getLogger("fdi.router")


def main(endpoint: str, fleet: str) -> int:
    """Entry point of ``fdi router``: listen on ``endpoint`` until SIGINT or SIGTERM."""

    stop = threading.Event()
    install_stop_handlers(stop)
    with open_session(router_config(endpoint)) as session:
        token = session.liveliness().declare_token(keys.liveliness(fleet, "router"))
        log.info("router ready on %s (fleet %s)", endpoint, fleet)
        while not stop.wait(1.0):
            pass
        token.undeclare()
    log.info("router stopped")
    return 0
