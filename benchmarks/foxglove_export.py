"""``fdi export`` with foxglove-sdk against the same channels written by hand (JSON + JSON schema, ``mcap``).

Both read the same recording with the project's reader, decode every payload the
same way and write the same topics with the same message counts and log times:

``sdk``
    ``fdi.foxglove_bridge.export``: foxglove-sdk's MCAP writer (Rust), Foxglove's
    protobuf schemas for the poses and the log lines, JSON for the rest.
``by hand``
    the plain ``mcap`` writer (Python), every channel JSON with a JSON schema, the
    poses and log lines as JSON ``foxglove.FrameTransform`` / ``foxglove.PoseInFrame``
    / ``foxglove.Log`` (the app decodes those in JSON too).

Each is run ``--repeat`` times (best time kept), beside reading and decoding the
recording alone (what both share). Both with their writer's defaults (zstd chunks).

    .venv/bin/python benchmarks/foxglove_export.py [RECORDING] [--repeat 3]

RECORDING defaults to ``runs/latest/recording.mcap`` (``make run`` writes one).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.writer import Writer

from fdi.foxglove_bridge.channels import (
    ESTIMATE_SUFFIX,
    WORLD,
    Band,
    bands_json,
    bands_of,
    bands_schema,
    event_json,
    json_bytes,
    message_json,
    residual_json,
    residual_schema,
    schema_of,
    topic_of,
)
from fdi.foxglove_bridge.export import export, find_thresholds
from fdi.protocol.codec import RejectCounter
from fdi.protocol.messages import Event, HostSteps, Message, Steps, Vec4, batches
from fdi.protocol.receive import receive
from fdi.recorder.reader import iter_messages, read_recording

ROOT = Path(__file__).resolve().parent.parent

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC = {"type": "object", "properties": {c: {"type": "number"} for c in "xyz"}}
_QUAT = {"type": "object", "properties": {c: {"type": "number"} for c in "xyzw"}}
SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransform": {"title": "foxglove.FrameTransform", "type": "object", "properties": {
        "timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC, "rotation": _QUAT}},
    "foxglove.PoseInFrame": {"title": "foxglove.PoseInFrame", "type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "pose": {"type": "object", "properties": {"position": _VEC, "orientation": _QUAT}}}},
    "foxglove.Log": {"title": "foxglove.Log", "type": "object", "properties": {
        "timestamp": _TIME, "level": {"type": "integer"}, "message": {"type": "string"}, "name": {"type": "string"},
        "file": {"type": "string"}, "line": {"type": "integer"}}},
}  # fmt: skip
_LEVEL = {"isolated": 4, "ambiguous": 4, "lost": 4, "detected": 3, "alarm": 3, "silent": 3, "late": 3}


def _stamp(ns: int) -> dict[str, int]:
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _pose(x: Vec4) -> tuple[dict[str, float], dict[str, float]]:
    half = x[2] / 2.0
    return {"x": x[0], "y": x[1], "z": 0.0}, {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


class HandWriter:
    """The channels of ``FleetChannels``, every one JSON with a JSON schema, on the plain ``mcap`` writer."""

    def __init__(self, writer: Writer, bands: dict[str, dict[str, Band]] | None, sigma: float) -> None:
        self.writer = writer
        self.bands = bands
        self.sigma = sigma
        self.counts: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def _put(self, topic: str, schema_for: Callable[[], dict[str, Any]], value: dict[str, Any], log_time: int) -> None:
        """Log ``value`` on ``topic``; ``schema_for`` gives its JSON schema when the channel is new."""
        chan = self._channels.get(topic)
        if chan is None:
            schema = schema_for()
            name = schema["title"]
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._schemas[name] = self.writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
            chan = self._channels[topic] = self.writer.register_channel(topic, "json", sid)
        n = self.counts.get(topic, 0)
        self.writer.add_message(chan, log_time, json_bytes(value), log_time, n)
        self.counts[topic] = n + 1

    def log(self, key: str, msg: Message, log_time: int) -> None:
        if isinstance(msg, Steps | HostSteps):
            for batch in batches(msg):
                self._log_steps(batch, log_time)
        elif isinstance(msg, Event):
            self._put("/diagnosis", lambda: schema_of(Event), event_json(msg), log_time)
            line = {"timestamp": _stamp(log_time), "level": _LEVEL.get(msg.kind, 2), "message": msg.text(),
                    "name": "diagnoser", "file": "", "line": 0}  # fmt: skip
            self._put("/diagnosis/log", lambda: SCHEMAS["foxglove.Log"], line, log_time)
        else:
            self._put(topic_of(key), lambda: schema_of(type(msg)), message_json(msg), log_time)

    def _log_steps(self, msg: Steps, log_time: int) -> None:
        if not msg.steps:
            return
        r = msg.robot
        for step in msg.steps:
            self._put(f"/{r}/residual", residual_schema, residual_json(step), log_time)
        last = msg.steps[-1]
        for suffix, child, x in (("", r, last.x), ("_estimate", r + ESTIMATE_SUFFIX, last.x_hat)):
            pos, rot = _pose(x)
            tf = {"timestamp": _stamp(log_time), "parent_frame_id": WORLD, "child_frame_id": child,
                  "translation": pos, "rotation": rot}  # fmt: skip
            self._put(f"/{r}/tf{suffix}", lambda: SCHEMAS["foxglove.FrameTransform"], tf, log_time)
            pose = {"timestamp": _stamp(log_time), "frame_id": WORLD, "pose": {"position": pos, "orientation": rot}}
            self._put(f"/{r}/pose{suffix}", lambda: SCHEMAS["foxglove.PoseInFrame"], pose, log_time)
        if self.bands is not None and r in self.bands:
            band_set = self.bands[r]
            band = bands_json(band_set, last, self.sigma)
            self._put(f"/{r}/bands", lambda: bands_schema(band_set), band, log_time)


def by_hand(src: Path, out: Path) -> dict[str, int]:
    """The export written by hand; returns the messages per topic."""
    rec = read_recording(src)
    th = find_thresholds(src)
    sigma = rec.scenario.diagnoser.sigma
    from fdi.diagnoser.thresholds import load

    bands = bands_of(load(th, rec.scenario.ids), sigma) if th is not None else None
    rejects = RejectCounter()
    with open(out, "wb") as f:
        writer = Writer(f)
        writer.start(profile="", library="fdi-benchmark-by-hand")
        hand = HandWriter(writer, bands, sigma)
        for m in iter_messages(src):
            env = receive(m.key, m.payload, rejects)
            if env is not None:
                hand.log(m.key, env.msg, m.log_time)
        writer.finish()
    return hand.counts


def read_only(src: Path, out: Path) -> dict[str, int]:
    """What both share: read the recording, decode every payload."""
    read_recording(src)
    rejects = RejectCounter()
    n = sum(1 for m in iter_messages(src) if receive(m.key, m.payload, rejects) is not None)
    return {"decoded": n}


def sdk(src: Path, out: Path) -> dict[str, int]:
    return export(src, out).topics


def best(fn: Callable[[Path, Path], dict[str, int]], src: Path, out: Path, repeat: int) -> tuple[float, dict[str, int]]:
    times, counts = [], {}
    for _ in range(repeat):
        started = time.perf_counter()
        counts = fn(src, out)
        times.append(time.perf_counter() - started)
    return min(times), counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", nargs="?", default=str(ROOT / "runs" / "latest" / "recording.mcap"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    src = Path(args.recording)
    if not src.is_file():
        sys.exit(f"{src}: no such recording (make run writes runs/latest/recording.mcap)")
    with tempfile.TemporaryDirectory() as tmp:
        outs = {"sdk": Path(tmp) / "sdk.mcap", "by hand": Path(tmp) / "hand.mcap", "read only": Path(tmp) / "none"}
        fns = {"sdk": sdk, "by hand": by_hand, "read only": read_only}
        results = {name: best(fn, src, outs[name], args.repeat) for name, fn in fns.items()}
        sizes = {name: outs[name].stat().st_size if outs[name].exists() else 0 for name in fns}
    assert results["sdk"][1] == results["by hand"][1], "the two exports differ in their messages per topic"
    messages = sum(results["sdk"][1].values())
    print(f"{src}: {src.stat().st_size / 1e6:.2f} MB recorded, {results['read only'][1]['decoded']} payloads; "
          f"{messages} Foxglove messages on {len(results['sdk'][1])} channels, best of {args.repeat}")  # fmt: skip
    print(f"{'':10} {'time (s)':>9} {'size (MB)':>10}")
    for name in fns:
        size = f"{sizes[name] / 1e6:10.2f}" if sizes[name] else f"{'-':>10}"
        print(f"{name:10} {results[name][0]:9.3f} {size}")
    sdk_t, hand_t = results["sdk"][0], results["by hand"][0]
    print(f"sdk / by hand: time {sdk_t / hand_t:.2f}, size {sizes['sdk'] / sizes['by hand']:.2f}")


if __name__ == "__main__":
    main()
