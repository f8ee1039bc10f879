"""Where a big fleet's CPU goes: one ``fdi up`` in robot hosts, every process sampled by py-spy mid-run.

A fleet of the paper's settings (``fdi.bench.fleet``'s, calibrated), run at 100 Hz in real
time. Once it runs, each service (router, hosts, diagnoser, recorder) is sampled for
``--sample`` s by ``py-spy record --nonblocking`` (the processes are never paused) and its
CPU read from ``/proc`` over the same seconds. Printed: per process, its CPU and the
functions its samples end in (own time), the largest first; then the run's verdict.

    pip install py-spy      # into the .venv: not a dependency of fdi, a tool for this script
    .venv/bin/python benchmarks/profile_fleet.py star 2000 --per 500 --fault-on r1317
    .venv/bin/python benchmarks/profile_fleet.py chain 2000 --per 500
    .venv/bin/python benchmarks/profile_fleet.py star 5000 --per 500 --shards 2 --speed 0.2 --no-spy

The router is a Rust process: py-spy cannot sample it, only its CPU is read.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from fdi.bench.common import PY
from fdi.bench.fleet import _fleet, _judge, proc_stat, running_state


def _own_time(raw: Path, top: int) -> list[tuple[str, float]]:
    """The functions py-spy's samples end in (``raw``: its collapsed stacks), as shares of the samples."""
    own: collections.Counter[str] = collections.Counter()
    for line in raw.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        leaf = stack.rsplit(";", 1)[-1]
        name, _, where = leaf.partition(" (")
        own[f"{name} ({where.split(':')[0].rsplit('/', 1)[-1]})"] += int(count)
    total = sum(own.values()) or 1
    return [(name, round(100 * n / total, 1)) for name, n in own.most_common(top)]


def profile(
    state: dict[str, Any], wait_s: float, sample_s: float, folder: Path, top: int, spy: bool = True
) -> dict[str, Any]:
    """Each service's CPU over ``sample_s`` s, ``wait_s`` s after the run started, and py-spy's own time."""
    time.sleep(wait_s)
    pids = {s["name"]: s["pid"] for s in state["services"] if s.get("pid")}
    exe = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
    spies = {}
    for name, pid in pids.items():
        if name == "router" or not spy:
            continue
        cmd = [exe, "record", "--nonblocking", "--rate", "50", "-d", f"{sample_s:g}", "-p", str(pid), "-f", "raw", "-o"]
        spies[name] = subprocess.Popen([*cmd, str(folder / f"{name}.txt")], stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)  # fmt: skip
    before = {name: proc_stat(pid)[0] for name, pid in pids.items()}
    began = time.monotonic()
    for p in spies.values():
        p.wait(timeout=sample_s + 60)
    if not spies:
        time.sleep(sample_s)
    took = time.monotonic() - began
    out: dict[str, Any] = {}
    for name, pid in pids.items():
        try:
            cpu = round(100 * (proc_stat(pid)[0] - before[name]) / took, 1)
        except OSError:
            cpu = None
        raw = folder / f"{name}.txt"
        out[name] = {"cpu_pct": cpu, "own_time_pct": _own_time(raw, top) if raw.exists() else []}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("topology", choices=("star", "chain", "tree", "ring"))
    ap.add_argument("robots", type=int)
    ap.add_argument("--per", default="auto", help="robots per host (default auto)")
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated (and wall) seconds (default 20)")
    ap.add_argument("--shards", type=int, default=1, help="diagnoser shards (default 1: one diagnoser)")
    ap.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    ap.add_argument("--fault-on", metavar="ROBOT", help="the paper's offset on this robot (default: no fault)")
    ap.add_argument("--wait", type=float, default=6.0, help="seconds of the run before sampling (default 6)")
    ap.add_argument("--sample", type=float, default=6.0, help="seconds sampled (default 6)")
    ap.add_argument("--top", type=int, default=8, help="functions shown per process (default 8)")
    ap.add_argument("--no-spy", action="store_true", help="CPU only, no py-spy (what sampling itself costs)")
    ap.add_argument("--keep", metavar="DIR", help="copy the run's folder here (logs, summary; not the recording)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        scenario, thresholds = _fleet(args.topology, args.robots, args.seconds, folder)
        runs = folder / "runs"
        faults = ["--fault-on", args.fault_on] if args.fault_on else ["--no-faults"]
        cmd = [PY, "-m", "fdi.cli", "up", str(scenario), *faults, "--thresholds", str(thresholds), "--runs-dir",
               str(runs), "--no-plots", "--json", "--robots-per-process", str(args.per)]  # fmt: skip
        cmd += ["--speed", f"{args.speed:g}", "--diagnoser-shards", str(args.shards)]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        result: dict[str, Any] = {}

        def sample() -> None:
            state = running_state(runs, proc)
            if state:
                result.update(profile(state, args.wait, args.sample, folder, args.top, not args.no_spy))
                result["hosts"] = {s["name"]: s["robots"] for s in state["services"] if s["kind"] == "host"}

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        try:
            stdout, stderr = proc.communicate(timeout=args.seconds / args.speed + 600)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 15)
            proc.communicate(timeout=30)
            raise
        sampler.join(timeout=60)
        if args.keep:  # the run's folder, its logs and summary (not the recording: gigabytes at 5,000 robots)
            shutil.copytree(runs, args.keep, dirs_exist_ok=True, ignore=shutil.ignore_patterns("*.mcap"))
    hosts = result.pop("hosts", {})
    for name, p in sorted(result.items()):
        print(f"{name}: {p['cpu_pct']} % of a core")
        for fn, share in p["own_time_pct"]:
            print(f"    {share:5.1f} %  {fn}")
    if not stdout.lstrip().startswith("{"):
        raise SystemExit(f"fdi up exited {proc.returncode}: {stderr[-2000:]}")
    summary = json.loads(stdout)
    for host, robots in sorted(hosts.items()):  # a host's robots tick together: its first one's timing
        timing = summary["timing"].get(robots[0], {})
        print(
            f"{host} ({robots[0]}..): " + ", ".join(f"{k} {v}" for k, v in timing.items() if "lag" in k or "late" in k)
        )
    verdict = _judge(summary) | {"isolated": summary["isolated"], "false_alarms": len(summary["false_alarms"])}
    print(json.dumps(verdict | {"whole_run_cpu_pct": round(sum(p["cpu_pct"] or 0 for p in result.values()), 1)}))


if __name__ == "__main__":
    main()
