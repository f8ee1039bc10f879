"""Foxglove: a real recording exported and read back, and a live deployment served to a WebSocket client.

One short deployment (``fdi up --foxglove PORT``, the paper's fleet for 10 s with the
fault at 6 s) gives both: while it runs, a WebSocket client connects as the Foxglove
app does, subscribes to every advertised channel and collects what arrives; after it,
its recording is exported with ``fdi export`` and read back with the ``mcap`` library.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from fdi.foxglove_bridge.channels import json_bytes, residual_json, schema_of
from fdi.protocol import keys
from fdi.protocol.codec import RejectCounter
from fdi.protocol.messages import Event, Residual, State, Step, Steps, Truth
from fdi.protocol.receive import receive
from fdi.protocol.tap import Inbox
from fdi.recorder.reader import iter_messages, read_recording

from .helpers import PAPER, ROOT, assert_all_gone, run_dirs, scenario_file

#: What the client offers; foxglove-sdk 0.30 answers only the first (the app offers both).
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
ROBOTS = ("m", "s1", "s2")
#: Per robot topic: (schema name, schema encoding, message encoding).
ROBOT_TOPICS = {
    "tf": ("foxglove.FrameTransform", "protobuf", "protobuf"),
    "tf_estimate": ("foxglove.FrameTransform", "protobuf", "protobuf"),
    "pose": ("foxglove.PoseInFrame", "protobuf", "protobuf"),
    "pose_estimate": ("foxglove.PoseInFrame", "protobuf", "protobuf"),
    "residual": ("fdi.Residual", "jsonschema", "json"),
    "bands": ("fdi.Bands", "jsonschema", "json"),
}
FLEET_TOPICS = {
    "/diagnosis": ("fdi.Event", "jsonschema", "json"),
    "/diagnosis/log": ("foxglove.Log", "protobuf", "protobuf"),
    "/summary": ("fdi.Summary", "jsonschema", "json"),
    "/progress": ("fdi.Progress", "jsonschema", "json"),
    "/start": ("fdi.Start", "jsonschema", "json"),
}


# --------------------------------------------------------------------------- helpers


def pb(data: bytes) -> dict[int, list[Any]]:
    """A protobuf message's fields by number (wire format only: varints, doubles, bytes)."""
    out: dict[int, list[Any]] = {}
    i = 0

    def varint() -> int:
        nonlocal i
        shift = value = 0
        while True:
            b = data[i]
            i += 1
            value |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return value

    while i < len(data):
        key = varint()
        number, wire = key >> 3, key & 7
        v: Any
        if wire == 0:
            v = varint()
        elif wire == 1:
            v = struct.unpack_from("<d", data, i)[0]
            i += 8
        elif wire == 2:
            n = varint()
            v = data[i : i + n]
            i += n
        elif wire == 5:
            v = struct.unpack_from("<f", data, i)[0]
            i += 4
        else:
            raise AssertionError(f"wire type {wire} in {data!r}")
        out.setdefault(number, []).append(v)
    return out


def frame_transform(data: bytes) -> dict[str, Any]:
    """foxglove.FrameTransform: 1 timestamp, 2 parent, 3 child, 4 translation (x, y, z), 5 rotation (x, y, z, w)."""
    f = pb(data)
    ts, tr, rot = pb(f[1][0]), pb(f.get(4, [b""])[0]), pb(f.get(5, [b""])[0])
    return {
        "ns": ts.get(1, [0])[0] * 1_000_000_000 + ts.get(2, [0])[0],
        "parent": f[2][0].decode(),
        "child": f[3][0].decode(),
        "xyz": tuple(tr.get(n, [0.0])[0] for n in (1, 2, 3)),
        "q": tuple(rot.get(n, [0.0])[0] for n in (1, 2, 3, 4)),
    }


