"""The run summary: one JSON-able dict, the same for ``fdi sim``, ``fdi up`` and ``fdi diagnose``, and its text.

Keys: ``robots``, ``signature_table`` (``{fault_robot: [0|1 per robot]}``, reference
family, structural), ``innovation_signature_table``, ``isolability`` (these three up to
``DENSE_TABLE_UP_TO`` robots; a bigger fleet's ``signature_table`` is empty, and
``signature_sizes`` counts what each fault fires where that is cheap), ``faults``
(injected ground truth), ``events`` and ``alarms`` (in the diagnoser's defined
order: simulation time, kind, fleet order), ``isolated``, ``false_alarms``,
``detection_delay_s``, ``overloads`` (``[from, to]`` of each), ``identified`` (each isolated robot's fault as
last identified: :func:`identified`), ``recovered`` (each action of the recovery: ``{robot, t, action}``,
``fdi.diagnoser.recovery``), plus whatever the caller adds (latency, timing,
counts, ``shed``: the steps a live diagnoser skipped per robot to keep up).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.diagnoser.order import event_order
from fdi.diagnoser.signatures import SignatureTable
from fdi.protocol.messages import Event, edge_name

__all__ = ["AFTERMATH_S", "event_dict", "format_summary", "identified", "identified_text", "run_fields", "summarize"]

#: Seconds after a fault ends during which its after-effects still explain alarms.
AFTERMATH_S = 5.0


def recovered_entry(e: Event) -> dict[str, Any]:
    """A ``recovered`` event as the summary lists it: ``{robot, t, action}``, and a route's ``follows``."""
    out: dict[str, Any] = {"robot": e.robot, "t": round(e.t, 6), "action": e.channel}
    if e.follows() is not None:
        out["follows"] = list(e.candidates)
    return out


def event_dict(e: Event) -> dict[str, Any]:
    out: dict[str, Any] = {"kind": e.kind, "t": round(e.t, 6)}
    if e.robot is not None:
        out["robot"] = e.robot
    if e.candidates and (e.robot is None or e.kind in ("link", "recovered")):
        out["candidates"] = list(e.candidates)
    if e.signature:
        out["signature"] = list(e.signature)
    if e.channel is not None:
        out["channel"] = e.channel
    if e.wall:
        out["wall"] = e.wall
    if e.onset is not None:
        out["onset"] = round(e.onset, 6)
    if e.size:
        out["size"] = [round(v, 6) for v in e.size]
    return out


def identified(events: Iterable[Event]) -> list[dict[str, Any]]:
    """Each robot's fault as it was last identified (``fdi.diagnoser.identify``), in the order first named:
    ``{robot, kind, target, magnitude, low, high, onset, t}``; ``kind`` ``unidentified`` where no shape fitted,
    ``magnitude`` (and its interval) None where the kind has none."""
    last: dict[str, Event] = {}
    for e in events:
        if e.kind in ("identified", "unidentified") and e.robot:
            last[e.robot] = e
    out = []
    for robot, e in last.items():
        kind, _, target = (e.channel or "").partition(":") if e.kind == "identified" else ("unidentified", "", "")
        magnitude, low, high = (round(v, 6) for v in e.size) if len(e.size) == 3 else (None, None, None)
        out.append({"robot": robot, "kind": kind, "target": target, "magnitude": magnitude, "low": low,
                    "high": high, "onset": e.onset, "t": round(e.t, 6)})  # fmt: skip
    return out


def _explains(fault: Fault, robot: str, t: float, table: SignatureTable) -> bool:
    end = fault.end + AFTERMATH_S if math.isfinite(fault.end) else math.inf
    return fault.start <= t <= end and table.reaches(fault.robot, robot)


