"""The recorder process: everything of the fleet (but the poses, which its batches hold) into one MCAP file.

Payloads are stored exactly as they travelled (msgpack), one channel per key
expression, with ``log_time`` = receive time, ``publish_time`` = the sender's
send time and ``sequence`` = the sender's counter, both read from the envelope.
SIGINT and SIGTERM finish the file (footer, summary, index); after SIGKILL
``fdi recover`` rebuilds a valid file from the finished chunks.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path

import zenoh

from fdi.base.scenario import Fault
from fdi.base.service import install_stop_handlers
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter, encode
from fdi.protocol.messages import Report
from fdi.protocol.receive import receive
from fdi.protocol.transport import client_config, open_session
from fdi.recorder.writer import RecordingWriter, write_run_header

log = logging.getLogger("fdi.recorder")

#: Seconds between two batches written: no thread is woken per message.
BATCH_S = 0.05


class Recorder:
    """Subscription on the whole fleet; a single thread writes the file."""

    def __init__(self, session: zenoh.Session, fleet: str, writer: RecordingWriter) -> None:
        self.session = session
        self.fleet = fleet
        self.writer = writer
        self.queue: deque[tuple[str, bytes, int]] = deque()
        self.stop = threading.Event()
        self.rejects = RejectCounter(logger=log)
        self.counts: dict[str, int] = {}
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in keys.recorded(fleet)]
        self._report_key = keys.report(fleet, "recorder")
        self._pub = session.declare_publisher(self._report_key)
        self._token = session.liveliness().declare_token(keys.liveliness(fleet, "recorder"))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == self._report_key:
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
            self.writer.write(key, payload, recv_ns, publish_ns, seq)
            self.counts[key] = self.counts.get(key, 0) + 1

    def _report(self) -> None:
        data: dict[str, object] = {
            "counts": dict(self.counts),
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
        for sub in self._subs:
            sub.undeclare()
        self._drain()
        self._report()

    def close(self) -> None:
        self._token.undeclare()


def main(endpoint: str, fleet: str, output: Path, scenario_text: str, seed: int, faults: tuple[Fault, ...]) -> int:
    """Entry point of ``fdi recorder``."""

    output.parent.mkdir(parents=True, exist_ok=True)
    with RecordingWriter(output) as writer:
        write_run_header(writer, fleet, scenario_text, seed, [f.as_dict() for f in faults])
        with open_session(client_config(endpoint)) as session:
            rec = Recorder(session, fleet, writer)
            install_stop_handlers(rec.stop)
            log.info("recorder ready: %s -> %s", keys.all_keys(fleet), output)
            try:
                rec.run()
            finally:
                rec.close()
        log.info("recorder: %d messages on %d keys, file finished", writer.messages, len(rec.counts))
    return 0