def pose_in_frame(data: bytes) -> dict[str, Any]:
    """foxglove.PoseInFrame: 1 timestamp, 2 frame_id, 3 pose (1 position, 2 orientation)."""
    f = pb(data)
    pose = pb(f[3][0])
    pos = pb(pose.get(1, [b""])[0])
    return {"frame": f[2][0].decode(), "xy": tuple(pos.get(n, [0.0])[0] for n in (1, 2))}


def log_line(data: bytes) -> dict[str, Any]:
    """foxglove.Log: 1 timestamp, 2 level, 3 message, 4 name."""
    f = pb(data)
    return {"level": f.get(2, [0])[0], "message": f[3][0].decode(), "name": f[4][0].decode()}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
    return port


@dataclass
class Seen:
    """What a WebSocket client saw of the live bridge."""

    subprotocol: str | None = None
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)  # by channel id, as advertised
    data: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict)  # topic -> (receive ns, payload)


def watch(port: int, done: threading.Event, seen: Seen, deadline: float) -> None:
    """Be the Foxglove app: subscribe to every channel advertised, collect messages until the server goes."""
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    subscribed: dict[int, str] = {}  # subscription id -> topic
    with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
        seen.subprotocol = ws.subprotocol
        while not done.is_set() and time.monotonic() < deadline:
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            except ConnectionClosed:
                return
            if isinstance(frame, bytes):
                assert frame[0] == 1, f"binary opcode {frame[0]}"  # Message Data
                sub, recv_ns = struct.unpack_from("<IQ", frame, 1)
                seen.data.setdefault(subscribed[sub], []).append((recv_ns, frame[13:]))
                continue
            op = json.loads(frame)
            if op["op"] == "serverInfo":
                seen.server_info = op
            elif op["op"] == "advertise":
                new = [c for c in op["channels"] if c["id"] not in seen.channels]
                for c in new:
                    seen.channels[c["id"]] = c
                    subscribed[c["id"]] = c["topic"]  # one subscription per channel, with the channel's id
                request = {"op": "subscribe", "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in new]}
                try:
                    ws.send(json.dumps(request))
                except (ConnectionClosed, TimeoutError):
                    # A channel advertised as the run ends (the summary's) can race the server's close.
                    return


def short_scenario(folder: Path) -> Path:
    """The paper's fleet for 10 s, its fault at 6 s (after the 5 s warm-up)."""
    return scenario_file(folder / "short.toml", {"faults[0].start": 6.0}, duration=10.0)


@dataclass
class LiveRun:
    run_dir: Path
    seen: Seen
    summary: dict[str, Any]
    started_ns: int
    stopped_ns: int


@pytest.fixture(scope="module")
def live_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveRun]:
    """`fdi up --foxglove PORT` (secure, realtime at speed 2, calibrating itself) with a client watching it."""
    tmp = tmp_path_factory.mktemp("foxglove")
    runs, port = tmp / "runs", free_port()
    argv = [sys.executable, "-m", "fdi.cli", "up", str(short_scenario(tmp)), "--json", "--speed", "2",
            "--runs-dir", str(runs), "--no-plots", "--foxglove", str(port)]  # fmt: skip
    started = time.time_ns()
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    ready, stderr = threading.Event(), []

    def read_stderr() -> None:  # drained all along: a full pipe would stall the supervisor
        assert proc.stderr is not None
        for line in proc.stderr:
            stderr.append(line)
            if "processes ready" in line:  # the supervisor's own announcement: the bridge is ready
                ready.set()
        ready.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    seen, done = Seen(), threading.Event()
    try:
        assert ready.wait(180), "fdi up never became ready"
        assert proc.poll() is None, "".join(stderr)[-3000:]
        failed: list[BaseException] = []

        def client_main() -> None:
            try:
                watch(port, done, seen, time.monotonic() + 120)
            except BaseException as e:  # re-raised below, in the test's own thread
                failed.append(e)

        client = threading.Thread(target=client_main, daemon=True)
        client.start()
        out, _ = proc.communicate(timeout=180)
        done.set()
        client.join(15)
        assert not client.is_alive()
        if failed:
            raise failed[0]
    finally:
        done.set()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(10)
    assert proc.returncode == 0, "".join(stderr)[-3000:]
    (run_dir,) = run_dirs(runs)
    assert_all_gone(run_dir)
    yield LiveRun(run_dir, seen, json.loads(out), started, time.time_ns())


