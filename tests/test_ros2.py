"""ROS 2: /diagnostics and the poses live (fdi up --ros2), runs as rosbag2, and a ROS 2 robot in the fleet.

What a ROS 2 user sees is checked with ROS 2's own code: a plain rclpy subscriber
(``tests/ros2/listener.py``) beside ``fdi up --ros2``, rosbags reading the exported
bag, and a plain rclpy unicycle (``examples/ros2_unicycle.py``) as a fleet member.
Without the ros2 extra those tests skip, saying so; the pure parts (health levels,
conversions, scenario keys, plan, refusals) run everywhere.

Every ROS 2 process of a test gets a ROS domain of its own and discovery on
localhost only (``ROS_DOMAIN_ID``, ``ROS_AUTOMATIC_DISCOVERY_RANGE``).
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from fdi.base.loader import load, loads
from fdi.deploy.plan import UpOptions, check_options, plan, started_here
from fdi.errors import ScenarioError, UserError
from fdi.foxglove_bridge.channels import Band
from fdi.plants.ros2 import conventions as ros
from fdi.protocol import keys
from fdi.protocol.codec import encode
from fdi.protocol.messages import Event, Start
from fdi.protocol.security import access_control, with_viewer
from fdi.recorder.reader import iter_messages, read_recording
from fdi.ros2.health import FleetHealth
from fdi.ros2.topics import FleetTopics

from .helpers import (
    FLEET,
    PAPER,
    ROOT,
    a_core_kept_busy,
    assert_all_gone,
    fdi,
    open_recording,
    recorded_step,
    robot_batches,
    run_dirs,
    scenario_file,
)

HAS_RCLPY = importlib.util.find_spec("rclpy") is not None
HAS_ROSBAGS = importlib.util.find_spec("rosbags") is not None
needs_rclpy = pytest.mark.skipif(
    not HAS_RCLPY, reason="ROS 2's rclpy is not installed: pip install 'fdi-fleet[ros2]' (docs/ros2.md)"
)
needs_rosbags = pytest.mark.skipif(not HAS_ROSBAGS, reason="rosbags is not installed: pip install 'fdi-fleet[ros2]'")

ROBOTS = ("m", "s1", "s2")
LISTENER = ROOT / "tests" / "ros2" / "listener.py"
UNICYCLE = ROOT / "examples" / "ros2_unicycle.py"
PAPER_ROS2 = ROOT / "scenarios" / "paper_ros2.toml"


#: The ROS 2 domains a test process hands out, one per call: a range per xdist worker (test_readme.py uses 100).
_DOMAINS = itertools.count()


def ros_env() -> dict[str, str]:
    """The environment of a test's ROS 2 processes: a domain of its own, discovery on localhost only."""
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
    domain = 10 + 30 * (worker % 3) + next(_DOMAINS) % 30
    return os.environ | {"ROS_DOMAIN_ID": str(domain), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}


# --------------------------------------------------------------------------- health and conversions (pure)


