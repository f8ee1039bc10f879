"""``fdi chaos``: a timed plan of process kills, pauses, link, clock and physical faults against a live run.

A plan is a TOML file::

    [scenario]                      # changes to the scenario, as Scenario.replace takes them
    duration = 60.0
    "deploy.diagnosers" = 2
    "deploy.routers" = 2

    [[chaos]]
    at = 10.0
    kill = "router"                 # SIGKILL a service's process group (any: a robot, the recorder...)

    [[chaos]]
    at = 20.0
    pause = "s2"                    # SIGSTOP, then SIGCONT ``duration`` s later
    duration = 1.0

    [[chaos]]
    at = 30.0
    fault = { kind = "link_down", from = "m", to = "s1", duration = 5.0 }   # a [[faults]] table

The scenario's own ``[[faults]]`` are left out: the plan says every fault. The run
is an ``fdi up -d``; each kill and pause is done once the fleet's progress passes its
``at`` (scenario seconds); a fault is sent ahead, starting at ``at`` exactly. When
the run has ended, every row is judged against what it should give
(:func:`expected`) from the summary and the recording: when it was detected and
isolated and as what, and what was lost (recorded seconds, diagnosis gaps). A
diagnoser's failover is "isolated" when its standby took over, timed by the steps it
had judged then: they trail the fleet's progress by up to a batch, so that may read a
few hundredths of a second before the kill.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fdi.base.fault import Fault
from fdi.base.loader import edited, parse_fault
from fdi.base.scenario import Scenario
from fdi.base.tables import Table
from fdi.deploy.plan import router_names, service_names
from fdi.errors import ScenarioError
from fdi.protocol.diagnosers import diagnoser_names, diagnoser_rank
from fdi.protocol.messages import edge_name
from fdi.protocol.security import VIEWERS

__all__ = ["Row", "expected", "format_report", "load_plan", "report", "run_plan", "timeline"]

log = logging.getLogger("fdi.chaos")

#: Seconds after a row's ``at`` in which its diagnosis is looked for.
WINDOW_S = 10.0
#: Scenario seconds a fault is sent before its ``at`` (it starts at ``at`` exactly, wherever the robot is).
AHEAD_S = 1.0


@dataclass(frozen=True, slots=True)
class Row:
    """One planned fault: a kill or a pause of a service, or a fault of a robot or a link."""

    at: float
    action: str  # "kill", "pause" or "fault"
    target: str = ""  # the service killed or paused
    duration: float = 0.0  # a pause's
    fault: Fault | None = None

    def text(self) -> str:
        if self.fault is not None:
            f = self.fault
            return (
                f"{f.kind} {f.edge}"
                + (f".{f.target}" if f.target else "")
                + (f" {f.magnitude:g}" if f.magnitude else "")
            )
        return f"{self.action} {self.target}" + (f" for {self.duration:g} s" if self.action == "pause" else "")


@dataclass(slots=True)
class Plan:
    scenario: Scenario
    rows: list[Row] = field(default_factory=list)


def load_plan(path: Path, scenario: Scenario) -> Plan:
    """Read a plan; every error names the file, the row and the key."""
    import tomllib

    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ScenarioError(f"{path}: {e}") from None
    top = Table(doc, "", str(path))
    changes = top.raw("scenario") or {}
    if not isinstance(changes, dict):
        raise top.fail("scenario", "a table of scenario keys and values", changes)
    try:
        sc = edited(scenario, changes).without_faults()
    except ScenarioError as e:
        raise ScenarioError(f"{path}: [scenario]: {e}") from None
    services = set(service_names(sc)) - set(VIEWERS)  # a chaos run starts no viewer
    rows = []
    for t in top.tables("chaos"):
        at = t.number("at", strict=True, maximum=sc.duration)
        given = [a for a in ("kill", "pause", "fault") if t.has(a)]
        if len(given) != 1:
            raise t.fail("at", "one of kill, pause or fault beside it", given or "none")
        action = given[0]
        if action == "fault":
            raw = t.raw("fault")
            if not isinstance(raw, dict):
                raise t.fail("fault", "a fault table ({ kind = ..., ... }, as [[faults]])", raw)
            ft = Table({"start": at, **raw}, f"{t.where}.fault", str(path))
            rows.append(Row(at, action, fault=parse_fault(ft, sc.ids, str(path), sc.edges)))
        else:
            target = t.string(action, choices=sorted(services))
            duration = t.number("duration", strict=True) if action == "pause" else 0.0
            rows.append(Row(at, action, target, duration))
        t.finish()
    top.finish()
    if not rows:
        raise ScenarioError(f"{path}: no [[chaos]] rows")
    return Plan(sc, sorted(rows, key=lambda r: r.at))


def expected(row: Row, scenario: Scenario) -> str:
    """What the diagnosis should say of ``row``."""
    if row.fault is not None:
        if row.fault.is_clock:
            return f"clock {row.fault.robot}"
        return f"link {row.fault.edge}" if row.fault.is_link else f"isolated {row.fault.robot}"
    if row.target in scenario.ids:
        return f"lost {row.target}" if row.action == "kill" else f"silent {row.target}"
    doubled = (*router_names(scenario.deploy.routers), *diagnoser_names(scenario.deploy.diagnosers))
    if row.action == "kill" and row.target in doubled:
        return f"failover from {row.target}"
    return "nothing"  # the recorder: a hole in the recording, no diagnosis


# --------------------------------------------------------------------------- running it


def run_plan(plan: Plan, plan_path: Path, runs_dir: Path, speed: float, thresholds: Path | None) -> Path:
    """Run the plan against a detached ``fdi up``; return the run folder once it has ended."""
    from fdi.deploy.control import run_session
    from fdi.deploy.detach import up_detached
    from fdi.deploy.plan import UpOptions
    from fdi.deploy.processes import wait_pid_exit
    from fdi.deploy.state import read_state

    runs_dir.mkdir(parents=True, exist_ok=True)
    scenario_file = runs_dir / f"chaos-{plan_path.stem}.toml"
    scenario_file.write_text(plan.scenario.to_toml())
    options = UpOptions(scenario_path=scenario_file, speed=speed, thresholds=thresholds, runs_dir=runs_dir,
                        progress=False, plots=False)  # fmt: skip
    run_dir, sup = up_detached(plan.scenario, options)
    log.info("chaos: %d rows against %s", len(plan.rows), run_dir)
    st = read_state(run_dir)
    clock = _FleetClock(plan.scenario)
    try:
        with run_session(st) as session:
            sub = clock.follow(session, st["fleet"])
            try:
                for row in plan.rows:
                    lead = AHEAD_S if row.fault is not None else 0.0
                    if not clock.reached(row.at - lead, timeout=row.at / speed + 60.0):
                        raise ScenarioError(f"the run never reached t = {row.at:g} s (has it ended?)")
                    _act(row, run_dir, st)
                    log.info("t = %.2f s: %s", clock.t, row.text())
            finally:
                sub.undeclare()
        wait_pid_exit(sup, plan.scenario.duration / speed + 120.0)
    finally:
        if not wait_pid_exit(sup, 0.0):
            os.kill(sup, signal.SIGINT)
            wait_pid_exit(sup, 60.0)
    return run_dir


class _FleetClock:
    """The newest scenario time any robot's progress said (checked by form and meaning: a robot's step of this run)."""

    def __init__(self, scenario: Scenario) -> None:
        from fdi.protocol.codec import RejectCounter
        from fdi.protocol.meaning import RunBounds

        self.t = 0.0
        self._cond = threading.Condition()
        self.rejects = RejectCounter(logger=log)
        self._bounds = RunBounds(scenario.te, scenario.steps)

    def follow(self, session: Any, fleet: str) -> Any:
        from fdi.protocol import keys
        from fdi.protocol.messages import Progress
        from fdi.protocol.receive import receive

        def on_progress(sample: Any) -> None:
            env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self._bounds)
            msg = env.msg if env is not None else None
            if isinstance(msg, Progress) and msg.t > self.t:
                with self._cond:
                    self.t = msg.t
                    self._cond.notify_all()

        return session.declare_subscriber(keys.progress(fleet), on_progress)

    def reached(self, t: float, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self.t >= t, timeout)


def _act(row: Row, run_dir: Path, st: dict[str, Any]) -> None:
    from fdi.deploy.control import inject
    from fdi.deploy.state import read_state

    if row.fault is not None:
        f = row.fault
        spec = {k: v for k, v in f.as_dict().items() if k not in ("robot", "to")}
        inject(run_dir, f.robot, spec)
        return
    pid = next(int(s["pid"]) for s in read_state(run_dir)["services"] if s["name"] == row.target)
    if row.action == "kill":
        os.killpg(pid, signal.SIGKILL)
        return
    os.killpg(pid, signal.SIGSTOP)
    threading.Timer(row.duration, lambda: _cont(pid)).start()


def _cont(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError):  # it may have died while stopped
        os.killpg(pid, signal.SIGCONT)


# --------------------------------------------------------------------------- judging it


def report(plan: Plan, run_dir: Path) -> list[dict[str, Any]]:
    """One row per planned fault: ``at``, ``fault``, ``expected``, ``diagnosed``, ``detect_s``, ``isolate_s`` and
    ``lost`` (the recorded seconds missing in its window, and the restarts' gaps that began in it)."""
    from fdi.recorder.reader import read_recording

    summary = json.loads((run_dir / "summary.json").read_text())
    events = summary.get("events", [])
    alarms = summary.get("alarms", [])
    rec = read_recording(run_dir / "recording.mcap")
    te = plan.scenario.te
    recorded = {r: sorted(m.k for m in t.residual) for r, t in rec.trace.robots.items()}
    out = []
    for row in plan.rows:
        want = expected(row, plan.scenario)
        got, detect, isolate = _diagnosed(row, want, events, alarms, summary)
        holes = sum(_missing(ks, row.at, row.at + WINDOW_S, te) for ks in recorded.values())
        gaps = [g for g in summary.get("gaps", []) if row.at <= g["from"] <= row.at + WINDOW_S]
        out.append({
            "at": row.at,
            "fault": row.text(),
            "expected": want,
            "diagnosed": got,
            "detect_s": None if detect is None else round(detect - row.at, 3),
            "isolate_s": None if isolate is None else round(isolate - row.at, 3),
            "lost": {"recorded_s": round(holes * te, 2), "gaps": gaps},
        })  # fmt: skip
    return out


def _diagnosed(
    row: Row, want: str, events: list[dict[str, Any]], alarms: list[dict[str, Any]], summary: dict[str, Any]
) -> tuple[str, float | None, float | None]:
    """What the run said of ``row``: its verdict, and when it was detected and isolated (scenario s)."""
    after = [e for e in events if row.at - 0.5 <= e["t"] <= row.at + WINDOW_S]
    kind, _, who = want.partition(" ")
    if kind == "failover":
        name = who.removeprefix("from ")
        failed = [f for f in summary.get("failovers", []) if f["service"] == name]
        if not failed:
            return "nothing", None, None
        if diagnoser_rank(name) is not None:  # who published from when: the standby's takeover
            served = [d for d in summary.get("diagnosers", []) if d["from"] >= row.at - 0.5]
            if served:
                return f"failover to {served[0]['name']}", failed[0]["t"], served[0]["from"]
        return f"failover from {name}", failed[0]["t"], failed[0]["t"]
    if kind == "nothing":
        return ("nothing" if not after else ", ".join(f"{e['kind']} {e.get('robot', '')}" for e in after)), None, None
    if kind == "link":
        dst = who.partition("->")[2]
        links = [e for e in after if e["kind"] == "link" and e.get("robot") == dst]
        late = [e for e in after if e["kind"] == "late" and e.get("robot") == dst]
        isolated = [e for e in after if e["kind"] == "isolated"]
        if links:
            verdict = f"link {edge_name(links[0].get('candidates', []), dst)}"
            if isolated:
                verdict += " and isolated " + ", ".join(e["robot"] for e in isolated)
            return verdict, (late or links)[0]["t"], links[0]["t"]
        return _verdict(after), late[0]["t"] if late else None, None
    robot = who
    if kind == "clock":
        named = [e for e in after if e["kind"] == "clock" and e.get("robot") == robot]
        if named:
            blamed = "".join(f" and isolated {e['robot']}" for e in after if e["kind"] == "isolated")
            return f"clock {robot}{blamed}", named[0]["t"], named[0]["t"]
        return _verdict(after), None, None
    first = [e for e in after if e.get("robot") == robot and e["kind"] in ("silent", "late", "detected")]
    first += [a for a in alarms if a.get("robot") == robot and row.at <= a["t"] <= row.at + WINDOW_S]
    detect = min((e["t"] for e in first), default=None)
    target = {"isolated": ("isolated",), "lost": ("lost", "isolated"), "silent": ("silent",)}[kind]
    hit = [e for e in after if e["kind"] in target and e.get("robot") == robot]
    if hit:
        return f"{hit[0]['kind']} {robot}", detect, hit[0]["t"]
    return _verdict(after), detect, None


def _verdict(events: list[dict[str, Any]]) -> str:
    """The verdicts among ``events`` in words (what was said instead of what was expected)."""
    said = [e for e in events if e["kind"] in ("isolated", "ambiguous", "link", "clock", "lost", "silent")]
    if not said:
        return "nothing"
    return ", ".join(f"{e['kind']} {e.get('robot') or '{' + ', '.join(e.get('candidates', [])) + '}'}" for e in said)


def _missing(ks: list[int], start: float, end: float, te: float) -> int:
    """Steps in ``[start, end)`` that are not in the sorted recorded steps ``ks``."""
    lo, hi = round(start / te), round(end / te)
    have = sum(1 for k in ks if lo <= k < hi)
    return max(0, min(hi, ks[-1] + 1 if ks else hi) - lo - have)


def format_report(rows: list[dict[str, Any]]) -> str:
    """The rows as a table a person reads."""
    lines = [f"{'at':>7}  {'fault':<26}{'expected':<26}{'diagnosed':<34}{'detect':>8}{'isolate':>9}  lost"]
    for r in rows:
        d = "-" if r["detect_s"] is None else f"{r['detect_s']:.2f} s"
        i = "-" if r["isolate_s"] is None else f"{r['isolate_s']:.2f} s"
        ok = "" if r["diagnosed"].startswith(r["expected"].split(" from ")[0]) else "  MISMATCH"
        lost = f"{r['lost']['recorded_s']:.2f} s recorded" + (
            f", {len(r['lost']['gaps'])} gaps" if r["lost"]["gaps"] else ""
        )
        lines.append(
            f"{r['at']:>6.1f}s  {r['fault']:<26}{r['expected']:<26}{r['diagnosed']:<34}{d:>8}{i:>9}  {lost}{ok}"
        )
    return "\n".join(lines)


def timeline(summary: dict[str, Any]) -> list[str]:
    """The run's recovery timeline: failovers, who published the diagnosis when, restarts' gaps."""
    lines = [f"t = {f['t']:6.2f} s  {f['service']} died (code {f['exit_code']}); the other ran on"
             for f in summary.get("failovers", [])]  # fmt: skip
    lines += [f"t = {d['from']:6.2f} s  {d['name']} publishes the diagnosis (to {d['to']:.2f} s)"
              for d in summary.get("diagnosers", [])]  # fmt: skip
    lines += [f"t = {g['from']:6.2f} s  {g['service']} restarted, back at {g['to']}" for g in summary.get("gaps", [])]
    return sorted(lines)
