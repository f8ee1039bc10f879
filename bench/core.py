"""``fdi bench``'s figures measured in one process: a core step, the simulator, the diagnoser and the recorder."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
import timeit
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from fdi.bench.common import PY, figure, paper

__all__ = ["bench_diagnoser_recorder", "bench_fleet_judge", "bench_identify", "bench_sim", "bench_step"]


# --------------------------------------------------------------------------- step_us

BARE_EKF = r"""
import sys, timeit, numpy as np
from filterpy.kalman import ExtendedKalmanFilter  # the stock import: scipy's inv in update
from fdi.plants import unicycle
ekf = ExtendedKalmanFilter(dim_x=4, dim_z=2)
ekf.x = np.array([[0.0], [0.0], [0.0], [0.5]]); ekf.P = np.eye(4) * 0.1
ekf.Q = np.eye(4) * 1e-4; ekf.R = np.eye(2) * 1e-3
u = np.array([0.1, 0.0]); te = 0.01
def step():
    ekf.F = unicycle.jacobian_f(ekf.x[:, 0], te)
    ekf.x = unicycle.f(0.0, ekf.x[:, 0], u, te).reshape(4, 1)
    ekf.predict()
    ekf.update(ekf.x[:2, 0] + 0.001, unicycle.jacobian_h, lambda x: unicycle.h(x))