def test_a_robot_goes_warn_on_an_alarm_error_once_isolated_and_stale_while_silent() -> None:
    h = FleetHealth(ROBOTS)
    assert h.levels() == {"m": ros.OK, "s1": ros.OK, "s2": ros.OK}
    assert h.on_event(Event("alarm", 15.0, robot="m", channel="nis"))
    assert h.levels()["m"] == ros.WARN
    assert not h.on_event(Event("alarm", 15.01, robot="m", channel="ref_x"))  # still WARN: no change
    assert h.on_event(Event("isolated", 15.02, robot="m", candidates=("m",), signature=(1, 1, 1)))
    assert h.levels() == {"m": ros.ERROR, "s1": ros.OK, "s2": ros.OK}
    h.on_event(Event("alarm", 15.3, robot="m", channel="ref_y"))  # an isolation stands until cleared
    assert h.levels()["m"] == ros.ERROR
    h.on_event(Event("silent", 16.0, robot="m"))
    assert h.levels()["m"] == ros.ERROR  # an isolated robot stays ERROR, silent or not
    h.on_event(Event("silent", 16.0, robot="s2"))
    assert h.levels()["s2"] == ros.STALE
    h.on_event(Event("resumed", 16.5, robot="s2", channel="silence"))
    assert h.levels()["s2"] == ros.OK
    h.on_event(Event("ambiguous", 17.0, candidates=("s1", "s2")))
    assert h.levels() == {"m": ros.ERROR, "s1": ros.WARN, "s2": ros.WARN}
    h.on_event(Event("overload", 17.5, candidates=("s1",), channel="timing"))
    assert h.levels()["s1"] == ros.STALE
    h.on_event(Event("resumed", 18.0, channel="overload"))  # the end of an overload names no robot
    assert h.levels()["s1"] == ros.WARN
    h.on_event(Event("resumed", 18.5, robot="m", channel="silence"))
    assert h.levels()["m"] == ros.ERROR
    h.on_event(Event("cleared", 19.0, robot="m"))
    assert h.levels()["m"] == ros.OK
    h.on_event(Event("late", 20.0, robot="s1", channel="lag"))
    status = {s["hardware_id"]: s for s in h.statuses()}["s1"]
    assert status["level"] == ros.STALE and status["name"] == "fdi: s1"
    assert status["message"].startswith("late (lag) at t = 20.00 s")
    assert {"key": "last event", "value": "t = 20.000 s late s1 channel lag"} in status["values"]
    # A link: its receiving end is STALE and says which input, its source stays as it was.
    h.on_event(Event("resumed", 20.5, robot="s1", channel="late"))
    h.on_event(Event("late", 21.0, robot="s2", channel="stale"))
    h.on_event(Event("link", 21.0, robot="s2", candidates=("s1",), channel="stale"))
    status = {s["hardware_id"]: s for s in h.statuses()}["s2"]
    assert status["level"] == ros.STALE and "input from s1 is stale at t = 21.00 s: a link fault" in status["message"]
    assert {"key": "last event", "value": "t = 21.000 s link s1->s2 channel stale"} in status["values"]
    assert h.levels()["s1"] == ros.WARN  # the ambiguous verdict above, untouched by the link


def test_the_key_values_hold_the_residuals_against_their_bands() -> None:
    bands = {"m": {"ref_x": Band(0.0, 0.01, -0.03, 0.03), "nis": Band(2.0, 1.0, -1.0, 5.0)}}
    h = FleetHealth(ROBOTS, bands)
    step = recorded_step("m", 3)  # ref (0, 0, 0, 0), NIS 0.5
    h.on_step("m", step)
    h.on_step("nobody", step)  # a robot outside the fleet is not shown
    values = {kv["key"]: kv["value"] for kv in h.statuses()[0]["values"]}
    assert values["ref_x"] == "+0 (in [-0.03, +0.03])"
    assert values["nis"] == "+0.5 (in [-1, +5])"
    assert values["ref_y"] == "+0"  # no band for it
    assert (values["t"], values["step"], values["measured"]) == ("0.030", "3", "true")
    assert [s["hardware_id"] for s in h.statuses()] == list(ROBOTS)
    out = FleetHealth(ROBOTS, {"m": {"nis": Band(0.0, 0.1, -0.3, 0.3)}})
    out.on_step("m", step)
    assert {kv["key"]: kv["value"] for kv in out.statuses()[0]["values"]}["nis"] == "+0.5 (OUT of [-0.3, +0.3])"


def test_steps_become_poses_stamped_with_their_due_time_and_diagnostics_come_on_change_and_each_period() -> None:
    topics = FleetTopics(ROBOTS, None, period_ns=1_000_000_000)
    (batch,) = [m for k, m in robot_batches(0, 3) if k == keys.steps(FLEET, "s1")]
    from fdi.protocol.codec import decode

    steps = decode(batch).msg
    before = topics.convert(steps, 5_000)  # no start seen: the batch's own time
    assert [t for t, _, _ in before] == ["/s1/pose", "/s1/estimate"] * 3 + ["/diagnostics"]  # the first is due
    assert before[0][2]["header"]["stamp"] == {"sec": 0, "nanosec": 5_000}
    assert topics.convert(Start(t0=100.0, clock="realtime"), 10_000) == []
    poses = topics.convert(steps, 20_000)
    stamps = [f["header"]["stamp"] for t, _, f in poses if t == "/s1/pose"]
    assert stamps == [{"sec": 100, "nanosec": k * 10_000_000} for k in range(3)]  # t0 + k Te
    odom = next(f for t, _, f in poses if t == "/s1/estimate")
    assert odom["child_frame_id"] == "s1/base_link" and odom["header"]["frame_id"] == "map"
    assert odom["twist"]["twist"]["linear"]["x"] == steps.steps[0].x_hat[3]
    assert len(odom["pose"]["covariance"]) == 36
    alarm = topics.convert(Event("alarm", 0.02, robot="s1", channel="nis"), 30_000)
    assert [t for t, _, _ in alarm] == ["/fdi/events", "/diagnostics"]  # a level changed: at once
    (event,) = alarm[0][2]["status"]
    assert (event["level"], event["hardware_id"], event["name"]) == (ros.WARN, "s1", "fdi: alarm")
    assert [t for t, _, _ in topics.convert(Event("alarm", 0.03, robot="s1", channel="ref_x"), 40_000)] == [
        "/fdi/events"
    ]  # no change, not due
    assert topics.due(30_000 + 1_000_000_000) and not topics.due(30_000 + 999_999_999)


