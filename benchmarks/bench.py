"""fdi bench: speed, cost and scale, each figure against a baseline measured in the same run.

    fdi bench [--quick] [--json] [--only NAME,...]
    .venv/bin/python benchmarks/bench.py [--quick] [--json]       (the same)

Prints a table and writes benchmarks/results.json; with --json it prints the same
object: {name: {"figure", "baseline", "ratio", "unit", "command", "baseline_is",
"detail"}}. ``ratio`` is figure / baseline. Figures:

- step_us: one robot core step (EKF, controller, residuals) against a bare
  filterpy ExtendedKalmanFilter predict + update on the same model (stock
  filterpy, scipy's inv, in a fresh process);
- latency_p50_ms, latency_p99_ms: robot -> diagnoser through the project (a paper
  run) against a raw zenoh-python publisher/subscriber pair through a router, same
  payload size;
- scale_star, scale_chain: the largest star / chain that runs in real time at
  100 Hz with no event, no lost message and a diagnoser that kept up, found by
  stepping N; baseline: the 50 robots asked for. ``detail`` holds CPU and RSS per
  process and the late ticks at each N;
- late_ticks_pct_star: late ticks of that largest star against N bare Python
  loops sleeping to the same 10 ms deadlines, at the same time of the run;
- diagnoser_msgs_per_s: residuals per second the diagnoser (decode + core) takes,
  against msgpack's bare unpacking of the same batches;
- recorder_msgs_per_s: batches per second the MCAP writer writes (all read back),
  against a bare file write of the same bytes;
- sim_robot_steps_per_s: the in-process simulator against the robot cores alone.

--quick (under 5 minutes here) shortens every run; the figures are the same kind.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import timeit
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import skeleton  # benchmarks/skeleton.py, beside this file

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"
RESULTS = ROOT / "benchmarks" / "results.json"
PY = sys.executable
TICK = 0.01


def figure(value: float, baseline: float, unit: str, command: str, baseline_is: str, **detail: Any) -> dict[str, Any]:
    return {
        "figure": round(value, 4),
        "baseline": round(baseline, 4),
        "ratio": round(value / baseline, 4) if baseline else None,
        "unit": unit,
        "command": command,
        "baseline_is": baseline_is,
        "detail": detail,
    }


def say(msg: str) -> None:
    """Progress on stderr (stdout stays the table or the JSON)."""
    sys.stderr.write(f"[bench {time.strftime('%H:%M:%S')}] {msg}\n")
    sys.stderr.flush()


# --------------------------------------------------------------------------- step_us

BARE_EKF = r"""
import sys, timeit, numpy as np
from filterpy.kalman import ExtendedKalmanFilter  # the stock import: scipy's inv in update
from fdi.agents import model
ekf = ExtendedKalmanFilter(dim_x=4, dim_z=2)
ekf.x = np.array([[0.0], [0.0], [0.0], [0.5]]); ekf.P = np.eye(4) * 0.1
ekf.Q = np.eye(4) * 1e-4; ekf.R = np.eye(2) * 1e-3
u = np.array([0.1, 0.0]); te = 0.01
def step():
    ekf.F = model.jacobian_f(ekf.x[:, 0], te)
    ekf.x = model.f(0.0, ekf.x[:, 0], u, te).reshape(4, 1)
    ekf.predict()
    ekf.update(ekf.x[:2, 0] + 0.001, model.jacobian_h, lambda x: model.h(x))
