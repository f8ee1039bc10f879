"""The recorder process: everything of the fleet (but the poses, which its batches hold) into one MCAP file.

Payloads are stored exactly as they travelled (msgpack), one channel per key
expression, with ``log_time`` = receive time, ``publish_time`` = the sender's
send time and ``sequence`` = the sender's counter, both read from the envelope.
SIGINT and SIGTERM finish the file (footer, summary, index) before the
subscriptions and the session are torn down, so a Zenoh teardown that hangs (the
deploy tool then kills the recorder) loses nothing; after SIGKILL ``fdi recover``
rebuilds a valid file from the finished chunks.

A recorder restarted mid-run (``--resume``) first copies what its killed
predecessor's file holds into the new one, so a run keeps one recording whose
only hole is the time no recorder ran.

It also answers, on ``fdi/<fleet>/history/<name>`` (a Zenoh queryable), the
services that restart: a robot gets its newest recorded batch of steps (it resumes
from its last published state) and a :class:`Report` of what was recorded of it
(its counts go on from there); the diagnoser gets every diagnosis event so far.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import zenoh

from fdi.base.fault import Fault
from fdi.base.service import install_stop_handlers
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.messages import HostSteps, Report, Steps
from fdi.protocol.receive import receive
from fdi.protocol.transport import client_config, open_session
from fdi.recorder.reader import iter_messages
from fdi.recorder.scanner import ScanStats
from fdi.recorder.writer import RecordingWriter, write_run_header

log = logging.getLogger("fdi.recorder")

#: Seconds between two batches written: no thread is woken per message.
BATCH_S = 0.05
#: Diagnosis events kept for a restarted diagnoser (a run with more has bigger problems).
MAX_EVENTS = 100_000


class Recorder:
    """Subscription on the whole fleet; a single thread writes the file."""

    def __init__(self, session: zenoh.Session, fleet: str, writer: RecordingWriter) -> None:
        self.session = session
        self.fleet = fleet
        self.writer = writer
        self.queue: deque[tuple[str, bytes, int]] = deque()
        self.stop = threading.Event()
        #: Cleared at the stop: what arrives after it is not recorded (the file is being finished).
        self._taking = True
        self.rejects = RejectCounter(logger=log)
        self.counts: dict[str, int] = {}
        # What a restarted service asks for (guarded by _lock: queries come on Zenoh's threads).
        self._lock = threading.Lock()
        self._last_steps: dict[str, tuple[int, bytes]] = {}  # robot -> (first step, payload) of its newest batch
        self._residuals: dict[str, int] = {}
        self._batches: dict[str, int] = {}  # robot -> batches that carried its steps (its own or its host's)
        self._events: list[bytes] = []
        self._diagnosis_key = keys.diagnosis(fleet)
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in keys.recorded(fleet)]
        self._report_key = keys.report(fleet, "recorder")
        self._pub = session.declare_publisher(self._report_key)
        self._queryable = session.declare_queryable(keys.history_all(fleet), self._on_query)
        self._token = session.liveliness().declare_token(keys.liveliness(fleet, "recorder"))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == self._report_key or not self._taking:
            return
        self.queue.append((key, sample.payload.to_bytes(), time.time_ns()))

    def _drain(self) -> None:
        while self.queue:
            key, payload, recv_ns = self.queue.popleft()
            env = receive(key, payload, self.rejects)
            if env is None:
                publish_ns, seq = recv_ns, 0  # kept as received: the file holds what was on the wire
            else:
                publish_ns, seq = int(env.send_time * 1e9), env.seq
                self._remember(key, payload, env.msg)
            self.writer.write(key, payload, recv_ns, publish_ns, seq)
            self.counts[key] = self.counts.get(key, 0) + 1

    def _remember(self, key: str, payload: bytes, msg: object) -> None:
        """Keep what a restarted robot or diagnoser will ask for."""
        with self._lock:
            if isinstance(msg, Steps | HostSteps):
                for robot, first, n in _batch_counts(msg):
                    if first > self._last_steps.get(robot, (-1, b""))[0]:
                        self._last_steps[robot] = (first, payload)
                    self._residuals[robot] = self._residuals.get(robot, 0) + n
                    self._batches[robot] = self._batches.get(robot, 0) + 1
            elif key == self._diagnosis_key and len(self._events) < MAX_EVENTS:
                self._events.append(payload)

    def resume(self, killed: Path) -> int:
        """Copy every message a killed recorder's file holds into this one; return how many."""
        stats = ScanStats()
        n = 0
        for m in iter_messages(killed, stats):
            if m.key == self._report_key:
                continue
            env = receive(m.key, m.payload, self.rejects)
            if env is not None:
                self._remember(m.key, m.payload, env.msg)
            self.writer.write(m.key, m.payload, m.log_time, m.publish_time, m.sequence)
            self.counts[m.key] = self.counts.get(m.key, 0) + 1
            n += 1
        return n

    def _on_query(self, query: zenoh.Query) -> None:
        """``history/<robot>``: its newest batch, then what was recorded of it; ``history/diagnosis``: events."""
        key = str(query.key_expr)
        name = key.rsplit("/", 1)[-1]
        with self._lock:
            if name == keys.HISTORY_DIAGNOSIS:
                replies = list(self._events)
            elif name in self._last_steps:
                counted = {"robot": name, "steps": self._batches.get(name, 0),
                           "residuals": self._residuals.get(name, 0)}  # fmt: skip
                replies = [self._last_steps[name][1], encode(Report("recorder", counted), 0, time.time())]
            else:
                replies = []
        for payload in replies:
            query.reply(key, payload)

    def _report(self) -> None:
        with self._lock:
            batches = dict(self._batches)
        data: dict[str, object] = {
            "counts": dict(self.counts),
            "batches": batches,
            "messages": self.writer.messages,
            "rejected": self.rejects.counts(),
        }
        self._pub.put(encode(Report("recorder", data), 0, time.time()))

    def run(self) -> None:
        last_report = time.monotonic()
        while not self.stop.wait(BATCH_S):
            self._drain()
            if time.monotonic() - last_report >= 0.5:
                self._report()
                last_report = time.monotonic()
        self._taking = False
        self._drain()
        self._report()

    def close(self) -> None:
        """Undeclare everything (after the file is finished: Zenoh's teardown can hang)."""
        for sub in self._subs:
            sub.undeclare()
        self._token.undeclare()
        self._queryable.undeclare()