def test_a_pose_turns_about_z_and_yaw_reads_it_back() -> None:
    for theta in (-3.0, -0.5, 0.0, 1.2, 3.1):
        q = ros.pose_stamped((1.0, 2.0, theta, 0.5), 0)["pose"]["orientation"]
        assert (q["x"], q["y"]) == (0.0, 0.0)
        assert ros.yaw(q["z"], q["w"]) == pytest.approx(theta)
    assert ros.twist(0.4, -0.2) == {
        "linear": {"x": 0.4, "y": 0.0, "z": 0.0},
        "angular": {"x": 0.0, "y": 0.0, "z": -0.2},
    }


# --------------------------------------------------------------------------- scenario, plan, refusals


def ros2_text(robot_lines: str) -> str:
    text = PAPER.read_text()
    return text.replace('id = "s1"\n', f'id = "s1"\n{robot_lines}\n', 1)


def test_a_ros2_robot_in_a_scenario_its_topics_defaults_and_round_trip() -> None:
    s = loads(ros2_text('plant = "ros2"'), "x.toml")
    assert s.ros2_robots() == ("s1",)
    topics = s.robots[1].ros2
    assert topics is not None
    assert (topics.measurement, topics.cmd_vel, topics.truth) == ("/s1/measured_pose", "/s1/cmd_vel", "")
    assert s.robots[0].plant == "sim" and s.robots[0].ros2 is None
    shipped = load(PAPER_ROS2)
    assert shipped.ros2_robots() == ("s1",) and not shipped.faults
    assert shipped.robots[1].ros2 is not None and shipped.robots[1].ros2.truth == "/s1/ground_truth"
    assert loads(shipped.to_toml(), "again.toml").robots == shipped.robots


@pytest.mark.parametrize(
    ("lines", "tail", "message"),
    [
        ('plant = "gazebo"', "", "robots[1].plant: expected one of 'sim', 'ros2', got 'gazebo'"),
        ('plant = "ros2"\nros2 = { cmd_vel = "s1/cmd_vel" }', "", "robots[1].ros2.cmd_vel: expected an absolute ROS 2"),
        ('plant = "ros2"\nros2 = { odom = "/s1/odom" }', "", "robots[1].ros2.odom: unknown key"),
        ('ros2 = { truth = "/s1/truth" }', "", "robots[1].ros2: unknown key"),  # topics without plant = "ros2"
        ('plant = "ros2"', "[deploy]\nrobots_per_process = 3\n", "'s1' is a ROS 2 robot"),
    ],
)
def test_a_bad_ros2_robot_is_refused_by_its_key(lines: str, tail: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=re.escape(message)):
        loads(ros2_text(lines) + tail, "x.toml")


