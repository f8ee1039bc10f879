"""The Foxglove bridge service: the fleet live in the Foxglove app, over foxglove-sdk's WebSocket server.

``fdi up --foxglove PORT`` starts it as a service of its own (``fdi foxglove``):
a Zenoh client that subscribes to what the recorder records (every robot's batches
of steps, the diagnosis, the summary, progress, reports, commands) and logs each
message on the channels of :class:`fdi.foxglove_bridge.channels.FleetChannels`,
served on ``ws://127.0.0.1:PORT`` (loopback unless ``--host`` says otherwise).

It must never slow the fleet down (the robots publish with congestion control
``BLOCK``, so a subscriber that stops reading could hold them back):

- it only subscribes; it publishes nothing on Zenoh but its liveliness token;
- a Zenoh callback only appends to a bounded inbox (the oldest is dropped when it is
  full, and counted), and one thread converts, every ``BATCH_S``
  (:class:`~fdi.protocol.tap.FleetTap`, which the ROS 2 bridge shares);
- with no viewer subscribed, nothing is converted at all (counted as ``unwatched``);
- a viewer that reads too slowly loses the oldest messages in the server's own
  per-client backlog (``message_backlog_size``), never blocking the bridge;
- it runs at a lower CPU priority (``nice`` + :data:`NICE`) than the fleet.

Readiness is its liveliness token ``alive/foxglove``, declared once the server listens
and the subscriptions are in place; SIGINT and SIGTERM stop it.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from typing import Final

import foxglove
import zenoh
from foxglove.websocket import WebSocketServer

from fdi.base.service import install_stop_handlers
from fdi.errors import UserError
from fdi.foxglove_bridge.channels import Band, FleetChannels
from fdi.protocol.tap import FleetTap
from fdi.protocol.transport import client_config, open_session

__all__ = ["BATCH_S", "DEFAULT_HOST", "DEFAULT_PORT", "NICE", "SERVICE", "LiveBridge", "main"]

log = logging.getLogger("fdi.foxglove")

#: The service's name (its Zenoh user and liveliness token).
SERVICE: Final = "foxglove"
#: Loopback only, unless asked.
DEFAULT_HOST: Final = "127.0.0.1"
#: Foxglove's own default port for a WebSocket data source.
DEFAULT_PORT: Final = 8765
#: Seconds between two conversions: no thread is woken per message.
BATCH_S: Final = 0.05
#: Messages a slow viewer may have waiting in the server before it loses the oldest.
BACKLOG: Final = 4096
#: How much lower the bridge's CPU priority is than the fleet's.
NICE: Final = 10


class LiveBridge:
    """The fleet's tap; one thread logs what arrives on the Foxglove channels."""

    def __init__(self, session: zenoh.Session, fleet: str, channels: FleetChannels) -> None:
        self.fleet = fleet
        self.channels = channels
        self.unwatched = 0
        self.tap = FleetTap(session, fleet, SERVICE, log)

    def drain(self) -> int:
        """Log everything waiting (or drop it if no viewer watches); return how many were taken."""
        items = self.tap.inbox.take()
        if items and not self.channels.watched():
            self.unwatched += len(items)
            return len(items)
        for key, msg, recv_ns in self.tap.messages(items):
            self.channels.log(key, msg, recv_ns)
        return len(items)

    def run(self) -> None:
        self.tap.run(self.drain, BATCH_S)

    def close(self) -> None:
        self.tap.close()


def _start_server(host: str, port: int, fleet: str, context: foxglove.Context) -> WebSocketServer:
    try:
        return foxglove.start_server(
            name=f"fdi {fleet}", host=host, port=port, context=context, message_backlog_size=BACKLOG
        )
    except (RuntimeError, OverflowError, ValueError) as e:  # a port in use is a RuntimeError ("FoxgloveError: ...")
        raise UserError(f"foxglove: cannot serve on {host}:{port}: {e}") from e


def main(
    endpoint: str,
    fleet: str,
    robots: tuple[str, ...],
    host: str = DEFAULT_HOST,
    port: int = DEFAULT_PORT,
    bands: Mapping[str, Mapping[str, Band]] | None = None,
    sigma: float = 3.0,
) -> int:
    """Entry point of ``fdi foxglove``: serve the fleet on ``ws://host:port`` until SIGINT or SIGTERM."""
    os.nice(NICE)
    context = foxglove.Context()
    server = _start_server(host, port, fleet, context)
    try:
        channels = FleetChannels(context, robots, bands, sigma)
        with open_session(client_config(endpoint)) as session:
            bridge = LiveBridge(session, fleet, channels)
            install_stop_handlers(bridge.tap.stop)
            log.info("foxglove bridge ready: ws://%s:%d (fleet %s)", host, server.port, fleet)
            try:
                bridge.run()
            finally:
                bridge.close()
                channels.close()
        logged = sum(channels.counts.values())
        log.info(
            "foxglove bridge: %d messages logged on %d channels, %d received while no viewer watched, "
            "%d dropped (queue full), %d rejected",
            logged, len(channels.counts), bridge.unwatched, bridge.tap.inbox.dropped, bridge.tap.rejects.total,
        )  # fmt: skip
    finally:
        server.stop()
    return 0