def summarize(
    table: SignatureTable, faults: Iterable[Fault], events: Iterable[Event], alarms: Iterable[Event]
) -> dict[str, Any]:
    """Summary of a diagnosed run against its ground truth."""
    faults = tuple(faults)
    robot_faults = [f for f in faults if f.explains_alarms]  # a link or clock fault should fire no alarm
    events = event_order((e for e in events if e.kind != "alarm"), table.robots)
    alarms = event_order(alarms, table.robots)
    false_alarms = [a for a in alarms if not any(_explains(f, a.robot or "", a.t, table) for f in robot_faults)]
    delays: dict[str, float | None] = {}
    for r in table.robots:
        starts = [f.start for f in robot_faults if _explains(f, r, f.start, table)]
        if not starts:
            delays[r] = None
            continue
        onset = min(starts)
        hits = [a.t for a in alarms if a.robot == r and a.t >= onset]
        delays[r] = round(min(hits) - onset, 6) if hits else None
    return {
        "robots": list(table.robots),
        **table.summary_tables(),
        "faults": [f.as_dict() for f in faults],
        "events": [event_dict(e) for e in events],
        "alarms": [event_dict(a) for a in alarms],
        "isolated": list(dict.fromkeys(e.robot for e in events if e.kind == "isolated" and e.robot)),
        "links": list(dict.fromkeys(edge_name(e.candidates, e.robot) for e in events if e.kind == "link")),
        "clocks": list(dict.fromkeys(e.robot for e in events if e.kind == "clock" and e.robot)),
        "overloads": overload_spans(events),
        "identified": identified(events),
        "recovered": [recovered_entry(e) for e in events if e.kind == "recovered"],
        "false_alarms": [event_dict(a) for a in false_alarms],
        "detection_delay_s": delays,
    }


def identified_text(ident: dict[str, Any]) -> str:
    """One identification as a line: ``s1: offset on x, 0.51 [0.47, 0.55] from t = 15.00 s``."""
    what = ident["kind"] + (f" on {ident['target']}" if ident.get("target") else "")
    if ident.get("magnitude") is not None:
        what += f", {ident['magnitude']:.3g} [{ident['low']:.3g}, {ident['high']:.3g}]"
    onset = f" from t = {ident['onset']:.2f} s" if ident.get("onset") is not None else ""
    return f"{ident['robot']}: {what}{onset}"


def overload_spans(events: Iterable[Event]) -> list[list[float | None]]:
    """``[from, to]`` of each overload (simulation s; ``to`` None: it lasted to the end), from its events."""
    spans: list[list[float | None]] = []
    for e in events:
        if e.kind == "overload":
            spans.append([round(e.t, 6), None])
        elif e.kind == "resumed" and e.channel == "overload" and spans and spans[-1][1] is None:
            spans[-1][1] = round(e.t, 6)
    return spans


def run_fields(scenario: Scenario) -> dict[str, Any]:
    """What every summary says about the run it describes."""
    return {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "detector": scenario.diagnoser.detector,
        "coupling": scenario.coupling,
    }


#: Up to this many robots, the printed summary has a line (or a column) per robot; beyond, it summarises
#: them and names the robots that stand out (``summary.json`` keeps every figure).
ROWS_SHOWN = 20