def test_up_with_ros2_plans_a_viewer_that_may_only_read(tmp_path: Path) -> None:
    s = load(PAPER)
    options = UpOptions(scenario_path=PAPER, ros2=True)
    services = {x.name: x for x in plan(s, options, "tcp/127.0.0.1:7447", "f", tmp_path, tmp_path / "th.json")}
    bridge = services["ros2"]
    assert bridge.kind == "ros2" and bridge.argv[3] == "ros2" and str(tmp_path / "th.json") in bridge.argv
    assert "ros2" in started_here(s, options)
    assert "ros2" not in started_here(s, UpOptions(scenario_path=PAPER))
    assert "ros2" not in {x.name for x in plan(s, UpOptions(scenario_path=PAPER), "e", "f", tmp_path, tmp_path)}
    with pytest.raises(UserError, match="--only ros2: the ROS 2 bridge runs only with --ros2"):
        started_here(s, UpOptions(scenario_path=PAPER, only=("ros2",), fleet="x"))
    acl = with_viewer(access_control("f", ROBOTS), "f", "ros2")
    puts = [r for r in acl["rules"] if r["id"].startswith("ros2")]
    assert [(r["messages"], r["key_exprs"]) for r in puts] == [(["liveliness_token"], [keys.liveliness("f", "ros2")])]
    assert "--ros2" in options.background_args(tmp_path)


def test_a_ros2_robot_refuses_a_pace_other_than_the_wall_clock() -> None:
    s = load(PAPER_ROS2)
    for clock, speed in (("lockstep", 1.0), ("realtime", 3.0)):
        with pytest.raises(UserError, match=r"s1 is a ROS 2 robot .* at speed 1"):
            check_options(s, UpOptions(scenario_path=PAPER_ROS2, clock=clock, speed=speed))  # type: ignore[arg-type]
    with pytest.raises(ScenarioError, match="'s1' is a ROS 2 robot"):
        s.with_robots_per_process(2)


def test_without_the_extra_ros2_and_a_ros2_robot_say_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    from fdi.plants.ros2.extra import require, require_rosbags

    for name in ("rclpy", "rosbags", "rosbags.rosbag2"):
        monkeypatch.setitem(sys.modules, name, None)  # import fails as if not installed
    with pytest.raises(
        UserError,
        match=r"--ros2 needs ROS 2's rclpy, which is not installed .*pip install 'fdi-fleet\[ros2\]'.*setup.bash",
    ):
        require("--ros2")
    with pytest.raises(UserError, match="pip install 'fdi-fleet"):
        check_options(load(PAPER_ROS2), UpOptions(scenario_path=PAPER_ROS2))
    with pytest.raises(UserError, match=r"fdi export --rosbag2 needs rosbags"):
        require_rosbags("fdi export --rosbag2")
    from fdi.cli import main

    assert main(["up", str(PAPER), "--ros2", "--runs-dir", "/nonexistent"]) == 2  # refused before anything starts


# --------------------------------------------------------------------------- rosbag2