n = int(sys.argv[1])
print(min(timeit.repeat(step, number=n, repeat=5)) / n * 1e6)
"""


def bench_step(quick: bool) -> dict[str, Any]:
    from fdi.agents.params import robot_params
    from fdi.agents.robot import RobotCore
    from fdi.base.loader import load

    n = 1000 if quick else 3000
    sc = load(PAPER)
    params = robot_params(sc)
    cores = {p.id: RobotCore(p, 1) for p in params}
    k = [0]

    # The master and its first follower, the follower fed the master's output, as in a run.
    def step() -> None:
        kk = k[0] % sc.steps
        out = cores["m"].step(kk, {})
        if out is not None:
            cores["s1"].step(kk, {"m": out.truth if params[1].coupling == "sensed" else out.state})
        k[0] += 1

    core_us = min(timeit.repeat(step, number=n, repeat=5)) / n / 2 * 1e6
    bare = subprocess.run([PY, "-c", BARE_EKF, str(n)], capture_output=True, text=True, check=True, cwd=ROOT)
    bare_us = float(bare.stdout.strip())
    return {
        "step_us": figure(
            core_us,
            bare_us,
            "us",
            "fdi bench --only step_us",
            "stock filterpy ExtendedKalmanFilter predict + update on the same model",
            note="the core step is the EKF plus the controller, consensus and both residual families",
        )
    }


# --------------------------------------------------------------------------- sim


def bench_sim(quick: bool) -> dict[str, Any]:
    from fdi.agents.params import robot_params
    from fdi.agents.robot import RobotCore
    from fdi.agents.sim import simulate
    from fdi.base.loader import load

    sc = load(PAPER)
    if quick:
        sc = replace(sc, duration=10.0)
    t0 = time.perf_counter()
    trace = simulate(sc)
    sim_s = time.perf_counter() - t0
    steps = sum(len(r.residual) for r in trace.robots.values())
    # Baseline: the same cores stepped alone, each fed its neighbours' previous outputs, no inboxes or trace.
    params = robot_params(sc)
    cores = {p.id: RobotCore(p, sc.seed) for p in params}
    last: dict[str, Any] = {}
    t0 = time.perf_counter()
    for kk in range(sc.steps):
        now: dict[str, Any] = {}
        for p in params:
            nb = {n: last[n] for n in sc.in_neighbours(p.id) if n in last}
            out = cores[p.id].step(kk, {n: (o.truth if p.coupling == "sensed" else o.state) for n, o in nb.items()})
            if out is not None:
                now[p.id] = out
        last = now
    bare_s = time.perf_counter() - t0
    n = sc.steps * len(params)
    return {
        "sim_robot_steps_per_s": figure(
            steps / sim_s,
            n / bare_s,
            "robot steps/s",
            "fdi bench --only sim_robot_steps_per_s",
            "the same robot cores stepped in a bare loop (no inboxes, no trace)",
        )
    }


# --------------------------------------------------------------------------- diagnoser and recorder


def _batches(n_robots: int, duration: float) -> tuple[Any, list[bytes], Any]:
    """A fault-free star of ``n_robots`` simulated and calibrated, its steps encoded in batches of 10."""
    from fdi.agents.sim import simulate
    from fdi.base.fleets import fleet_toml
    from fdi.base.loader import loads
    from fdi.diagnoser.calibration import calibrate_scenario
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Step, Steps

    base = tomllib.loads(PAPER.read_text()) | {"duration": duration}
    sc = loads(fleet_toml(base, "star", n_robots)).without_faults()
    th = calibrate_scenario(sc, runs=3, fork=True)
    trace = simulate(sc)
    payloads = []
    for r, rt in trace.robots.items():
        steps = [Step.of(t, s, e) for t, s, e in zip(rt.truth, rt.state, rt.residual, strict=True)]
        for i in range(0, len(steps), 10):
            payloads.append(encode(Steps(r, tuple(steps[i : i + 10])), i, 0.0))
    # Interleave the robots the way they arrive: batch i of every robot, then batch i + 1.
    per = len(payloads) // n_robots
    payloads = [payloads[r * per + i] for i in range(per) for r in range(n_robots)]
    return sc, payloads, th


def bench_diagnoser_recorder(quick: bool) -> dict[str, Any]:
    import msgpack

    from fdi.diagnoser.decision import Diagnoser
    from fdi.diagnoser.signatures import SignatureTable
    from fdi.protocol.codec import decode
    from fdi.protocol.messages import Steps
    from fdi.recorder.reader import read_recording
    from fdi.recorder.writer import RecordingWriter

    sc, payloads, th = _batches(10, 10.0 if quick else 20.0)
    n_res = sum(len(decode(p).msg.steps) for p in payloads)  # type: ignore[union-attr]
    table = SignatureTable.from_adjacency(sc.ids, sc.adjacency)

    def diagnose_all() -> None:
        d = Diagnoser(table, th, sc.diagnoser)
        for p in payloads:
            batch = decode(p).msg
            assert isinstance(batch, Steps)
            for step in batch.steps:
                d.push(step.residual())
        d.finish()

    t = min(timeit.repeat(diagnose_all, number=1, repeat=3))
    t_raw = min(timeit.repeat(lambda: [msgpack.unpackb(p) for p in payloads], number=1, repeat=3))
    out = {
        "diagnoser_msgs_per_s": figure(
            n_res / t,
            n_res / t_raw,
            "residuals/s",
            "fdi bench --only diagnoser_msgs_per_s",
            "msgpack.unpackb of the same batches, nothing checked or judged",
            fleet_of_50_needs=5000,
            batches=len(payloads),
            note="in process: decode, check and judge; the process adds ~35 us of zenoh receive per batch",
        )
    }
    keys_of = [f"fdi/bench/{decode(p).msg.robot}/steps" for p in payloads]  # type: ignore[union-attr]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        with RecordingWriter(path) as w:
            from fdi.recorder.writer import write_run_header

            write_run_header(w, "bench", PAPER.read_text(), 1, [])
            for i, (key, p) in enumerate(zip(keys_of, payloads, strict=True)):
                w.write(key, p, i * 1000, i * 1000, i)
        t_rec = time.perf_counter() - t0
        back = read_recording(path).total
        raw = Path(tmp) / "raw.bin"
        t0 = time.perf_counter()
        with open(raw, "wb") as f:
            for p in payloads:
                f.write(p)
            f.flush()
            os.fsync(f.fileno())
        t_raw = time.perf_counter() - t0
    out["recorder_msgs_per_s"] = figure(
        len(payloads) / t_rec,
        len(payloads) / t_raw,
        "messages/s",
        "fdi bench --only recorder_msgs_per_s",
        "a bare file write (and fsync) of the same payloads",
        read_back=back,
        written=len(payloads),
        lost=len(payloads) - back,
        payload_bytes=int(np.mean([len(p) for p in payloads])),
    )
    return out


# --------------------------------------------------------------------------- latency


def _raw_latency(n: int, size: int) -> dict[str, float]:
    out = subprocess.run(
        [
            PY,
            str(ROOT / "benchmarks" / "transport_latency.py"),
            "--messages",
            str(n),
            "--raw-bytes",
            str(size),
            "--topology",
            "router",
            "--json",
        ],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
        timeout=300,
    )
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def _up(
    scenario: Path, thresholds: Path, runs: Path, sample_s: float | None, extra: tuple[str, ...] = ()
) -> tuple[dict[str, Any], dict[str, Any]]:
    """One ``fdi up --no-faults`` run; the summary and, if asked, CPU and RSS per service sampled mid-run."""
    cmd = [
        PY,
        "-m",
        "fdi.cli",
        "up",
        str(scenario),
        "--no-faults",
        "--thresholds",
        str(thresholds),
        "--runs-dir",
        str(runs),
        "--no-plots",
        "--json",
        *extra,
    ]
    samples: dict[str, Any] = {}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True
    )
    sampler = None
    if sample_s:
        sampler = threading.Thread(target=_sample, args=(runs, sample_s, samples, proc), daemon=True)
        sampler.start()
    try:
        stdout, stderr = proc.communicate(timeout=600)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 15)
        proc.communicate(timeout=30)
        raise
    if sampler is not None:
        sampler.join(timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"fdi up {scenario.name} exited {proc.returncode}: {stderr[-2000:]}")
    return json.loads(stdout), samples


def _sample(runs: Path, seconds: float, out: dict[str, Any], proc: subprocess.Popen[str]) -> None:
    tck, page = os.sysconf("SC_CLK_TCK"), os.sysconf("SC_PAGE_SIZE")
    state: dict[str, Any] = {}
    while state.get("status") != "running":
        if proc.poll() is not None:
            return
        with contextlib.suppress(OSError, ValueError):  # not written yet, or half written
            state = json.loads((runs / "latest" / "state.json").read_text())
        time.sleep(0.1)
    pids = {s["name"]: s["pid"] for s in state["services"]}

    def stat() -> dict[str, tuple[float, int]]:
        got = {}
        for name, pid in pids.items():
            try:
                f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            got[name] = ((int(f[11]) + int(f[12])) / tck, int(f[21]) * page)
        return got

    time.sleep(2.0)  # past the start
    a, t0 = stat(), time.time()
    time.sleep(seconds)
    b, t1 = stat(), time.time()
    for name in b:
        if name in a:
            out[name] = {
                "cpu_pct": round(100 * (b[name][0] - a[name][0]) / (t1 - t0), 2),
                "rss_mb": round(b[name][1] / 2**20, 1),
            }


BARE_LOOP = r"""
import sys, time
t0, n = float(sys.argv[1]), int(sys.argv[2]); late = 0
while time.time() < t0 - 0.05: time.sleep(0.01)
for k in range(n):
    target = t0 + k * 0.01
    d = target - time.time()
    if d > 0: time.sleep(d)
    if time.time() - target > 0.01: late += 1
