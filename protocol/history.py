"""Asking the recorder what was published before a restart (``fdi/<fleet>/history/<name>``).

The recorder answers from what it recorded (``fdi.recorder.process``): a robot's
newest batch of steps and a Report of what was recorded of it, or every diagnosis
event so far. The answers are payloads as they travelled; the asker checks each
one on the key it first came on (:func:`fdi.protocol.receive.receive`), as it
would any message: a recorder is no more trusted than the bus.
"""

from __future__ import annotations

import logging

import zenoh

from fdi.protocol import keys

__all__ = ["ask"]

log = logging.getLogger("fdi.history")


def ask(session: zenoh.Session, fleet: str, name: str, timeout: float = 3.0) -> list[bytes]:
    """Every payload the recorder answers ``history/<name>`` with, in its order ([] if none answers)."""
    replies = session.get(keys.history(fleet, name), consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
    out = []
    for reply in replies:
        if reply.ok is not None:
            out.append(reply.ok.payload.to_bytes())
        else:
            log.warning("history/%s: the recorder answered an error", name)
    if not out:
        log.warning("history/%s: no answer from the recorder within %g s", name, timeout)
    return out