def read_bag(folder: Path) -> tuple[dict[str, tuple[str, int]], dict[str, list[int]], dict[str, Any], tuple[int, int]]:
    """A rosbag2 as rosbags reads it: per topic its type and count, its log times, and its first message decoded."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    times: dict[str, list[int]] = {}
    first: dict[str, Any] = {}
    with Reader(folder) as reader:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        for conn, t, raw in reader.messages():
            times.setdefault(conn.topic, []).append(t)
            if conn.topic not in first:
                first[conn.topic] = store.deserialize_cdr(raw, conn.msgtype)
        span = (reader.start_time, reader.end_time)
    return topics, times, first, span


@needs_rosbags
def test_export_rosbag2_of_a_recording_reads_back_with_rosbags(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    t0 = 1_800_000_000_000_000_000
    with open_recording(path) as w:
        w.write(keys.start(FLEET), encode(Start(t0=t0 / 1e9, clock="realtime"), 0, 0.0), t0, t0, 0)
        for i, k in enumerate(range(0, 300, 10)):  # 3 s of batches, one every 0.1 s
            for key, payload in robot_batches(k, 10):
                w.write(key, payload, t0 + (i + 1) * 100_000_000, 0, 0)
        isolated = Event("isolated", 2.5, "m", ("m",), (1, 1, 1), None, 0.0)
        w.write(keys.diagnosis(FLEET), encode(isolated, 250, 0.0), t0 + 2_550_000_000, 0, 0)
    from fdi.ros2.rosbag import export_rosbag2

    out = tmp_path / "bag"
    result = export_rosbag2(path, out)
    assert (out / "metadata.yaml").is_file() and len(list(out.glob("*.mcap"))) == 1
    topics, times, first, span = read_bag(out)
    assert {t: c for t, (_, c) in topics.items()} == result.topics
    for r in ROBOTS:
        assert topics[f"/{r}/pose"] == (ros.POSE_STAMPED, 300) and topics[f"/{r}/estimate"] == (ros.ODOMETRY, 300)
    assert topics["/fdi/events"] == (ros.DIAGNOSTIC_ARRAY, 1)
    # /diagnostics: the first message, once a second after it, and at the isolation.
    assert topics["/diagnostics"][1] == 5 and t0 + 2_550_000_000 in times["/diagnostics"]
    assert span == (t0, t0 + 3_000_000_000 + 1)  # rosbags' end is one past the last message
    pose = first["/m/pose"]
    assert (pose.header.frame_id, pose.header.stamp.sec, pose.header.stamp.nanosec) == ("map", t0 // 10**9, 0)
    step = recorded_step("m", 0)
    assert (pose.pose.position.x, pose.pose.position.y) == pytest.approx(step.x[:2])
    assert first["/m/estimate"].child_frame_id == "m/base_link"
    (event,) = first["/fdi/events"].status
    assert (event.level, event.hardware_id, event.message) == (
        ros.ERROR,
        "m",
        "t = 2.500 s isolated m signature [1, 1, 1]",
    )
    assert [s.hardware_id for s in first["/diagnostics"].status] == list(ROBOTS)
    with pytest.raises(Exception, match="exists; a rosbag2 export writes a new folder"):
        export_rosbag2(path, out)
    export_rosbag2(path, out, overwrite=True)  # a bag may be replaced, anything else may not
    with pytest.raises(Exception, match="not a rosbag2 folder"):
        export_rosbag2(path, tmp_path, overwrite=True)


# --------------------------------------------------------------------------- the rclpy message builder


@needs_rclpy
def test_plain_fields_build_rclpy_messages_with_bytes_levels_and_nested_sequences() -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry

    from fdi.plants.ros2.node import build

    fields = ros.diagnostic_array([ros.status(ros.ERROR, "m", "isolated", {"a": "1", "b": "2"})], 1_500_000_000)
    msg = build(DiagnosticArray, fields)
    (status,) = msg.status
    assert status.level == bytes([ros.ERROR]) and status.hardware_id == "m"
    assert [(kv.key, kv.value) for kv in status.values] == [("a", "1"), ("b", "2")]
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_000)
    odom = build(Odometry, ros.odometry("s1", recorded_step("s1", 5), 0))
    assert odom.child_frame_id == "s1/base_link" and odom.pose.pose.position.x == recorded_step("s1", 5).x_hat[0]


# --------------------------------------------------------------------------- live, with ROS 2's own code


class Lines:
    """A child process's stdout, read all along in a thread, as JSON lines."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.items: list[dict[str, Any]] = []
        self.ready = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            item = json.loads(line)
            if item.get("ready"):
                self.ready.set()
            self.items.append(item)
        self.ready.set()

    def stop(self) -> list[dict[str, Any]]:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self._thread.join(5)
        return self.items


def ros_child(argv: list[str], env: dict[str, str]) -> Lines:
    """A plain rclpy script of the tests', ready once it said so."""
    proc = subprocess.Popen([sys.executable, *argv], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, start_new_session=True)  # fmt: skip
    lines = Lines(proc)
    if not lines.ready.wait(60) or proc.poll() is not None:
        lines.stop()
        pytest.fail(f"{argv[0]} did not start")
    return lines


def up(args: list[str], env: dict[str, str], runs: Path) -> tuple[dict[str, Any], Path]:
    """``fdi up ARGS --json`` in its own session; its summary and run folder (every process gone)."""
    argv = [sys.executable, "-m", "fdi.cli", "up", *args, "--json", "--no-plots", "--runs-dir", str(runs)]
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    try:
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, err[-3000:]
    (run_dir,) = run_dirs(runs)
    assert_all_gone(run_dir)
    return json.loads(out), run_dir


@dataclass
class LiveRun:
    summary: dict[str, Any]
    run_dir: Path
    heard: list[dict[str, Any]]


