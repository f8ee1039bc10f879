"""The diagnoser process: every robot's residuals over Zenoh into the diagnoser core.

It subscribes to ``fdi/<fleet>/*/steps`` (the robots' batches of steps, whose
residuals it judges), applies the robot -> diagnoser link impairments, feeds
:class:`~fdi.diagnoser.decision.Diagnoser` (the same core as ``fdi sim``),
publishes each event on ``fdi/<fleet>/diagnosis`` and logs it as it happens.
When every robot has finished it publishes the run summary (the ``fdi sim
--json`` schema plus latency, timing and message counts) and writes it to a file.

Silence is decided here, on the wall clock: a robot is declared silent once its
residuals have lagged the fleet's by ``silence`` wall-clock seconds (``silence x
speed`` of simulation time) *continuously for* a grace
(``fdi.diagnoser.silence``).

**Diagnoser shards** (``[deploy] diagnoser_shards``): each judges its part, from its robots' own keys; the
first publishes the fleet's diagnosis, merged (``fdi.diagnoser.shard_link``). With ``[deploy] diagnosers``
too, each shard has its standbys, and the roles are decided within a shard.

**Decisions within milliseconds.** Residuals are judged in step order, so a step is
judged once every robot's step has come, and quiet steps come in batches. When a
robot sends a step early because it is urgent (``fdi.protocol.messages.urgent_step``),
the diagnoser asks every robot for its steps up to that one (``Flush``), and its
loop wakes on each batch until it has judged them: the verdict leaves a few
milliseconds after the step, not a batch (``[deploy] batch`` steps) later.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import zenoh

from fdi.base.fault import Fault
from fdi.base.loader import parse_fault
from fdi.base.scenario import Scenario
from fdi.base.service import install_stop_handlers, settle_memory
from fdi.diagnoser.clocks import ClockChange, ClockWatch
from fdi.diagnoser.intake import Intake
from fdi.diagnoser.recovery import Recovery, command_of
from fdi.diagnoser.shard_link import ShardLink, notifier
from fdi.diagnoser.shards import ShardDiagnoser, core_of
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.silence import SilenceGrace
from fdi.diagnoser.standby import Roles
from fdi.diagnoser.summary import run_fields, summarize
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import ProtocolError, ScenarioError
from fdi.protocol import history, keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.diagnosers import shard_of
from fdi.protocol.meaning import AHEAD_STEPS, FRESH_S, RunBounds, ahead_of_clock, foreign_robots
from fdi.protocol.messages import Event, Flush, HostSteps, Report, Start, Steps, Summary, urgent_step
from fdi.protocol.receive import receive
from fdi.protocol.transport import client_config, open_session

log = logging.getLogger("fdi.diagnoser")

#: Wall-clock seconds past the run's end that a realtime diagnoser waits for the fleet's last residuals and
#: reports, then summarises what it has (``complete: false``): a summary comes at any size.
END_GRACE_S = 20.0
#: Seconds between two batches of the main loop: residuals are judged this much after they arrive,
#: at most, and no thread is woken per message (1,000 wake-ups a second at 10 robots, measured 157 us
#: of CPU per residual with them).
BATCH_S = 0.02


class DiagnoserShell:
    """Subscriptions, link emulation and publication around the diagnoser core."""

    def __init__(
        self,
        scenario: Scenario,
        thresholds: Thresholds,
        session: zenoh.Session,
        fleet: str,
        clock: str,
        speed: float,
        name: str = "diagnoser",
    ) -> None:
        self.scenario, self.name = scenario, name
        #: Who publishes, when ``[deploy] diagnosers`` runs more than one (``fdi.diagnoser.standby``): the fleet's
        #: diagnosis here; a shard's own key in its link's ``gate``, fed the same tokens.
        self.roles = Roles(name, connected=lambda: bool(session.info.routers_zid()))
        self.fleet = fleet
        self.clock = clock
        self.speed = speed
        settings = scenario.diagnoser
        if clock == "lockstep":
            # Robots run as fast as their inputs allow, so simulation times drift apart:
            # lag says nothing about silence there.
            settings = replace(settings, silence=math.inf)
        self.table = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
        scale = speed if clock == "realtime" else 1.0
        self.core = core_of(scenario, thresholds, settings, name, clock=time.time, own_silence=False,
                            timing_scale=scale, recovery=Recovery() if scenario.recovery else None)  # fmt: skip
        #: The robots this diagnoser judges (the fleet, or its shard's), and its hosts (a batch carries their robots).
        self.ids, self._mine = self.core.robots, frozenset(self.core.robots)
        self.silence = SilenceGrace()
        #: The robots' clocks, from their stamps; the changes of their naming the main loop has yet to judge.
        crowd = max(settings.overload_min, math.ceil(settings.overload_share * len(scenario.ids)))
        self.hosts = {h: rs for h, rs in scenario.hosts().items() if rs[0] in self._mine}
        self.clocks = ClockWatch(self.ids, AHEAD_STEPS * scenario.te / speed, tuple(self.hosts), crowd)
        #: Whether the core has the fleet in overload (set by the main loop, read by the callbacks; ``cond``).
        self._overloaded = False
        self._clock_changes: list[ClockChange] = []
        self.session = session
        self.rejects = RejectCounter(logger=log)
        self.bounds = RunBounds(scenario.te, scenario.steps, FRESH_S)  # what a robot's batch can be
        self.t0: float | None = None  # the Start's, once it came
        self.cond = threading.Condition()
        self.stop = threading.Event()
        #: Each robot's batches: checked for order, counted, held for release (``fdi.diagnoser.intake``; ``cond``).
        self.intake = Intake(scenario, clock, speed)
        self.reports: dict[str, dict[str, Any]] = {}
        self.incomplete: str | None = None
        self.injected: list[Fault] = []
        self._events_pub = session.declare_publisher(keys.diagnosis(fleet),
                                                     congestion_control=zenoh.CongestionControl.BLOCK)  # fmt: skip
        self._seq = 0
        #: The newest urgent step a robot sent, the newest step a Flush asked for, and the step of the newest
        #: residual judged (guarded by ``cond``): until a step after the urgent one is judged, every batch
        #: wakes the loop.
        self._urgent = self._flushed = self._judged = -1
        self._flush_pub = session.declare_publisher(keys.flush(fleet), congestion_control=zenoh.CongestionControl.DROP)
        self.link: ShardLink | None = None
        steps = [keys.steps_all(fleet)]
        self.standby = scenario.deploy.diagnosers > 1
        if isinstance(self.core, ShardDiagnoser):  # its part's batches only, and the other shards' verdicts
            steps = [keys.steps(fleet, who) for who in (self.hosts or self.ids)]
            gate = Roles(name, connected=lambda: bool(session.info.routers_zid())) if self.standby else None
            self.link = ShardLink(session, fleet, shard_of(name), scenario.shards(), self.core, scenario.ids,
                                  self.rejects, self.bounds, scenario.te, notifier(self.cond), gate)  # fmt: skip
        self._subs = [
            *(session.declare_subscriber(key, self._on_steps) for key in steps),
            session.declare_subscriber(keys.report_all(fleet), self._on_report),
            session.declare_subscriber(keys.start(fleet), self._on_start),
        ]
        #: The summary another diagnoser published (a standby's end waits for it).
        self.summary_heard = threading.Event()
        if self.standby:  # hot: everything declared before the token that says it is there
            self._subs += [
                session.declare_subscriber(keys.diagnosis(fleet), self._on_peer),
                session.declare_subscriber(keys.summary(fleet), self._on_peer),
                session.liveliness().declare_subscriber(keys.alive_all(fleet), self._on_alive, history=True),
            ]
            self._transports = session.info.declare_transport_events_listener(lambda _: self._transport())
        self._token = session.liveliness().declare_token(keys.liveliness(fleet, name))

    def _gates(self) -> tuple[Roles, ...]:
        return (self.roles,) if self.link is None or self.link.gate is None else (self.roles, self.link.gate)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        for roles in self._gates():
            roles.token(str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT)

    def _transport(self) -> None:
        for roles in self._gates():
            roles.transport()

    def _on_peer(self, sample: zenoh.Sample) -> None:
        """An event or the summary another diagnoser published (this one's own come back too: harmless)."""
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self.bounds, self.scenario.ids)
        if env is not None and isinstance(env.msg, Event):
            self.roles.heard(env.msg)
        elif env is not None and isinstance(env.msg, Summary):
            self.summary_heard.set()

    def _on_steps(self, sample: zenoh.Sample) -> None:
        arrived = time.time()
        key = str(sample.key_expr)
        env = receive(key, sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is None:
            return
        if isinstance(env.msg, HostSteps) and (why := foreign_robots(env.msg, self.hosts)) is not None:
            self.rejects.reject(key, ProtocolError(why))
            return
        msg = env.msg
        if isinstance(msg, HostSteps):
            urgent, newest, lag = msg.urgent_k(), int(msg.ints[:, 1].max()), 0.0
        else:
            assert isinstance(msg, Steps)
            urgent = max((s.k for s in msg.steps if urgent_step(s)), default=-1)
            newest, lag = msg.steps[-1].k, msg.steps[-1].lag_ms / 1e3  # its own lag, on its own clock
        t0 = self.t0 if self.clock == "realtime" else None
        if t0 is not None:  # its stamp tells its clock (fdi.diagnoser.clocks); a clock named ahead shifts the check
            sender = msg.host if isinstance(msg, HostSteps) else msg.robot
            shifted = arrived + max(0.0, self.clocks.offset(sender))  # as named before this batch (behind: none)
            why = ahead_of_clock(newest, env.send_time, t0, self.speed, self.scenario.te)  # ahead of its own stamp
            if why is None:
                with self.cond:
                    settling = arrived - t0 < self.scenario.diagnoser.warmup / self.speed  # the fleet's start
                    change = self.clocks.observe(sender, env.send_time, arrived, lag, self._overloaded, settling)
                    if change is not None:
                        self._clock_changes.append(change)
                why = ahead_of_clock(newest, shifted, t0, self.speed, self.scenario.te)
            if why is not None:
                self.rejects.reject(key, ProtocolError(why))
                return
        with self.cond:
            rows = self.core.rows_of(msg) if isinstance(msg, HostSteps) else None
            if rows is not None and self.intake.take_rows(rows, arrived, env.send_time):
                pass  # the whole batch queued as rows: judged from its columns while the fleet is quiet
            else:
                if isinstance(msg, HostSteps):
                    incoming = msg.residuals()
                else:
                    incoming = [(msg.robot, [s.residual() for s in msg.steps])]

                def refuse(why: str) -> None:
                    self.rejects.reject(key, ProtocolError(why))

                taken = [self.intake.take(robot, res, arrived, env.send_time, refuse) for robot, res in incoming]
                if not any(taken):
                    urgent = -1  # all of it refused: nothing to flush for
            # No wake-up per message: the main loop drains in batches (BATCH_S), but while an urgent step
            # waits to be judged, every batch that may complete it wakes the loop.
            self._urgent = max(self._urgent, urgent)
            ask = urgent > self._flushed
            if ask:
                self._flushed = urgent
            if self._urgent >= self._judged:  # until a later step is judged, so all of the urgent one is
                self.cond.notify_all()
        if ask and not self.stop.is_set():  # every robot: send your steps up to this one now (best effort)
            try:
                self._flush_pub.put(encode(Flush(urgent), urgent, time.time()))
            except zenoh.ZError:  # the session is closing: a batch comes anyway, or the run is over
                log.debug("flush for step %d not sent: the session is closing", urgent)

    def _on_start(self, sample: zenoh.Sample) -> None:
        """The fleet's step 0 on the wall clock (the first plausible one), to refuse steps from the future."""
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self.bounds)
        if env is not None and isinstance(msg := env.msg, Start) and self.t0 is None:
            self.t0 = msg.t0

    def _on_report(self, sample: zenoh.Sample) -> None:
        env = receive(str(sample.key_expr), sample.payload.to_bytes(), self.rejects, self.bounds, self.scenario.ids)
        if env is None or not isinstance(msg := env.msg, Report):
            return
        with self.cond:
            injected = msg.data.get("injected")
            if isinstance(injected, dict):
                try:
                    fault = parse_fault(injected, self.scenario.ids, source=f"fault injected into {msg.service}")
                except ScenarioError as e:
                    log.error("ignoring malformed injected fault: %s", e)
                    return
                if fault not in self.injected:  # a restarted robot gets its faults again
                    log.warning("ground truth: %s injected at run time", fault)
                    self.injected.append(fault)
            else:
                self.reports[msg.service] = dict(msg.data)
            self.cond.notify_all()

    def resume(self, t0: float) -> int:
        """A restart: join the run started at ``t0`` and take over the events published so far.

        The recorder answers with every diagnosis event it recorded; each is checked
        on the diagnosis key as any message is. Returns how many were taken over.
        """
        self.t0 = t0
        bounds = RunBounds(self.scenario.te, self.scenario.steps)  # recorded earlier: no freshness
        key = keys.diagnosis(self.fleet)
        events = []
        for payload in history.ask(self.session, self.fleet, keys.HISTORY_DIAGNOSIS):
            env = receive(key, payload, self.rejects, bounds, self.scenario.ids)
            if env is not None and isinstance(env.msg, Event):
                events.append(env.msg)
        with self.cond:
            self.core.remember(events)
            self._seq = len(events)
        return len(events)

    def _publish(self, events: list[Event], final: bool = False) -> None:
        """Log every event judged; publish those this diagnoser is to (all of them, but for a standby)."""
        for e in events:
            if e.kind == "alarm":
                log.info("t = %7.3f s  alarm     %s %s", e.t, e.robot, e.channel)
            else:
                log.warning("%s", e.text())
        if self.link is not None:  # to the other shards; the fleet's events come back merged (the first shard)
            events = self.link.told(events, final)
        self._put(events)

    def _put(self, events: list[Event]) -> None:
        """Publish the fleet's ``events`` (a standby: those it is to), and the recovery's commands of them."""
        if self.standby:
            was = self.roles.publishing
            events = self.roles.to_publish(events, self.core.fleet_time())
            if not was and self.roles.publishing and len(self.roles.served) > 1:  # it stood by before
                log.warning("%s takes over: %d events judged here and not heard published come first",
                            self.name, len(events))  # fmt: skip
                self._seq = max(self._seq, self.roles.heard_count())
        for e in events:
            self._events_pub.put(encode(e, self._seq, time.time()))
            self._seq += 1
            if (cmd := command_of(e)) is not None:  # the recovery acts: the robot is told on its command key
                self.session.put(keys.command(self.fleet, cmd.robot), encode(cmd, 0, time.time()))

    def _finished(self) -> bool:
        last = self.scenario.steps - 1
        if self.link is not None and self.core.judged() < max(self.intake.last_k[r] for r in self.ids):
            return False  # a shard holds steps until the other shards have judged the ones before
        for r in self.ids:
            rep = self.reports.get(r)
            if rep is None:
                return False
            taken = self.intake
            if not rep.get("crashed") and taken.last_k[r] < last and taken.received[r] < int(rep["residuals"]):
                return False
        return not self.intake.held

    def run(self, timeout: float) -> dict[str, Any]:
        """Diagnose until every robot has reported, the run is :data:`END_GRACE_S` past its end, or a stop; return
        the summary. What waited too long here is shed (``fdi.diagnoser.intake``), and a stop sheds the rest."""
        self.incomplete = None
        deadline = time.monotonic() + timeout
        while not self.stop.is_set():
            with self.cond:
                now = time.time()
                ready, old = self.intake.held.take(now)
                changes, self._clock_changes = self._clock_changes, []
                if not ready and not old:
                    if self._finished() and not changes:
                        break
                    due = self.intake.held.next_at()
                    self.cond.wait(min(max(due - now, 0.0), BATCH_S) if due is not None else BATCH_S)
            for c in changes:  # before the residuals that came after it
                self._judge_clock(c)
            if old:
                self._publish(self.core.skip(old))
            if ready:
                self._publish(self.core.push_many(ready))
            if self.link is not None:
                self._publish(self.link.turn())
            with self.cond:
                self._judged, self._overloaded = self.core.judged(), self.core.overloaded
            self._check_silence()
            if (why := self._past_the_end(deadline, timeout)) is not None:
                self.incomplete = why
                log.error("%s", why)
                break
        with self.cond:
            left = self.intake.held.drain()
        if left:  # stopped, or past the end: what is still held is not judged now (it would take as long again)
            self._publish(self.core.skip(left))
        short = [r for r, rep in self.reports.items() if rep.get("ended") is False and not rep.get("crashed")]
        if self.incomplete is None and short:
            self.incomplete = (
                f"{', '.join(short[:5])}{' and others' if len(short) > 5 else ''} stopped before the end of the run "
                "(interrupted, or its supervisor is gone)"
            )
            log.error("%s", self.incomplete)
        if self.stop.is_set() and self.incomplete is None and not self._finished():
            self.incomplete = (
                f"stopped at t = {self.core.fleet_time():.2f} s of {self.scenario.duration:g} s, before every robot "
                "had finished (interrupted, or its supervisor is gone)"
            )
            log.error("%s", self.incomplete)
        self._publish(self.core.finish(judge=not (self.stop.is_set() or self.incomplete)), final=True)
        core = self.core
        partial = core.fleet.partial_steps if core.fleet is not None else 0
        log.info("judged %d residuals: %d steps of the whole fleet over arrays (%d of them beside an episode), "
                 "%d residuals one at a time, %d steps shed",
                 core.received, core.fleet_steps, partial, core.scalar_residuals,
                 sum(core.shed().values()))  # fmt: skip
        return self.summary()

    def _past_the_end(self, deadline: float, timeout: float) -> str | None:
        """Why the loop stops waiting for the fleet now (its time is up), or None."""
        end = self.t0 + self.scenario.duration / self.speed if self.t0 is not None else None
        timed_out = time.monotonic() > deadline
        if not timed_out and not (self.clock == "realtime" and end is not None and time.time() > end + END_GRACE_S):
            return None
        missing = [r for r in self.scenario.ids if r not in self.reports]  # only once the time is up: O(robots)
        if timed_out:
            return f"timed out after {timeout:.0f} s; no final report from {', '.join(missing[:5]) or '-'}"
        behind = f"{len(missing)} robots' reports ({', '.join(missing[:5])})" if missing else "residuals"
        return (
            f"the fleet ran more than {END_GRACE_S:g} s past the run's end on the wall clock; judged to "
            f"t = {self.core.fleet_time():.2f} s of {self.scenario.duration:g} s, {behind} still on the way "
            "(the machine is overloaded: fewer robots, --robots-per-process, or --speed)"
        )

    def _judge_clock(self, change: ClockChange) -> None:
        """A robot's clock named off the fleet's, or back on it: the core reads its times so (sim seconds)."""
        if change.offset:
            log.warning("%s: its clock is %+.3f s off the fleet's", change.robot, change.offset)
        scale = self.speed if self.clock == "realtime" else 1.0
        self._publish(self.core.clock(change.robot, change.offset * scale))

    def _check_silence(self) -> None:
        """Declare silent the robots that have lagged the fleet for longer than a grace (``fdi.diagnoser.silence``)."""
        lagging = [r for r in self.core.lagging(self.core.fleet_time()) if not self.clocks.suspect(r)]
        for r in self.silence.due(lagging):
            self._publish(self.core.declare_silent(r))

    def summary(self) -> dict[str, Any]:
        faults = self.scenario.faults + tuple(self.injected)
        s = summarize(self.table, faults, self.core.events, self.core.alarm_onsets)
        latency: dict[str, Any] = {}
        for rep in self.reports.values():
            for edge, st in rep.get("edges", {}).items():
                latency[edge] = st
        for r, st in ((r, st) for r, st in self.intake.latency.items() if r in self._mine):
            latency[f"{r}->diagnoser"] = st.summary() | {
                "received": self.intake.received[r],
                "lost": self.intake.lost[r],
            }
        s.update(run_fields(self.scenario))
        s.update(
            clock=self.clock,
            speed=self.speed,
            latency_ms=latency,
            messages={r: self.reports[r].get("sent", {}) for r in self.ids if r in self.reports},
            diagnoser_received={r: self.intake.received[r] for r in self.ids},
            rejected=self.rejects.counts(),
            # Every process's rejections: the diagnoser's own, and those each robot reported.
            rejected_by={"diagnoser": self.rejects.counts()}
            | {r: dict(rep.get("rejected", {})) for r, rep in self.reports.items() if r in self._mine},
            timing={r: self.reports[r].get("timing", {}) for r in self.ids if r in self.reports},
            dropped=self.core.dropped(),
            shed=self.core.shed(),
            clock_offsets_s=self.clocks.offsets_named(),
            crashed=[r for r, rep in self.reports.items() if rep.get("crashed")],
            complete=self.incomplete is None,
        )
        if self.standby:  # who published: the fleet's diagnosis, or a later shard's key
            s["diagnosers"] = self._gates()[-1].timeline(self.core.fleet_time())
        s |= self.link.fields() if self.link is not None else {}  # a shard's own (merged_summary: the fleet's)
        if self.incomplete:
            s["incomplete_reason"] = self.incomplete
        return s

    def merge_shards(self, own: dict[str, Any]) -> dict[str, Any] | None:
        """A shard's end: its summary to the others; the first shard's the fleet's, merged of every shard's (once they
        came, or their time was up), its last events published. None for a later shard."""
        assert self.link is not None
        rest, merged = self.link.finish(own, self.stop, self.table, self.scenario.faults + tuple(self.injected))
        self._put(rest)
        return merged

    def close(self) -> None:
        if self.link is not None:
            self.link.close()
        self._token.undeclare()
        for sub in self._subs:
            sub.undeclare()