# --------------------------------------------------------------------------- live


@pytest.mark.multiprocess
def test_live_bridge_advertises_the_channels_and_streams_binary_data(live_run: LiveRun) -> None:
    seen = live_run.seen
    assert seen.subprotocol in SUBPROTOCOLS
    assert seen.server_info["op"] == "serverInfo"
    advertised = {c["topic"]: (c["schemaName"], c["schemaEncoding"], c["encoding"]) for c in seen.channels.values()}
    for r in ROBOTS:
        for name, expected in ROBOT_TOPICS.items():
            assert advertised[f"/{r}/{name}"] == expected, (r, name)
    for topic in ("/diagnosis", "/diagnosis/log"):
        assert advertised[topic] == FLEET_TOPICS[topic]
    residual_schema = json.loads(next(c["schema"] for c in seen.channels.values() if c["topic"] == "/m/residual"))
    assert {"ref_x", "innov_x", "nis", "t"} <= set(residual_schema["properties"])

    # Binary message data arrived, on the robots' channels and the diagnosis, stamped within the run.
    for r in ROBOTS:
        for name in ("tf", "residual", "bands"):
            assert seen.data.get(f"/{r}/{name}"), f"nothing arrived on /{r}/{name}"
    for recv_ns, _ in seen.data["/m/tf"]:
        assert live_run.started_ns <= recv_ns <= live_run.stopped_ns
    recv_ns, payload = seen.data["/s1/tf"][-1]
    tf = frame_transform(payload)
    assert (tf["parent"], tf["child"]) == ("world", "s1") and tf["ns"] == recv_ns
    assert 0.0 < tf["xyz"][0] < 12.0  # somewhere along x = t, t <= 10 s
    residual = json.loads(seen.data["/m/residual"][-1][1])
    assert 0 <= residual["k"] < 1000 and set(residual) >= {"ref_x", "ref_y", "nis", "measured", "stale"}
    band = json.loads(seen.data["/m/bands"][-1][1])
    assert band["sigma"] == 3.0 and band["ref_x"]["lo"] < band["ref_x"]["mean"] < band["ref_x"]["hi"]
    events = [json.loads(p) for _, p in seen.data["/diagnosis"]]
    assert any(e["kind"] == "detected" and e["robot"] == "m" for e in events), events
    logs = [log_line(p) for _, p in seen.data["/diagnosis/log"]]
    assert any("detected m" in line["message"] for line in logs)

    # The run itself went as without the bridge; the bridge said what it did and is gone.
    assert live_run.summary["isolated"] == ["m"] and live_run.summary["complete"] is not False
    assert live_run.summary["services"]["foxglove"]["exit_code"] == 0
    text = (live_run.run_dir / "logs" / "foxglove.log").read_text()
    assert f"foxglove bridge ready: ws://127.0.0.1:{live_run_port(live_run)}" in text
    assert "0 dropped (queue full), 0 rejected" in text


def live_run_port(run: LiveRun) -> int:
    state = json.loads((run.run_dir / "state.json").read_text())
    (svc,) = [s for s in state["services"] if s["kind"] == "foxglove"]
    argv = svc["command"].split()
    return int(argv[argv.index("--port") + 1])


# --------------------------------------------------------------------------- export