print(late)
"""


def bare_loops(n: int, ticks: int) -> float:
    """Late ticks (%) of ``n`` bare Python processes sleeping to common 10 ms deadlines."""
    t0 = time.time() + 1.0 + 0.02 * n
    procs = [
        subprocess.Popen([PY, "-c", BARE_LOOP, str(t0), str(ticks)], stdout=subprocess.PIPE, text=True)
        for _ in range(n)
    ]
    late = [int(p.communicate(timeout=ticks * TICK + 120)[0]) for p in procs]
    return 100.0 * sum(late) / (n * ticks)


def _fleet(topology: str, n: int, duration: float, tmp: Path) -> tuple[Path, Path]:
    from fdi.base.fleets import fleet_toml
    from fdi.base.loader import loads
    from fdi.diagnoser.calibration import calibrate_scenario

    base = tomllib.loads(PAPER.read_text()) | {"duration": duration}
    text = fleet_toml(base, topology, n)
    scenario = tmp / f"{topology}{n}.toml"
    scenario.write_text(text)
    thresholds = tmp / f"{topology}{n}.thresholds.json"
    calibrate_scenario(loads(text, source=str(scenario)), fork=True).save(thresholds)
    return scenario, thresholds


def _judge(out: dict[str, Any]) -> dict[str, Any]:
    late = [v["late_ticks"] / max(1, v["ticks"]) for v in out["timing"].values()]
    lost = sum(int(v.get("lost", 0)) for v in out["latency_ms"].values())
    sent = sum(int(v) for v in out.get("diagnoser_received", {}).values())
    return {
        "events": len(out["events"]),
        "event_kinds": sorted({e["kind"] for e in out["events"]}),
        "lost": lost,
        "late_ticks_pct": round(100 * float(np.mean(late)), 3),
        "residuals_judged": sent,
        "ok": not out["events"] and lost == 0,
    }


def bench_scale(quick: bool) -> dict[str, Any]:
    duration = 8.0 if quick else 30.0
    sizes = {
        "star": (10, 20, 30) if quick else (10, 20, 30, 40, 50, 60, 80, 100),
        "chain": (10, 20) if quick else (10, 20, 30, 40, 50),
    }
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        for topology, ns in sizes.items():
            best, rows, best_row = 0, {}, None
            for n in ns:
                say(f"{topology} of {n}: calibrating, then {duration:g} s in real time")
                scenario, thresholds = _fleet(topology, n, duration, tmp)
                summary, procs = _up(scenario, thresholds, tmp / f"runs-{topology}{n}", min(10.0, duration - 3))
                row = _judge(summary)
                robots = [v for k, v in procs.items() if k not in ("router", "recorder", "diagnoser")]
                row["robot_cpu_pct"] = round(float(np.mean([r["cpu_pct"] for r in robots])), 2) if robots else None
                row["robot_rss_mb"] = round(float(np.mean([r["rss_mb"] for r in robots])), 1) if robots else None
                row["services"] = {k: v for k, v in procs.items() if k in ("router", "recorder", "diagnoser")}
                row["total_cpu_pct"] = round(sum(v["cpu_pct"] for v in procs.values()), 1)
                if topology == "star":
                    row["bare_loops_late_ticks_pct"] = round(bare_loops(n, int(duration / TICK)), 3)
                if topology == "star" and n == ns[0]:
                    say(f"skeleton star of {n}: the same processes and messages, no robot inside")
                    skel = skeleton.run(n, duration)
                    out["robot_cpu_pct"] = figure(
                        row["robot_cpu_pct"],
                        skel["robot_cpu_pct"],
                        "% of a core",
                        "fdi bench --only scale_star",
                        f"a zenoh client ticking at 100 Hz with a robot's messages and nothing else ({n}-robot star)",
                        skeleton=skel,
                    )
                    out["robot_rss_mb"] = figure(
                        row["robot_rss_mb"],
                        skel["robot_rss_mb"],
                        "MB",
                        "fdi bench --only scale_star",
                        "the same bare zenoh client (numpy not imported)",
                    )
                rows[n] = row
                say(f"{topology} of {n}: {'ok' if row['ok'] else 'FAILED'} {row}")
                if not row["ok"]:
                    break
                best, best_row = n, row
            out[f"scale_{topology}"] = figure(
                best,
                50,
                "robots",
                f"fdi bench --only scale_{topology}",
                "the 50 robots asked for (issue 8)",
                runs=rows,
                duration_s=duration,
            )
            if topology == "star":
                row = best_row or rows[ns[0]]
                out["late_ticks_pct_star"] = figure(
                    row["late_ticks_pct"],
                    max(row.get("bare_loops_late_ticks_pct", 0.0), 1e-9),
                    "%",
                    "fdi bench --only scale_star",
                    f"{best or ns[0]} bare Python loops sleeping to the same 10 ms deadlines, this run",
                )
    return out


def bench_latency(quick: bool) -> dict[str, Any]:
    from fdi.base.loader import load
    from fdi.diagnoser.calibration import calibrate_scenario

    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        th = tmp / "paper.thresholds.json"
        calibrate_scenario(load(PAPER), fork=True).save(th)
        say("paper scenario in real time, for robot -> diagnoser latency")
        summary, _ = _up(PAPER, th, tmp / "runs", None)
    lat = {k: v for k, v in summary["latency_ms"].items() if k.endswith("->diagnoser")}
    p50 = float(np.median([v["p50"] for v in lat.values()]))
    p99 = float(max(v["p99"] for v in lat.values()))
    from fdi.base.loader import load as _load

    size = _batch_size(_load(PAPER))
    say(f"raw zenoh pair through a router, {size}-byte payloads")
    raw = _raw_latency(1000 if quick else 3000, size)
    return {
        "latency_p50_ms": figure(
            p50,
            raw["p50"],
            "ms",
            "fdi bench --only latency",
            "raw zenoh-python pub/sub through a router, same payload size",
            edges=lat,
            payload_bytes=size,
        ),
        "latency_p99_ms": figure(
            p99,
            raw["p99"],
            "ms",
            "fdi bench --only latency",
            "raw zenoh-python pub/sub through a router, same payload size",
        ),
    }


def _batch_size(sc: Any) -> int:
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Step, Steps

    x = (0.1, 0.2, 0.3, 0.4)
    s = Step("m", 1, 0.01, x, (0.0, 0.1), x, (0.0, 0.1), x, (0.01, 0.02), 1.5, True, x, 1, 0, 1.0, 0.5)
    return len(encode(Steps("m", (s,) * sc.deploy.batch), 1, 0.0))


BENCHES = {
    "step_us": bench_step,
    "sim_robot_steps_per_s": bench_sim,
    "diagnoser_msgs_per_s": bench_diagnoser_recorder,
    "recorder_msgs_per_s": bench_diagnoser_recorder,
    "latency": bench_latency,
    "scale_star": bench_scale,
    "scale_chain": bench_scale,
}


def run(quick: bool, only: list[str] | None) -> dict[str, Any]:
    results: dict[str, Any] = {}
    done: set[Any] = set()
    for name, fn in BENCHES.items():
        if (only and name not in only) or fn in done:
            continue
        done.add(fn)
        say(f"{name} ...")
        t0 = time.time()
        results.update(fn(quick))
        say(f"{name}: {time.time() - t0:.0f} s")
    return results


def table(results: dict[str, Any]) -> str:
    lines = [f"{'figure':24} {'value':>12} {'baseline':>12} {'ratio':>8}  unit / baseline"]
    for name, r in results.items():
        ratio = f"{r['ratio']:.3g}" if r["ratio"] is not None else "-"
        value, base = f"{r['figure']:>12.4g}", f"{r['baseline']:>12.4g}"
        lines.append(f"{name:24} {value} {base} {ratio:>8}  {r['unit']} / {r['baseline_is']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="fdi bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="shorter runs (under 5 minutes)")
    ap.add_argument("--json", action="store_true", help="print the results object instead of the table")
    ap.add_argument("--only", help=f"comma-separated: {', '.join(BENCHES)}")
    ap.add_argument("-o", "--output", default=str(RESULTS), help="where to write the results (default: %(default)s)")
    args = ap.parse_args(argv)
    only = args.only.split(",") if args.only else None
    if only and (bad := [o for o in only if o not in BENCHES]):
        ap.error(f"--only: unknown {', '.join(bad)}; expected {', '.join(BENCHES)}")
    t0 = time.time()
    results = run(args.quick, only)
    meta = {
        "quick": args.quick,
        "seconds": round(time.time() - t0, 1),
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    Path(args.output).write_text(json.dumps(results | {"_run": meta}, indent=2) + "\n")
    if args.json:
        sys.stdout.write(json.dumps(results, indent=2) + "\n")
    else:
        sys.stdout.write(table(results) + f"\n\nwrote {args.output} ({meta['seconds']:.0f} s)\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