n = int(sys.argv[1])
print(min(timeit.repeat(step, number=n, repeat=5)) / n * 1e6)
"""


def bench_step(quick: bool) -> dict[str, Any]:
    from fdi.agents.params import robot_params
    from fdi.agents.robot import RobotCore
    from fdi.base.loader import load

    n = 1000 if quick else 3000
    sc = load("paper")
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
    bare = subprocess.run([PY, "-c", BARE_EKF, str(n)], capture_output=True, text=True, check=True)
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

    sc = load("paper")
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
    from fdi.base.loader import load, loads
    from fdi.diagnoser.calibration import calibrate_scenario
    from fdi.protocol.codec import encode
    from fdi.protocol.messages import Step, Steps

    base = load("paper").replace(duration=duration).without_faults()
    sc = loads(fleet_toml(base.as_dict(), "star", n_robots))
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
    batches = [decode(p).msg for p in payloads]
    n_res = sum(len(b.steps) for b in batches if isinstance(b, Steps))
    table = SignatureTable.from_inputs(sc.ids, sc.inputs)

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
    keys_of = [f"fdi/bench/{b.robot}/steps" for b in batches if isinstance(b, Steps)]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        t0 = time.perf_counter()
        with RecordingWriter(path) as w:
            from fdi.recorder.writer import write_run_header

            write_run_header(w, "bench", paper().read_text(), 1, [])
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


def bench_fleet_judge(quick: bool) -> dict[str, Any]:
    """Residuals/s a live diagnoser judges of a 100-robot star: from two hosts' batches (the fleet path on their
    columns), from each robot's residuals (the fleet path on messages), against the scalar path; and each of two
    diagnoser shards on its own part's host (``per_shard_per_s``)."""
    from fdi.diagnoser.decision import Diagnoser
    from fdi.diagnoser.shards import ShardPlan, shard_core
    from fdi.diagnoser.signatures import SignatureTable
    from fdi.protocol.codec import decode
    from fdi.protocol.messages import Steps

    robots = 100
    sc, payloads, th = _batches(robots, 10.0 if quick else 20.0)
    table = SignatureTable.from_inputs(sc.ids, sc.inputs)
    # What the diagnoser process hands its core: every batch decoded, as they arrive (robot after robot).
    batches = [b for p in payloads if isinstance(b := decode(p).msg, Steps)]
    arrived = [[s.residual() for s in b.steps] for b in batches]
    n_res = sum(map(len, arrived))
    hosts = _as_hosts(batches, (sc.ids[: robots // 2], sc.ids[robots // 2 :]))

    def judge(how: str) -> Diagnoser:
        d = Diagnoser(table, th, sc.diagnoser, own_silence=False, vectorised=how != "scalar")
        if how == "rows":
            for host_batch in hosts:
                d.push_many([d.rows_of(host_batch)])  # type: ignore[list-item]
        else:
            for batch in arrived:
                d.push_many(batch)
        d.finish()
        return d

    ways = ("rows", "fleet", "scalar")
    times = {how: min(timeit.repeat(partial(judge, how), number=1, repeat=3)) for how in ways}
    got = {how: judge(how) for how in ways}
    plan = ShardPlan.of(table, 2)  # each shard's part as one host, as fdi up --diagnoser-shards 2 makes them
    shard_hosts = _as_hosts(batches, plan.parts)

    def judge_shard(part: tuple[str, ...]) -> None:
        d = shard_core(sc, th, sc.diagnoser, part, own_silence=False)
        for host_batch in shard_hosts:
            if (rows := d.rows_of(host_batch)) is not None:  # its own part's batches only
                d.push_many([rows])
        d.finish()

    per_shard = {f"{len(part)} robots": round(len(part) * n_res / robots / min(
        timeit.repeat(partial(judge_shard, part), number=1, repeat=3))) for part in plan.parts}  # fmt: skip
    return {
        "diagnoser_judge_per_s": figure(
            n_res / times["rows"],
            n_res / times["scalar"],
            "residuals/s",
            "fdi bench --only diagnoser_judge_per_s",
            "the scalar path (one residual at a time) on the same residuals, same verdicts",
            robots=robots,
            hosts=2,
            fleet_steps=got["rows"].fleet_steps,
            steps=sc.steps,
            from_residuals_per_s=round(n_res / times["fleet"]),
            same_events=got["rows"].events == got["fleet"].events == got["scalar"].events,
            per_shard_per_s=per_shard,
            target=200_000,
            note="judging only, from two hosts' batches decoded (the fleet path on their columns); "
            "from_residuals_per_s: the same from a Residual per robot and step; decoding is diagnoser_msgs_per_s; "
            "per_shard_per_s: each of two shards' cores on its part's rows (residuals of its part/s)",
        )
    }


def _as_hosts(batches: list[Any], hosts: tuple[tuple[str, ...], ...]) -> list[Any]:
    """Robots' batches of 10 steps as their hosts would send them: per 10 steps and host, one HostSteps."""
    from fdi.protocol.messages import HOST_FLOATS, HostSteps

    steps: dict[str, list[Any]] = {b.robot: [] for b in batches}
    for b in batches:
        steps[b.robot].extend(b.steps)
    out = []
    for first in range(0, len(next(iter(steps.values()))), 10):
        for h, robots in enumerate(hosts):
            rows = [(j, s) for k in range(first, first + 10) for j, r in enumerate(robots) if k < len(steps[r])
                    for s in (steps[r][k],)]  # fmt: skip
            ints = np.array([(j, s.k, s.age, s.stale, int(s.measured)) for j, s in rows], dtype=np.int64)
            floats = np.array([[v for name in HOST_FLOATS for v in np.atleast_1d(getattr(s, name))] for _, s in rows])
            out.append(HostSteps(f"host{h}", tuple(robots), ints, floats))
    return out


# --------------------------------------------------------------------------- diagnoser_identify_per_s


def bench_identify(quick: bool) -> dict[str, Any]:
    """The diagnoser core on the paper's fault with identification, against the same core without it."""
    from fdi.agents.sim import simulate
    from fdi.base.loader import load
    from fdi.diagnoser.calibration import calibrate_scenario
    from fdi.diagnoser.decision import Diagnoser
    from fdi.diagnoser.identify import Identifier
    from fdi.diagnoser.signatures import SignatureTable

    sc = replace(load("paper"), duration=20.0 if quick else 30.0)
    th = calibrate_scenario(sc, runs=2, fork=True)
    residuals = list(simulate(sc).residuals_in_order())
    table = SignatureTable.from_inputs(sc.ids, sc.inputs)
    made: list[Diagnoser] = []

    def diagnose_all(identify: bool) -> None:
        d = Diagnoser(table, th, sc.diagnoser, identifier=Identifier.of(sc, th.signatures) if identify else None)
        for msg in residuals:
            d.push(msg)
        d.finish()
        made.append(d)

    with_it = min(timeit.repeat(partial(diagnose_all, True), number=1, repeat=3))
    without = min(timeit.repeat(partial(diagnose_all, False), number=1, repeat=3))
    said = [e for e in made[0].events if e.kind in ("identified", "unidentified")]
    ident = Identifier.of(sc, th.signatures)
    assert ident is not None
    for msg in residuals:
        ident.push(sc.ids.index(msg.robot), msg.k, msg.innov, msg.ref, msg.u)
    k = residuals[-1].k
    fit_s = min(timeit.repeat(partial(ident.identify, "m", k - 100, k), number=1, repeat=5))
    n = len(residuals)
    return {
        "diagnoser_identify_per_s": figure(
            n / with_it,
            n / without,
            "residuals/s",
            "fdi bench --only diagnoser_identify_per_s",
            "the same core and residuals without identification",
            per_residual_us=round((with_it - without) / n * 1e6, 2),
            fit_ms=round(fit_s * 1e3, 1),
            said=len(said),
            answer=said[-1].text() if said else None,
            note="a fit: every onset of the last 4 s before the alarm and 10 shapes over 3 s; 0.5 s apart while "
            "an isolated robot's window fills",
        )
    }