def format_summary(summary: dict[str, Any], scenario: Scenario) -> str:
    """The human-readable run summary (what ``fdi sim`` and ``fdi up`` print).

    A fleet of more than :data:`ROWS_SHOWN` robots gets one line for the signature
    table, the edges and the robots' timing each, with the worst ones named.
    """
    ids = summary["robots"]
    big = len(ids) > ROWS_SHOWN
    names = ", ".join(ids) if not big else f"{', '.join(ids[:3])}, ..., {ids[-1]}"
    lines = [
        f"scenario {summary.get('scenario', scenario.name)}: {len(ids)} robots ({names}), "
        f"{scenario.duration:g} s at {1 / scenario.te:g} Hz, seed {summary.get('seed', scenario.seed)}, "
        f"coupling {scenario.coupling}, detector {summary.get('detector', scenario.diagnoser.detector)}",
    ]
    if summary["faults"]:
        for f in summary["faults"]:
            where = f"{f['from']}->{f['to']}" if "from" in f else f["robot"]
            what = f"{f['kind']} {f.get('magnitude', '')} on {where}" + (f".{f['target']}" if "target" in f else "")
            span = f"from t = {f['start']:g} s" + (f" to {f['end']:g} s" if "end" in f else "")
            lines.append(f"injected: {what} {span}")
    else:
        lines.append("injected: no faults")
    table = summary["signature_table"]
    if big:
        sizes = summary.get("signature_sizes") or {r: sum(1 for v in row if v) for r, row in table.items()}
        where = "in summary.json" if table else "too big for summary.json; fdi isolability derives it"
        fired = f"; a fault fires {min(sizes.values())} to {max(sizes.values())} of them" if sizes else ""
        lines.append(f"signature table: {len(ids)} faults x {len(ids)} reference residuals ({where}){fired}")
    else:
        lines.append("signature table (reference residuals a fault fires):")
        width = max(len(r) for r in ids) + 2
        lines.append("  " + "fault on".ljust(10) + "".join(r.rjust(width) for r in ids))
        for r, row in table.items():
            lines.append("  " + r.ljust(10) + "".join(str(v).rjust(width) for v in row))
    events = summary["events"]
    timing_kinds = ("late", "silent", "resumed", "lost", "overload")
    hidden = [e for e in events if e["kind"] in timing_kinds][ROWS_SHOWN:] if big else []
    if not events:
        lines.append("events: none")
    else:
        lines.append("events:")
        hidden_ids = {id(e) for e in hidden}
        for e in (e for e in events if id(e) not in hidden_ids):
            who = e.get("robot") or ("{" + ", ".join(e.get("candidates", [])) + "}" if e.get("candidates") else "")
            if e["kind"] == "link":
                who = edge_name(e.get("candidates", []), e.get("robot"))
            extra = f"  channel {e['channel']}" if "channel" in e else ""
            if "size" in e:
                extra += f"  size {e['size'][0]:.3g} [{e['size'][1]:.3g}, {e['size'][2]:.3g}]"
            if "onset" in e:
                extra += f"  onset {e['onset']:.2f} s"
            if "signature" in e and not big:
                n = len(ids)
                sig = e["signature"]
                extra += f"  reference {sig[:n]} innovation {sig[n:]}"
            lines.append(f"  t = {e['t']:7.3f} s  {e['kind']:<9} {who}{extra}")
        if hidden:
            kinds = ", ".join(sorted({e["kind"] for e in hidden}))
            lines.append(f"  ... and {len(hidden)} more timing events ({kinds}) in summary.json")
    delays = summary["detection_delay_s"]
    shown = {r: d for r, d in delays.items() if d is not None} if big else delays
    text = ", ".join(f"{r} {d:.2f} s" if d is not None else f"{r} -" for r, d in shown.items())
    if big:
        text = (text + "; " if text else "") + f"the other {len(delays) - len(shown)}: -"
    lines.append(f"detection delay: {text}")
    lines.append(f"false alarms: {len(summary['false_alarms'])}")
    truth = sorted({f["robot"] for f in summary["faults"] if "from" not in f and f["kind"] != "clock_skew"})
    lines.append(
        f"result: isolated {', '.join(summary['isolated']) or 'nothing'}"
        + (f" (injected on {', '.join(truth)})" if truth else "")
    )
    for ident in summary.get("identified", []):
        lines.append(f"identified: {identified_text(ident)}")
    for action in summary.get("recovered", []):
        follows = f", follows {', '.join(action['follows']) or 'the path'}" if "follows" in action else ""
        lines.append(f"recovered: {action['robot']} {action['action']}{follows} at t = {action['t']:.2f} s")
    cut = sorted({f"{f['from']}->{f['to']}" for f in summary["faults"] if "from" in f})
    if summary.get("links") or cut:
        lines.append(
            f"links: {', '.join(summary.get('links', [])) or 'none'} at fault"
            + (f" (injected on {', '.join(cut)})" if cut else "")
        )
    skewed = sorted({f["robot"] for f in summary["faults"] if f["kind"] == "clock_skew"})
    if summary.get("clocks") or skewed:
        offsets = summary.get("clock_offsets_s", {})
        named = [f"{r} ({offsets[r]:+.3f} s)" if r in offsets else r for r in summary.get("clocks", [])]
        lines.append(
            f"clocks: {', '.join(named) or 'none'} off the fleet's"
            + (f" (injected on {', '.join(skewed)})" if skewed else "")
        )
    latency, timing = summary.get("latency_ms", {}), summary.get("timing", {})
    lines += _edges_in_short(latency) if big else [_edge_line(e, st) for e, st in latency.items()]
    if big:
        lines += _timing_in_short(timing)
    else:
        lines += [_timing_line(r, t) for r, t in timing.items() if t.get("ticks")]
    for gap in summary.get("gaps", []):
        end = f"{gap['to']:g} s" if gap.get("to") is not None else "the end"
        lines.append(
            f"gap: {gap['service']} exited with code {gap['exit_code']} at t = {gap['from']:g} s, "
            f"restarted, back at {end}: what it would have sent or received meanwhile is missing"
        )
    for start, end in summary.get("overloads", []):
        shed = {r: n for r, n in summary.get("shed", {}).items() if n}
        skipped = f"; the diagnoser skipped {sum(shed.values())} steps of {len(shed)} robots to keep up" if shed else ""
        lines.append(f"overload: t = {start:g} s to {f'{end:g} s' if end is not None else 'the end'}, the fleet not "
                     f"keeping real time: reference residuals not judged, nobody blamed for it{skipped}")  # fmt: skip
    if summary.get("complete") is False:
        lines.append("WARNING: the run did not complete: " + str(summary.get("incomplete_reason", "")))
    if "plots" in summary:
        lines.append("plots: " + ", ".join(summary["plots"]))
    return "\n".join(lines)


