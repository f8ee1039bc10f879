"""A robot fleet without the robots: the floor of what a robot process costs on this machine.

Starts a router and N zenoh-python client processes shaped like a star fleet:
a leader that publishes a pose-sized message every 10 ms tick, N - 1 followers
that receive it and publish a batch-sized message every 10 ticks, and a sink
that receives the batches (as the diagnoser does). Nobody computes anything, so
each process's CPU is what its ticks and messages cost here: the baseline of
``fdi bench``'s per-robot CPU.

    .venv/bin/python -m fdi.bench.skeleton --robots 10 --seconds 10
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

POSE_BYTES = 191  # an encoded Pose
BATCH_BYTES = 2513  # an encoded Steps of 10


def _cpu() -> float:
    t = os.times()
    return t.user + t.system


def member(role: str, endpoint: str, t0: float, ticks: int) -> None:
    from fdi.protocol.transport import client_config, open_session

    got = [0]
    lock = threading.Lock()

    def on(_sample: object) -> None:
        with lock:
            got[0] += 1

    with open_session(client_config(endpoint)) as s:
        subs = []
        if role == "follower":
            subs.append(s.declare_subscriber("skeleton/m/pose", on))
        if role == "sink":
            subs.append(s.declare_subscriber("skeleton/*/steps", on))
        pose = s.declare_publisher("skeleton/m/pose")
        steps = s.declare_publisher(f"skeleton/{os.getpid()}/steps")
        sys.stdout.write("ready\n")
        sys.stdout.flush()
        while time.time() < t0 - 0.05:
            time.sleep(0.01)
        c0, w0, late = _cpu(), time.time(), 0
        for k in range(ticks):
            target = t0 + k * 0.01
            delay = target - time.time()
            if delay > 0:
                time.sleep(delay)
            if time.time() - target > 0.01:
                late += 1
            if role == "leader":
                pose.put(b"p" * POSE_BYTES)
            elif role == "follower" and k % 10 == 9:
                steps.put(b"s" * BATCH_BYTES)
        cpu, wall = _cpu() - c0, time.time() - w0
        # Resident now (as the bench reads the robots' from /proc), not the peak.
        rss_mb = int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        done = {"role": role, "cpu_pct": 100 * cpu / wall, "late": late, "got": got[0], "rss_mb": rss_mb}
        sys.stdout.write(json.dumps(done) + "\n")
        sys.stdout.flush()
        for sub in subs:
            sub.undeclare()


def run(robots: int, seconds: float) -> dict[str, float]:
    """Mean CPU (%) and late ticks (%) of the followers, with the leader's and the sink's CPU."""
    from fdi.deploy import processes
    from fdi.protocol.transport import free_endpoint

    ep = free_endpoint()
    started: list[subprocess.Popen[str]] = []
    try:
        router = subprocess.Popen(
            [sys.executable, "-m", "fdi.cli", "router", "--listen", ep, "--fleet", "skeleton"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
        )  # fmt: skip
        started.append(router)
        assert router.stderr is not None
        for line in router.stderr:
            if "router ready" in line:
                break
        ticks = int(seconds / 0.01)
        t0 = time.time() + 3.0 + 0.1 * robots  # every member started and subscribed by then
        roles = ["sink", "leader", *["follower"] * (robots - 1)]
        members = []
        for role in roles:
            p = subprocess.Popen(
                [sys.executable, "-m", "fdi.bench.skeleton", "--role", role, "--endpoint", ep,
                 "--t0", str(t0), "--ticks", str(ticks)],
                stdout=subprocess.PIPE, text=True, start_new_session=True,
            )  # fmt: skip
            started.append(p)
            members.append(p)
        out = []
        for p in members:
            assert p.stdout is not None
            lines = p.stdout.read().splitlines()
            p.wait(timeout=60)
            out.append(json.loads(lines[-1]))
        followers = [o for o in out if o["role"] == "follower"] or [o for o in out if o["role"] == "leader"]
        return {
            "robot_cpu_pct": sum(o["cpu_pct"] for o in followers) / len(followers),
            "robot_rss_mb": sum(o["rss_mb"] for o in followers) / len(followers),
            "late_ticks_pct": 100 * sum(o["late"] for o in followers) / (len(followers) * ticks),
            "leader_cpu_pct": next(o["cpu_pct"] for o in out if o["role"] == "leader"),
            "sink_cpu_pct": next(o["cpu_pct"] for o in out if o["role"] == "sink"),
        }
    finally:
        for p in started:
            processes.stop(processes.Child("skeleton", (), p))  # type: ignore[arg-type]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--role", choices=("leader", "follower", "sink"), help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", help=argparse.SUPPRESS)
    ap.add_argument("--t0", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--ticks", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role:
        member(args.role, args.endpoint, args.t0, args.ticks)
        return
    print(json.dumps(run(args.robots, args.seconds)))


if __name__ == "__main__":
    main()
