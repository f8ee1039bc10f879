"""The run summary: one JSON-able dict, the same for ``fdi sim`` and ``fdi up``.

Keys: ``robots``, ``signature_table`` (``{fault_robot: [0|1 per robot]}``, reference
family, structural), ``innovation_signature_table``, ``isolability``, ``faults``
(injected ground truth), ``events`` and ``alarms`` (in the diagnoser's defined
order: simulation time, kind, fleet order), ``isolated``, ``false_alarms``,
``detection_delay_s``, plus whatever the caller adds (latency, timing, counts).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from agents.faults import Fault
from diagnoser.decision import event_order
from diagnoser.signatures import SignatureTable
from protocol.messages import Event

#: Seconds after a fault ends during which its after-effects still explain alarms.
AFTERMATH_S = 5.0


def event_dict(e: Event) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": e.kind, "t": round(e.t, 6)}
    if e.robot is not None:
        out["robot"] = e.robot
    if e.candidates and e.robot is None:
        out["candidates"] = list(e.candidates)
    if e.signature:
        out["signature"] = list(e.signature)
    if e.channel is not None:
        out["channel"] = e.channel
    if e.wall:
        out["wall"] = e.wall
    return out


def _explains(fault: Fault, robot: str, t: float, table: SignatureTable) -> bool:
    j = table.robots.index(fault.robot)
    i = table.robots.index(robot)
    end = fault.end + AFTERMATH_S if math.isfinite(fault.end) else math.inf
    return bool(table.reference[j][i]) and fault.start <= t <= end


def summarize(
    table: SignatureTable, faults: Iterable[Fault], events: Iterable[Event], alarms: Iterable[Event]
) -> dict[str, Any]:
    """Summary of a diagnosed run against its ground truth."""
    faults = tuple(faults)
    events = event_order((e for e in events if e.kind != "alarm"), table.robots)
    alarms = event_order(alarms, table.robots)
    false_alarms = [a for a in alarms if not any(_explains(f, a.robot or "", a.t, table) for f in faults)]
    delays: dict[str, float | None] = {}
    for r in table.robots:
        starts = [f.start for f in faults if _explains(f, r, f.start, table)]
        if not starts:
            delays[r] = None
            continue
        onset = min(starts)
        hits = [a.t for a in alarms if a.robot == r and a.t >= onset]
        delays[r] = round(min(hits) - onset, 6) if hits else None
    return {
        "robots": list(table.robots),
        "signature_table": table.as_dict(),
        "innovation_signature_table": {r: list(table.innovation(j)) for j, r in enumerate(table.robots)},
        "isolability": table.isolability(),
        "faults": [f.as_dict() for f in faults],
        "events": [event_dict(e) for e in events],
        "alarms": [event_dict(a) for a in alarms],
        "isolated": list(dict.fromkeys(e.robot for e in events if e.kind == "isolated" and e.robot)),
        "false_alarms": [event_dict(a) for a in false_alarms],
        "detection_delay_s": delays,
    }