@pytest.fixture(scope="module")
def live_run(tmp_path_factory: pytest.TempPathFactory, paper_thresholds_file: Path) -> Iterator[LiveRun]:
    """The paper's fleet for 10 s (its fault at 6 s) under ``fdi up --ros2``, a plain rclpy node listening."""
    if not HAS_RCLPY:
        pytest.skip("ROS 2's rclpy is not installed: pip install 'fdi-fleet[ros2]' (docs/ros2.md)")
    tmp = tmp_path_factory.mktemp("ros2")
    scenario = scenario_file(tmp / "short.toml", {"faults[0].start": 6.0}, duration=10.0)
    env = ros_env()
    listener = ros_child([str(LISTENER), *ROBOTS], env)
    try:
        summary, run_dir = up([str(scenario), "--ros2", "--thresholds", str(paper_thresholds_file)], env, tmp / "runs")
    finally:
        heard = listener.stop()
    yield LiveRun(summary, run_dir, heard)


@pytest.mark.multiprocess
def test_a_ros2_node_hears_the_isolation_on_diagnostics_within_a_second_and_every_pose(live_run: LiveRun) -> None:
    summary, heard = live_run.summary, live_run.heard
    assert summary["isolated"] == ["m"]
    isolation = next(e for e in summary["events"] if e["kind"] == "isolated")
    arrays = [h for h in heard if h.get("topic") == "/diagnostics"]
    levels = [({s["hardware_id"]: s["level"] for s in a["status"]}, a["recv"]) for a in arrays]
    assert all(set(lv) == set(ROBOTS) for lv, _ in levels)
    first_error = next(recv for lv, recv in levels if lv["m"] == ros.ERROR)
    assert 0.0 <= first_error - isolation["wall"] < 1.0, first_error - isolation["wall"]
    assert all(lv["s1"] != ros.ERROR and lv["s2"] != ros.ERROR for lv, _ in levels)
    assert all(lv["m"] == ros.OK for lv, recv in levels if recv < isolation["wall"] - 0.5)
    error = next(a for a in arrays if a["status"][0]["level"] == ros.ERROR)["status"][0]
    assert error["name"] == "fdi: m" and error["message"].startswith("isolated as the faulty robot at t = 6.00 s")
    assert error["values"]["ref_x"].endswith("])")  # the residual against its band
    # ... and, half a second on, what failed: the key-values of its identification (fdi.diagnoser.identify).
    named = next(a["status"][0]["values"] for a in arrays if "fault kind" in a["status"][0]["values"])
    assert (named["fault kind"], named["fault target"]) == ("offset", "x"), named
    assert named["fault onset"].endswith(" s") and abs(float(named["fault onset"][:-2]) - 6.0) <= 0.1, named
    assert named["fault magnitude"].startswith(("0.4", "0.5")) and "(95 %: " in named["fault magnitude"]
    # 2 Hz at least, to the end of the run (the listener hears it once discovery has matched them)
    span = levels[-1][1] - levels[0][1]
    assert len(levels) >= 2 * span - 1 and span > 5
    events = [h["status"][0]["values"] for h in heard if h.get("topic") == "/fdi/events"]
    recorded = read_recording(live_run.run_dir / "recording.mcap").events  # every event, alarms too
    assert [(e["kind"], float(e["t"])) for e in events] == [(e.kind, round(e.t, 3)) for e in recorded]
    # Every robot's pose and estimate at the run's rate: one per step, stamped t0 + k Te.
    t0 = summary["t0"]
    for r in ROBOTS:
        for topic in (f"/{r}/pose", f"/{r}/estimate"):
            steps = [round((h["stamp"] - t0) / 0.01) for h in heard if h.get("topic") == topic]
            assert steps == list(range(1000 - len(steps), 1000)), topic  # in order, none lost, to the end
            assert len(steps) == 1000, (topic, len(steps))
            assert {h["frame"] for h in heard if h.get("topic") == topic} == {"map"}