@pytest.mark.multiprocess
def test_export_of_a_real_recording_reads_back_with_the_same_messages(live_run: LiveRun, tmp_path: Path) -> None:
    src = live_run.run_dir / "recording.mcap"
    out = tmp_path / "run.foxglove.mcap"
    done = subprocess.run(
        [sys.executable, "-m", "fdi.cli", "export", str(src), "-o", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"wrote {out}" in done.stdout and "thresholds.json" in done.stdout  # the run folder's bands

    rec = read_recording(src)
    fleet = rec.fleet
    source_times: dict[str, list[int]] = {}
    first_batch: dict[str, Steps] = {}
    for m in iter_messages(src):
        source_times.setdefault(m.key, []).append(m.log_time)
        env = receive(m.key, m.payload, RejectCounter())
        if env is not None and isinstance(env.msg, Steps):
            first_batch.setdefault(env.msg.robot, env.msg)

    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        found = {
            c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding, c.message_encoding)
            for c in summary.channels.values()
        }
        times: dict[str, list[int]] = {}
        first: dict[str, bytes] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            times.setdefault(channel.topic, []).append(message.log_time)
            first.setdefault(channel.topic, message.data)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}

    # Schemas: Foxglove's own for the poses and the log, JSON schemas for the rest.
    for r in ROBOTS:
        for name, expected in ROBOT_TOPICS.items():
            assert found[f"/{r}/{name}"] == expected
    for topic, expected in FLEET_TOPICS.items():
        assert found[topic] == expected
    assert metadata["fdi.run"]["fleet"] == fleet

    # Counts and log times: every source message is there, at its original log time.
    for r in ROBOTS:
        batches = source_times[keys.steps(fleet, r)]
        for name in ("tf", "tf_estimate", "pose", "pose_estimate", "bands"):
            assert times[f"/{r}/{name}"] == batches, (r, name)  # one per batch, at the batch's time
        assert len(times[f"/{r}/residual"]) == len(rec.trace.robots[r].residual) == 1000  # one per step
        assert sorted(set(times[f"/{r}/residual"])) == sorted(set(batches))
    assert times["/diagnosis"] == times["/diagnosis/log"] == source_times[keys.diagnosis(fleet)]
    assert len(times["/diagnosis"]) == len(rec.events) > 0
    for key, stamps in source_times.items():
        if not key.endswith("/steps") and key != keys.diagnosis(fleet):
            assert times["/" + key.split("/", 2)[2]] == stamps, key  # /progress, /start, /report/m, /summary ...
    per_key = {keys.diagnosis(fleet): 2} | {keys.steps(fleet, r): 5 for r in ROBOTS}  # channels fed by one message
    residuals = sum(len(rec.trace.robots[r].residual) for r in ROBOTS)
    assert sum(map(len, times.values())) == sum(len(v) * per_key.get(k, 1) for k, v in source_times.items()) + residuals

    # One message per channel decodes to what the recording holds: the poses are the first batch's newest step.
    batch = first_batch["m"]
    last = batch.steps[-1]
    tf = frame_transform(first["/m/tf"])
    assert (tf["parent"], tf["child"], tf["ns"]) == ("world", "m", times["/m/tf"][0])
    assert tf["xyz"] == pytest.approx((last.x[0], last.x[1], 0.0))
    assert tf["q"] == pytest.approx((0.0, 0.0, math.sin(last.x[2] / 2), math.cos(last.x[2] / 2)))
    est = frame_transform(first["/m/tf_estimate"])
    assert est["child"] == "m/estimate" and est["xyz"][:2] == pytest.approx(last.x_hat[:2])
    assert pose_in_frame(first["/m/pose"]) == {"frame": "world", "xy": pytest.approx(last.x[:2])}
    assert pose_in_frame(first["/m/pose_estimate"])["xy"] == pytest.approx(last.x_hat[:2])
    residual = json.loads(first["/m/residual"])
    assert residual["k"] == batch.steps[0].k and residual["ref_x"] == batch.steps[0].ref[0]
    assert len([t for t in times["/m/residual"] if t == times["/m/tf"][0]]) == len(batch.steps)
    bands = json.loads(first["/m/bands"])
    assert bands["k"] == last.k and set(bands) >= {"ref_x", "nis", "innov_y"}
    event = json.loads(first["/diagnosis"])
    assert (event["kind"], event["t"], event["robot"]) == (rec.events[0].kind, rec.events[0].t, rec.events[0].robot)
    assert log_line(first["/diagnosis/log"])["message"].startswith(f"t = {rec.events[0].t:.3f} s {rec.events[0].kind}")
    assert json.loads(first["/summary"])["data"]["isolated"] == ["m"]
    for topic in ("/progress", "/start"):
        assert isinstance(json.loads(first[topic]), dict)