def _batch_counts(msg: Steps | HostSteps) -> list[tuple[str, int, int]]:
    """Each robot a batch carries steps of: ``(robot, first step, steps)``, without building the steps."""
    if isinstance(msg, Steps):
        return [(msg.robot, msg.steps[0].k, len(msg.steps))]
    index, k = msg.ints[:, 0], msg.ints[:, 1]
    counts = np.bincount(index, minlength=len(msg.robots))
    first = np.full(len(msg.robots), np.iinfo(np.int64).max)
    np.minimum.at(first, index, k)
    return [(msg.robots[i], int(first[i]), int(counts[i])) for i in np.flatnonzero(counts).tolist()]


def main(
    endpoint: str,
    fleet: str,
    output: Path,
    scenario_text: str,
    seed: int,
    faults: tuple[Fault, ...],
    resume: bool = False,
) -> int:
    """Entry point of ``fdi recorder``; ``resume``: a restart, which takes over the killed file first."""

    output.parent.mkdir(parents=True, exist_ok=True)
    killed = None
    if resume and output.exists():
        killed = output.with_name(output.name + f".killed-{os.getpid()}")
        output.rename(killed)
    with RecordingWriter(output) as writer:
        write_run_header(writer, fleet, scenario_text, seed, [f.as_dict() for f in faults])
        with open_session(client_config(endpoint)) as session:
            rec = Recorder(session, fleet, writer)
            install_stop_handlers(rec.stop)
            if killed is not None:
                # Subscribed already: what arrives meanwhile waits in the queue, after the old messages.
                n = rec.resume(killed)
                killed.unlink()
                log.warning("recorder restarted: %d messages taken over from the killed recorder's file", n)
            log.info("recorder ready: %s -> %s", keys.all_keys(fleet), output)
            try:
                rec.run()
            finally:
                writer.close()
                log.info("recorder: %d messages on %d keys, file finished", writer.messages, len(rec.counts))
                rec.close()
        log.info("recorder stopped")
    return 0
