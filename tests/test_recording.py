"""Recordings: write and read back, survive a writer killed with SIGKILL, recover a cut file."""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from fdi.errors import RecordingError
from fdi.protocol import keys
from fdi.protocol.codec import encode
from fdi.protocol.messages import Command, Event, Progress, Summary
from fdi.recorder.reader import RecordedMessage, iter_messages, read_recording
from fdi.recorder.recover import recover
from fdi.recorder.scanner import has_footer
from fdi.recorder.writer import RecordingWriter

from .helpers import FAULTS, FLEET, ROBOTS, ROOT, T0, open_recording, robot_batches

STEPS = 400  # per robot, in batches of 10


def _count_with_make_reader(path: Path) -> int:
    with open(path, "rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


# --------------------------------------------------------------------------- closed files


@pytest.fixture()
def closed(tmp_path: Path) -> tuple[Path, list[RecordedMessage]]:
    """A properly closed recording and what was written to it, in order."""
    path = tmp_path / "run.mcap"
    written: list[RecordedMessage] = []

    def put(key: str, payload: bytes, i: int) -> None:
        item = RecordedMessage(key, T0 + i * 1_000_000, T0 + i * 1_000_000 - 250, 1000 + i, payload)
        w.write(item.key, item.payload, item.log_time, item.publish_time, item.sequence)
        written.append(item)

    with open_recording(path) as w:
        for k in range(0, STEPS, 10):
            for key, payload in robot_batches(k, 10):
                put(key, payload, len(written))
            put(keys.progress(FLEET), encode(Progress("diagnoser", k * 0.01, k, k // 10), k, 0.0), len(written))
        put(keys.command(FLEET, "m"), encode(Command("m", "inject", FAULTS[0].as_dict()), 0, 0.0), len(written))
        for i, kind in enumerate(("alarm", "detected", "isolated")):
            event = Event(kind, 0.2 + i * 0.01, "m", ("m",), (1, 0), "innov_x", 0.0)  # type: ignore[arg-type]
            put(keys.diagnosis(FLEET), encode(event, i, 0.0), len(written))
        put(keys.diagnosis(FLEET), b"\x81\xa1v\x02", len(written))  # not a message of this schema
        stray = encode(Progress("m", 0.0, 0, 0), 0, 0.0)
        put(keys.steps(FLEET, "m"), stray, len(written))  # a Progress on a steps key
        put(keys.summary(FLEET), encode(Summary(FLEET, {"detected": False}), 0, 0.0), len(written))
        put(keys.summary(FLEET), encode(Summary(FLEET, {"detected": True, "delay": 0.21}), 1, 0.0), len(written))
    return path, written


def test_round_trip_of_a_closed_recording(closed: tuple[Path, list[RecordedMessage]]) -> None:
    path, written = closed
    assert has_footer(path)
    assert list(iter_messages(path)) == written  # keys, times, sequences and payloads, in order
    assert _count_with_make_reader(path) == len(written)

    rec = read_recording(path)
    assert rec.complete and rec.truncated_bytes == 0
    expected: dict[str, int] = {}
    for item in written:
        expected[item.key] = expected.get(item.key, 0) + 1
    assert rec.messages == expected
    assert rec.total == len(written) > 150
    assert rec.rejected == 2
    assert rec.fleet == FLEET and rec.seed == 3
    assert rec.scenario.name == "paper" and rec.scenario.ids == ROBOTS
    assert rec.scenario.source == str(path)
    assert rec.faults == tuple(FAULTS)
    assert rec.metadata["fdi"]["scenario_name"] == "paper"
    assert rec.trace.counts() == {r: {"truth": STEPS, "state": STEPS, "residual": STEPS} for r in ROBOTS}
    m = rec.trace.robots["m"]
    assert [t.k for t in m.truth] == list(range(STEPS))
    assert math.isnan(m.residual[0].innov[0]) and not m.residual[0].measured
    assert [e.kind for e in rec.events] == ["alarm", "detected", "isolated"]
    assert rec.summary == {"detected": True, "delay": 0.21}


def test_writer_counters_and_sequence_wrap(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    payload = encode(Progress("p", 0.0, 0, 0), 0, 0.0)
    with RecordingWriter(path, max_chunk_age_ns=100) as w:
        w.write("fdi/f1/progress", payload, 0, 0, 2**32 + 5)
        assert (w.messages, w.durable_messages, w.chunks) == (1, 0, 0)
        w.write("fdi/f1/progress", payload, 100, 100, 1)  # a chunk 100 ns old is finished
        assert (w.messages, w.durable_messages, w.chunks) == (2, 2, 1)
        assert w.channels == {"fdi/f1/progress": 1}
    assert [m.sequence for m in iter_messages(path)] == [5, 1]
    with pytest.raises(RecordingError, match="recording is closed"):
        w.write("fdi/f1/progress", payload, 0, 0, 0)


def test_writer_finishes_the_file_when_the_block_raises(tmp_path: Path) -> None:
    path = tmp_path / "e.mcap"
    with pytest.raises(RuntimeError, match="boom"), open_recording(path) as w:
        for key, payload in robot_batches(0):
            w.write(key, payload, T0, T0, 0)
        raise RuntimeError("boom")
    assert has_footer(path)
    assert read_recording(path).total == 3


def test_not_a_recording(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"hello, this is not MCAP at all")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        read_recording(junk)
    with pytest.raises(RecordingError, match="not an MCAP file"):
        recover(junk, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()
    bare = tmp_path / "bare.mcap"
    with RecordingWriter(bare) as w:
        w.write("fdi/f1/progress", encode(Progress("p", 0.0, 0, 0), 0, 0.0), 0, 0, 0)
    with pytest.raises(RecordingError, match=r"no attachment 'scenario\.toml'"):
        read_recording(bare)
    with pytest.raises(RecordingError, match="overwrite its source"):
        recover(bare, bare)


# --------------------------------------------------------------------------- cut files


def test_cut_files_are_read_and_recovered(closed: tuple[Path, list[RecordedMessage]], tmp_path: Path) -> None:
    _, written = closed
    # Rewrite the same messages in small chunks so the cuts fall between many chunks.
    small = tmp_path / "small.mcap"
    with open_recording(small, chunk_size=2048) as w:
        for item in written:
            w.write(item.key, item.payload, item.log_time, item.publish_time, item.sequence)
    data = small.read_bytes()
    previous = -1
    for cut in range(len(data) // 10, len(data), len(data) // 10):
        broken = tmp_path / f"cut{cut}.mcap"
        broken.write_bytes(data[:cut])
        assert not has_footer(broken)
        rec = read_recording(broken)
        assert not rec.complete
        assert rec.total >= previous  # a longer prefix never gives less
        previous = rec.total
        assert 0 <= rec.truncated_bytes < 4096
        fixed = tmp_path / f"fixed{cut}.mcap"
        report = recover(broken, fixed)
        assert report.messages == rec.total
        assert report.truncated_bytes == rec.truncated_bytes
        assert (report.attachments, report.metadata) == (1, 1)
        assert has_footer(fixed)
        assert _count_with_make_reader(fixed) == rec.total
        again = read_recording(fixed)
        assert again.complete and again.messages == rec.messages and again.faults == tuple(FAULTS)
    assert previous > len(written) * 0.8


# --------------------------------------------------------------------------- SIGKILL

CHILD = """
import sys
from pathlib import Path

sys.path.insert(0, sys.argv[3])
from tests.helpers import T0, open_recording, robot_batches

w = open_recording(Path(sys.argv[1]))
k = 0
extra = int(sys.argv[2])
while w.chunks < 3 or extra > 0:
    if w.chunks >= 3:
        extra -= 1
    for key, payload in robot_batches(k):
        w.write(key, payload, T0 + k * 10_000_000, T0 + k * 10_000_000 - 1000, k)
    k += 1
print(w.messages, w.durable_messages, w.chunks, flush=True)
sys.stdin.read()  # block until killed
"""


@pytest.mark.timeout(60)
def test_recording_survives_sigkill(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), "20", str(ROOT)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # the writer is ready: 3 chunks are on disk, one is in progress
        if not line:
            assert proc.stderr is not None
            pytest.fail(f"writer exited early: {proc.stderr.read()}")
        written, durable, chunks = (int(v) for v in line.split())
        os.killpg(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        for pipe in (proc.stdin, proc.stdout, proc.stderr):
            if pipe is not None:
                pipe.close()
    assert chunks == 3 and 0.7 * written < durable < written

    # The footer is gone: mcap's indexed reader cannot use the file.
    assert not has_footer(path)
    with open(path, "rb") as f, pytest.raises((McapError, struct.error, ValueError, OSError)):
        list(make_reader(f).iter_messages())

    # Streaming gives back every finished chunk, header included, and nothing half written.
    rec = read_recording(path)
    assert not rec.complete
    assert rec.total == durable and rec.rejected == 0
    assert rec.truncated_bytes == 0  # each finished chunk was flushed whole
    assert rec.scenario.name == "paper" and rec.seed == 3 and rec.faults == tuple(FAULTS)
    # A batch of one Step per robot and step: a truth, a state and a residual each.
    assert sum(n for robot in rec.trace.counts().values() for n in robot.values()) == 3 * durable
    assert [t.k for t in rec.trace.robots["m"].truth] == list(range(len(rec.trace.robots["m"].truth)))

    fixed = tmp_path / "fixed.mcap"
    report = recover(path, fixed)
    assert report.messages == rec.total
    assert report.chunks_ok == chunks
    assert report.channels == 3  # one steps key per robot
    assert report.truncated_bytes == 0
    assert _count_with_make_reader(fixed) == rec.total
    assert read_recording(fixed).trace.counts() == rec.trace.counts()


# --------------------------------------------------------------------------- the recorder process


class _Wedged:
    """A Zenoh session whose teardown hangs (zenoh issues #434, dora-rs #2776): every undeclare blocks
    until ``release`` is set. The test feeds samples through the subscription callbacks it keeps."""

    def __init__(self) -> None:
        self.callbacks: list[object] = []
        self.hung, self.release = threading.Event(), threading.Event()

    def _entity(self) -> SimpleNamespace:
        def undeclare() -> None:
            self.hung.set()
            self.release.wait(30)

        return SimpleNamespace(undeclare=undeclare, put=lambda payload: None)

    def declare_subscriber(self, key: str, callback: object) -> SimpleNamespace:
        self.callbacks.append(callback)
        return self._entity()

    def declare_publisher(self, key: str) -> SimpleNamespace:
        return self._entity()

    def declare_queryable(self, key: str, callback: object) -> SimpleNamespace:
        return self._entity()

    def liveliness(self) -> SimpleNamespace:
        return SimpleNamespace(declare_token=lambda key: self._entity())

    def __enter__(self) -> _Wedged:
        return self

    def __exit__(self, *exc: object) -> None:
        self.hung.set()
        self.release.wait(30)


def test_the_recorder_finishes_its_file_before_a_zenoh_teardown_that_hangs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from fdi.recorder import process

    session, stops, ready = _Wedged(), [], threading.Event()

    def install_stop_handlers(stop: threading.Event) -> None:  # the recorder's stop: what its SIGINT would set
        stops.append(stop)
        ready.set()

    monkeypatch.setattr(process, "open_session", lambda conf: session)
    monkeypatch.setattr(process, "install_stop_handlers", install_stop_handlers)
    path = tmp_path / "recording.mcap"
    text = (ROOT / "scenarios" / "paper.toml").read_text()
    recorder = threading.Thread(target=process.main, args=("tcp/127.0.0.1:1", FLEET, path, text, 3, tuple(FAULTS)))
    recorder.start()
    try:
        assert ready.wait(10), "the recorder did not start"
        for key, payload in robot_batches(0, 5):
            session.callbacks[0](SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda p=payload: p)))
        stops[0].set()  # SIGINT
        assert session.hung.wait(10), "the recorder never tore Zenoh down"
        # Zenoh hangs now, and deploy would SIGKILL the recorder: the file is whole already.
        assert has_footer(path)
        rec = read_recording(path)
        assert rec.complete and rec.total == len(ROBOTS)
        assert [t.k for t in rec.trace.robots["m"].truth] == list(range(5))
    finally:
        session.release.set()
        recorder.join(30)
    assert not recorder.is_alive()