def _edge_line(edge: str, st: dict[str, Any]) -> str:
    if not st.get("n"):
        return f"WARNING: edge {edge} received nothing (its follower ran on what it held, or on nothing)"
    return (
        f"edge latency {edge}: p50 {st['p50']:.2f} ms, p99 {st['p99']:.2f} ms "
        f"(transport p50 {st['transport_p50_ms']:.2f} ms + emulated {st['emulated_mean_ms']:.1f} ms), n {st['n']}"
    )


def _edges_in_short(latency: dict[str, dict[str, Any]]) -> list[str]:
    """Every edge's latency in one line, the worst p99 named; the edges that carried nothing listed."""
    carried = {e: st for e, st in latency.items() if st.get("n")}
    lines = []
    if carried:
        p50s = sorted(st["p50"] for st in carried.values())
        worst = max(carried, key=lambda e: carried[e]["p99"])
        lines.append(
            f"edge latency, {len(carried)} edges: p50 {p50s[0]:.2f} to {p50s[-1]:.2f} ms (median "
            f"{p50s[len(p50s) // 2]:.2f}), worst p99 {carried[worst]['p99']:.2f} ms ({worst}), "
            f"n {sum(st['n'] for st in carried.values())}"
        )
    if empty := [e for e in latency if e not in carried]:
        more = f" and {len(empty) - ROWS_SHOWN} more" if len(empty) > ROWS_SHOWN else ""
        lines.append(
            f"WARNING: {len(empty)} of {len(latency)} edges received nothing: {', '.join(empty[:ROWS_SHOWN])}{more}"
        )
    return lines


def _timing_line(robot: str, t: dict[str, Any]) -> str:
    return (
        f"timing {robot}: {t['ticks']} ticks, {t['late_ticks']} late, lag p50 {t['lag_ms_p50']:.1f} ms "
        f"p99 {t['lag_ms_p99']:.1f} ms max {t['lag_ms_max']:.0f} ms, {t['stale_ticks']} with stale inputs"
    )


def _timing_in_short(timing: dict[str, dict[str, Any]]) -> list[str]:
    """The robots' timing in one line, then a line for each of the (at most five) robots with the most late ticks."""
    ticked = {r: t for r, t in timing.items() if t.get("ticks")}
    if not ticked:
        return []
    late = sum(t["late_ticks"] for t in ticked.values())
    ticks = sum(t["ticks"] for t in ticked.values())
    worst = max(ticked, key=lambda r: ticked[r]["lag_ms_p99"])
    stale = sum(1 for t in ticked.values() if t["stale_ticks"])
    lines = [
        f"timing, {len(ticked)} robots: {ticks} ticks, {late} late ({100 * late / ticks:.1f} %), worst lag p99 "
        f"{ticked[worst]['lag_ms_p99']:.1f} ms ({worst}), {stale} robots with stale inputs"
    ]
    latest = sorted((r for r in ticked if ticked[r]["late_ticks"]), key=lambda r: -ticked[r]["late_ticks"])
    return lines + [_timing_line(r, ticked[r]) for r in latest[:5]]