def main(
    scenario: Scenario,
    thresholds: Thresholds,
    endpoint: str,
    fleet: str,
    clock: str,
    speed: float,
    output: Path | None,
    t0: float | None = None,
    name: str = "diagnoser",
) -> int:
    """Entry point of ``fdi diagnoser``; ``t0``: a restart into the run that started then; ``name``: which of
    ``[deploy] diagnosers`` this one is."""

    with open_session(client_config(endpoint)) as session:
        shell = DiagnoserShell(scenario, thresholds, session, fleet, clock, speed, name)
        install_stop_handlers(shell.stop)
        settle_memory()  # measured: 31.4 -> 27.6 % of a core on a 100-robot star (docs/scale.md)
        if t0 is not None:
            n = shell.resume(t0)
            log.warning("diagnoser restarted: %d events of the run so far taken over from the recorder", n)
        log.info("diagnoser ready: %d robots, detector %s", len(scenario.ids), scenario.diagnoser.detector)
        try:
            summary = shell.run(scenario.wall_limit(clock, speed))
            merged = shell.merge_shards(summary) if shell.link is not None else summary
            if merged is None or (shell.standby and not shell.roles.last_word(shell.summary_heard)):
                by = "the first shard" if merged is None else f"the active diagnoser, {shell.roles.active_name()}"
                log.info("summary: published by %s", by)
                shell.stop.wait(60.0)
                return 0
            summary = merged
            shell._publish([])  # a standby that took over at the end: what it held and nobody published
            if output is not None:
                output.write_text(json.dumps(summary, indent=2) + "\n")
            pub = session.declare_publisher(keys.summary(fleet), congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(encode(Summary(fleet, summary), 0, time.time()))
            log.info("summary: isolated %s, %d false alarms", summary["isolated"], len(summary["false_alarms"]))
            for e in summary["events"]:
                log.info("event %s", json.dumps(e))
            shell.stop.wait(60.0)
        finally:
            shell.close()
    return 0
