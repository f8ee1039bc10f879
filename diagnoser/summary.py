"""The run summary: one JSON-able dict, the same for ``fdi sim``, ``fdi up`` and ``fdi diagnose``, and its text.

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

from fdi.base.scenario import Fault, Scenario
from fdi.diagnoser.order import event_order
from fdi.diagnoser.signatures import SignatureTable
from fdi.protocol.messages import Event

__all__ = ["AFTERMATH_S", "event_dict", "format_summary", "run_fields", "summarize"]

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


def run_fields(scenario: Scenario) -> dict[str, Any]:
    """What every summary says about the run it describes."""
    return {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "detector": scenario.diagnoser.detector,
        "coupling": scenario.coupling,
    }


def format_summary(summary: dict[str, Any], scenario: Scenario) -> str:
    """The human-readable run summary (what ``fdi sim`` and ``fdi up`` print)."""
    ids = summary["robots"]
    lines = [
        f"scenario {summary.get('scenario', scenario.name)}: {len(ids)} robots ({', '.join(ids)}), "
        f"{scenario.duration:g} s at {1 / scenario.te:g} Hz, seed {summary.get('seed', scenario.seed)}, "
        f"coupling {scenario.coupling}, detector {summary.get('detector', scenario.diagnoser.detector)}",
    ]
    if summary["faults"]:
        for f in summary["faults"]:
            what = f"{f['kind']} {f.get('magnitude', '')} on {f['robot']}" + (
                f".{f['target']}" if "target" in f else ""
            )
            span = f"from t = {f['start']:g} s" + (f" to {f['end']:g} s" if "end" in f else "")
            lines.append(f"injected: {what} {span}")
    else:
        lines.append("injected: no faults")
    lines.append("signature table (reference residuals a fault fires):")
    width = max(len(r) for r in ids) + 2
    lines.append("  " + "fault on".ljust(10) + "".join(r.rjust(width) for r in ids))
    for r, row in summary["signature_table"].items():
        lines.append("  " + r.ljust(10) + "".join(str(v).rjust(width) for v in row))
    if not summary["events"]:
        lines.append("events: none")
    else:
        lines.append("events:")
        for e in summary["events"]:
            who = e.get("robot") or ("{" + ", ".join(e.get("candidates", [])) + "}" if e.get("candidates") else "")
            extra = f"  channel {e['channel']}" if "channel" in e else ""
            if "signature" in e:
                n = len(ids)
                sig = e["signature"]
                extra += f"  reference {sig[:n]} innovation {sig[n:]}"
            lines.append(f"  t = {e['t']:7.3f} s  {e['kind']:<9} {who}{extra}")
    delays = ", ".join(f"{r} {d:.2f} s" if d is not None else f"{r} -" for r, d in summary["detection_delay_s"].items())
    lines.append(f"detection delay: {delays}")
    lines.append(f"false alarms: {len(summary['false_alarms'])}")
    truth = sorted({f["robot"] for f in summary["faults"]})
    lines.append(
        f"result: isolated {', '.join(summary['isolated']) or 'nothing'}"
        + (f" (injected on {', '.join(truth)})" if truth else "")
    )
    for edge, st in summary.get("latency_ms", {}).items():
        if not st.get("n"):
            lines.append(f"edge latency {edge}: no messages arrived")
            continue
        lines.append(
            f"edge latency {edge}: p50 {st['p50']:.2f} ms, p99 {st['p99']:.2f} ms "
            f"(transport p50 {st['transport_p50_ms']:.2f} ms + emulated {st['emulated_mean_ms']:.1f} ms), n {st['n']}"
        )
    for robot, t in summary.get("timing", {}).items():
        if not t.get("ticks"):
            continue
        lines.append(
            f"timing {robot}: {t['ticks']} ticks, {t['late_ticks']} late, lag p50 {t['lag_ms_p50']:.1f} ms "
            f"p99 {t['lag_ms_p99']:.1f} ms max {t['lag_ms_max']:.0f} ms, {t['stale_ticks']} with stale inputs"
        )
    for gap in summary.get("gaps", []):
        end = f"{gap['to']:g} s" if gap.get("to") is not None else "the end"
        lines.append(
            f"gap: {gap['service']} exited with code {gap['exit_code']} at t = {gap['from']:g} s, "
            f"restarted, back at {end}: what it would have sent or received meanwhile is missing"
        )
    if summary.get("complete") is False:
        lines.append("WARNING: the run did not complete: " + str(summary.get("incomplete_reason", "")))
    if "plots" in summary:
        lines.append("plots: " + ", ".join(summary["plots"]))
    return "\n".join(lines)