@pytest.mark.multiprocess
@needs_rosbags
def test_fdi_export_rosbag2_of_a_live_run_has_every_topic_at_its_times(
    live_run: LiveRun, tmp_path: Path, paper_thresholds_file: Path
) -> None:
    src = live_run.run_dir / "recording.mcap"
    out = tmp_path / "bag"
    argv = ["export", str(src), "--rosbag2", str(out), "--thresholds", str(paper_thresholds_file)]
    done = subprocess.run([sys.executable, "-m", "fdi.cli", *argv], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"wrote rosbag2 {out}" in done.stdout and "bands from" in done.stdout
    topics, times, first, (start, end) = read_bag(out)
    logged = [m.log_time for m in iter_messages(src)]
    assert min(logged) <= start and end <= max(logged) + 1
    expected = {"/diagnostics", "/fdi/events"} | {f"/{r}/{n}" for r in ROBOTS for n in ("pose", "estimate")}
    assert set(topics) == expected
    for r in ROBOTS:
        assert topics[f"/{r}/pose"][1] == topics[f"/{r}/estimate"][1] == 1000
    assert topics["/fdi/events"][1] == len(read_recording(src).events)
    assert topics["/diagnostics"][1] >= 9  # a second of the recording each, at least
    assert first["/diagnostics"].status[0].name == "fdi: m"
    isolated = next(m.log_time for m in iter_messages(src) if m.key.endswith("/diagnosis") and b"isolated" in m.payload)
    assert isolated in times["/diagnostics"]  # a level changed: /diagnostics at that very log time
    assert first["/m/estimate"].child_frame_id == "m/base_link"


def robot_run(tmp: Path, env: dict[str, str], thresholds: Path, fault_at: float | None) -> tuple[dict[str, Any], Path]:
    """The paper's fleet for 10 s with s1 the tests' rclpy unicycle (a fault in it at ``fault_at``), no fdi fault,
    on a machine with one of its cores kept busy: its summary and run folder."""
    scenario = scenario_file(tmp / "ros2.toml", duration=10.0, base=PAPER_ROS2)
    fault = ["--fault-at", str(fault_at), "--offset", "0.5"] if fault_at is not None else []
    with a_core_kept_busy():
        robot = ros_child(
            [str(UNICYCLE), "--robot", "s1", "--initial", "-0.3", "0", "0", "0.5", "--seed", "4", *fault], env
        )
        try:
            return up([str(scenario), "--thresholds", str(thresholds)], env, tmp / "runs")
        finally:
            robot.stop()


@pytest.fixture(scope="module")
def fault_free_runs(tmp_path_factory: pytest.TempPathFactory, paper_thresholds_file: Path) -> list[tuple[Any, Path]]:
    """Two fault-free runs of the fleet with the rclpy unicycle as s1, a core kept busy, the paper's thresholds."""
    if not HAS_RCLPY:
        pytest.skip("ROS 2's rclpy is not installed: pip install 'fdi-fleet[ros2]' (docs/ros2.md)")
    return [robot_run(tmp_path_factory.mktemp("ros2-clean"), ros_env(), paper_thresholds_file, None) for _ in "ab"]


@pytest.mark.multiprocess
@needs_rclpy
def test_a_ros2_robot_without_a_fault_raises_no_alarm_on_a_busy_machine(fault_free_runs: list[Any]) -> None:
    for summary, _ in fault_free_runs:
        assert summary["complete"] and summary["isolated"] == [], summary["events"]
        assert summary["alarms"] == [] and summary["false_alarms"] == []
        assert not {e["kind"] for e in summary["events"]} & {"detected", "isolated", "ambiguous", "lost", "clock"}


@pytest.mark.multiprocess
@needs_rclpy
def test_a_ros2_robot_is_isolated_for_its_own_fault_with_thresholds_from_its_recordings(
    tmp_path: Path, fault_free_runs: list[Any]
) -> None:
    """``fdi calibrate --recordings`` of the two fault-free runs; the robot's own offset from 6 s, isolated at it
    after the fault and not before, diagnosed with those thresholds."""
    thresholds = tmp_path / "recorded.json"
    recordings = [str(run_dir / "recording.mcap") for _, run_dir in fault_free_runs]
    proc = fdi("calibrate", str(PAPER_ROS2), "--recordings", *recordings, "-o", str(thresholds))
    assert "2 fault-free runs" in proc.stdout
    summary, _ = robot_run(tmp_path, ros_env(), thresholds, fault_at=6.0)
    assert summary["isolated"] == ["s1"], summary["events"]
    assert summary["complete"]
    alarms = [e for e in summary["events"] if e["kind"] in ("alarm", "detected")]
    assert alarms and min(e["t"] for e in alarms) >= 6.0  # nothing before the robot's fault
    assert next(e for e in summary["events"] if e["kind"] == "isolated")["t"] < 6.5
