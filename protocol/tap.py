"""A viewer's tap on a fleet: read-only subscriptions to what the recorder records, into a bounded inbox.

The viewers (the Foxglove bridge, the ROS 2 bridge) must never slow the fleet down:
the robots publish with congestion control ``BLOCK``, so a subscriber that stops
reading could hold them back. A :class:`FleetTap` therefore only subscribes (it
publishes nothing but its liveliness token), its Zenoh callback only appends to a
bounded :class:`Inbox` that drops the oldest when full (and counts it), and one
thread takes what waits every period (:meth:`FleetTap.run`) and decodes it as every
receiver does (:meth:`FleetTap.messages`: by form, key and meaning; rejections
counted).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Final

import zenoh

from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter
from fdi.protocol.messages import Message
from fdi.protocol.receive import receive

__all__ = ["MAX_QUEUE", "FleetTap", "Inbox"]

#: Payloads waiting at most (a 3-robot fleet sends about 40 a second); older ones are dropped.
MAX_QUEUE: Final = 10_000

#: One payload as it came: its key, its bytes, when it was received (ns since the epoch).
Item = tuple[str, bytes, int]


class Inbox:
    """A bounded queue a Zenoh callback can always put into: when full, the oldest item is dropped.

    ``put`` never blocks and never takes a lock (a ``deque`` with ``maxlen``); ``dropped``
    counts what was pushed out (without a lock either: a statistic). ``take`` empties it for
    the one consuming thread.
    """

    def __init__(self, maxlen: int = MAX_QUEUE) -> None:
        self._items: deque[Item] = deque(maxlen=maxlen)
        self.dropped = 0

    def put(self, key: str, payload: bytes, recv_ns: int) -> None:
        if len(self._items) == self._items.maxlen:
            self.dropped += 1
        self._items.append((key, payload, recv_ns))

    def take(self) -> list[Item]:
        """Everything waiting, oldest first."""
        out = []
        while self._items:
            out.append(self._items.popleft())
        return out

    def __len__(self) -> int:
        return len(self._items)


class FleetTap:
    """Subscriptions of the viewer ``service`` on ``fleet``; ready (its token declared) once they exist."""

    def __init__(self, session: zenoh.Session, fleet: str, service: str, logger: logging.Logger) -> None:
        self.inbox = Inbox()
        self.stop = threading.Event()
        self.rejects = RejectCounter(logger=logger)
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in keys.recorded(fleet)]
        self._token = session.liveliness().declare_token(keys.liveliness(fleet, service))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.inbox.put(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def messages(self, items: list[Item]) -> Iterator[tuple[str, Message, int]]:
        """The messages of ``items`` that pass every check: ``(key, message, receive time ns)``."""
        for key, payload, recv_ns in items:
            env = receive(key, payload, self.rejects)
            if env is not None:
                yield key, env.msg, recv_ns

    def run(self, drain: Callable[[], object], period: float) -> None:
        """Call ``drain`` every ``period`` seconds until :attr:`stop`; then unsubscribe and drain what is left."""
        while not self.stop.wait(period):
            drain()
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]  # zenoh's stubs leave it untyped
        drain()

    def close(self) -> None:
        self._token.undeclare()  # type: ignore[no-untyped-call]