# --------------------------------------------------------------------------- units


def test_residual_json_has_no_nan_and_quaternions_are_about_z() -> None:
    r = "m"
    res = Residual(r, 3, 0.03, (0.1, 0.2, 0.3, 0.4), (float("nan"), float("nan")), float("nan"), False, (0.0,) * 4)
    step = Step.of(
        Truth(r, 3, 0.03, (1.0, 2.0, 0.5, 0.5), (0.0, 0.0)), State(r, 3, 0.03, (1.0, 2.0, 0.5, 0.5), (0.0, 0.0)), res
    )
    data = json.loads(json_bytes(residual_json(step)))
    assert data["innov_x"] is None and data["nis"] is None and data["measured"] is False and data["ref_v"] == 0.4
    event = schema_of(Event)
    assert event["title"] == "fdi.Event" and "isolated" in event["properties"]["kind"]["enum"]
    assert event["properties"]["candidates"] == {"type": "array", "items": {"type": "string"}}


def test_the_inbox_drops_the_oldest_and_never_blocks() -> None:
    box = Inbox(maxlen=3)
    for i in range(5):
        box.put("k", bytes([i]), i)
    assert box.dropped == 2 and [p for _, p, _ in box.take()] == [b"\x02", b"\x03", b"\x04"] and len(box) == 0


def test_the_viewer_may_subscribe_and_declare_its_token_only() -> None:
    from fdi.protocol.security import access_control, with_viewer

    acl = with_viewer(access_control("f", ROBOTS), "f", "foxglove")
    mine = [p for p in acl["policies"] if "foxglove" in p["subjects"]]
    rules = {r["id"]: r for r in acl["rules"]}
    granted = {
        m for p in mine for rid in p["rules"] for m in rules[rid]["messages"] if "ingress" in rules[rid]["flows"]
    }
    assert "declare_subscriber" in granted and "liveliness_token" in granted
    assert "put" not in granted and "reply" not in granted and "query" not in granted
    assert {"id": "foxglove", "usernames": ["foxglove"]} in acl["subjects"]


def test_export_refuses_to_overwrite_its_recording(tmp_path: Path) -> None:
    from fdi.errors import RecordingError
    from fdi.foxglove_bridge.export import export

    src = tmp_path / "r.mcap"
    src.write_bytes(b"")
    with pytest.raises(RecordingError, match="would overwrite the recording"):
        export(src, src)


@pytest.mark.multiprocess
def test_a_background_run_serves_foxglove_too(tmp_path: Path, paper_thresholds_file: Path) -> None:
    from websockets.sync.client import connect

    port = free_port()
    runs = tmp_path / "runs"
    fdi = [sys.executable, "-m", "fdi.cli"]
    up = subprocess.run(
        [*fdi, "up", str(PAPER), "-d", "--no-faults", "--foxglove", str(port), "--runs-dir", str(runs),
         "--thresholds", str(paper_thresholds_file), "--no-plots"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert up.returncode == 0, up.stderr[-3000:]
    try:
        table = subprocess.run([*fdi, "ps", "--runs-dir", str(runs)], cwd=ROOT, capture_output=True, text=True,
                               timeout=60).stdout  # fmt: skip
        assert any(line.startswith("foxglove") and "running" in line for line in table.splitlines()), table
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=10) as ws:
            first = json.loads(ws.recv(timeout=10))
            assert first["op"] == "serverInfo"
    finally:
        down = subprocess.run([*fdi, "down", "--runs-dir", str(runs)], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)  # fmt: skip
    assert down.returncode == 0, down.stderr[-2000:]
