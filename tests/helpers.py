"""What several test modules share: the paper, running ``fdi``, deployments, synthetic streams, recordings.

The one home of the suite's helpers (as trio's ``_core/_tests/tutil.py``): no test
module imports another. Scenario variants go through :func:`scenario_file`, which
sets keys by name and fails on a key the scenario format does not have.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.loader import load
from fdi.base.scenario import DiagnoserSettings, Scenario
from fdi.deploy.processes import group_alive, pid_alive, wait_pid_exit
from fdi.diagnoser import thresholds as th
from fdi.diagnoser.channels import CHANNELS
from fdi.diagnoser.pipeline import diagnose
from fdi.diagnoser.thresholds import Band, Thresholds
from fdi.protocol import keys
from fdi.protocol.codec import encode
from fdi.protocol.messages import Residual, State, Step, Steps, Truth
from fdi.recorder.reader import read_recording
from fdi.recorder.writer import RecordingWriter, write_run_header

ROOT = Path(__file__).resolve().parent.parent
#: The paper's scenario file (shipped: ``fdi sim paper`` reads the same).
PAPER = ROOT / "scenarios" / "paper.toml"
#: The realtime speed of the tests' deployments.
SPEED = "3"


def scenario_file(path: Path, changes: Mapping[str, Any] | None = None, base: str | Path = PAPER, **keys: Any) -> Path:
    """Write ``base`` with ``changes`` to ``path`` (keys as :meth:`Scenario.replace` takes them); return ``path``.

    A key the scenario format does not have fails here, with its name, so a variant
    cannot silently stay the paper: ``scenario_file(p, {"faults[0].start": 6.0}, duration=9.0)``.
    """
    path.write_text(load(base).replace(changes, **keys).to_toml())
    return path


# --------------------------------------------------------------------------- running fdi and deployments


def ctrl_c_as_on_a_terminal() -> None:
    """``preexec_fn`` for a child that a test sends SIGINT to, as a Ctrl-C: SIGINT back to its default.

    A shell without job control (a CI script's ``make test &``) starts its background
    commands with SIGINT ignored, and every process they start inherits it; Python then
    installs no KeyboardInterrupt handler, and a command that relies on it never sees the Ctrl-C.
    """
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def fdi(
    *args: str, timeout: float = 240, check: bool = True, cpus: set[int] | None = None
) -> subprocess.CompletedProcess[str]:
    """Run ``fdi ARGS`` in its own session (on ``cpus`` only, if given: it and every process it starts)."""
    proc = subprocess.run(
        [sys.executable, "-m", "fdi.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        start_new_session=True,
        preexec_fn=None if cpus is None else lambda: os.sched_setaffinity(0, cpus),
    )
    if check:
        assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stderr[-3000:]}"
    return proc


@contextlib.contextmanager
def a_core_kept_busy() -> Iterator[int]:
    """A process spinning on one of this machine's cores (the highest) while the block runs; its pid."""
    core = max(os.sched_getaffinity(0))
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True,
                            preexec_fn=lambda: os.sched_setaffinity(0, {core}))  # fmt: skip
    try:
        yield spin.pid
    finally:
        os.killpg(spin.pid, signal.SIGKILL)
        spin.wait(10)


def fleet_session(state: dict[str, Any]) -> Any:
    """A Zenoh session on a run's router; as deploy, with its credentials, when the run is secure (the default)."""
    from fdi.protocol.security import DEPLOY_USER, load_credentials
    from fdi.protocol.transport import client_config, open_session

    if state.get("secure"):
        password = load_credentials(Path(state["run_dir"]) / "secrets")[DEPLOY_USER]
        return open_session(client_config(state["router"], DEPLOY_USER, password))
    return open_session(client_config(state["router"]))


@contextlib.contextmanager
def supervisor_stopped_after(sup: int) -> Iterator[None]:
    """Whatever happens inside, the supervisor ``sup`` is gone afterwards (SIGINT, then a bounded wait)."""
    try:
        yield
    finally:
        if pid_alive(sup):
            os.kill(sup, signal.SIGINT)
            wait_pid_exit(sup, 60)


def kill_as_it_runs(run_dir: Path, robot: str, kills: list[tuple[float, str]]) -> None:
    """SIGKILL each ``(t, service)`` of ``kills`` in turn once ``robot``'s progress has reached scenario time ``t``.

    The pid is read from ``state.json`` at each kill, so a service restarted meanwhile is killed as it is now.
    """
    import zenoh

    from fdi.protocol import keys
    from fdi.protocol.codec import decode
    from fdi.protocol.messages import Progress

    state_file = run_dir / "state.json"
    state = json.loads(state_file.read_text())
    reached = {t: threading.Event() for t, _ in kills}

    def on_progress(sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes()).msg
        if isinstance(msg, Progress) and msg.service == robot:
            for t, event in reached.items():
                if msg.t >= t:
                    event.set()

    with fleet_session(state) as session:
        sub = session.declare_subscriber(keys.progress(state["fleet"]), on_progress)
        try:
            for t, name in kills:
                assert reached[t].wait(60), f"{robot} never reached t = {t} s"
                services = json.loads(state_file.read_text())["services"]
                os.killpg(next(int(x["pid"]) for x in services if x["name"] == name), signal.SIGKILL)
        finally:
            sub.undeclare()


def run_dirs(runs: Path) -> list[Path]:
    return sorted(p for p in runs.iterdir() if p.is_dir() and not p.is_symlink())


def assert_all_gone(run_dir: Path) -> None:
    state = json.loads((run_dir / "state.json").read_text())
    assert state["status"] in ("stopped", "failed")
    pids = [s["pid"] for s in state["services"] if s["pid"]]
    assert pids, "no service was started"
    for pid in pids:
        assert not pid_alive(pid), f"process {pid} is still running"
        assert not group_alive(pid), f"process group {pid} still has members"
    assert not pid_alive(state["supervisor_pid"]) or state["supervisor_pid"] == os.getpid()


def up_json(runs: Path, thresholds: Path, *extra: str, scenario: Path = PAPER) -> tuple[dict[str, Any], Path]:
    """`fdi up --json` at SPEED into an empty runs folder; checks everything it started is gone."""
    proc = fdi(
        "up",
        str(scenario),
        "--json",
        "--speed",
        SPEED,
        "--runs-dir",
        str(runs),
        "--thresholds",
        str(thresholds),
        "--no-plots",
        *extra,
    )
    (run_dir,) = run_dirs(runs)
    assert_all_gone(run_dir)
    return json.loads(proc.stdout), run_dir


def up_background(runs: Path, scenario: Path, *args: str) -> tuple[Path, dict[str, Any]]:
    """``fdi up -d SCENARIO ARGS --runs-dir RUNS --no-plots``: its run folder and ``state.json`` once it runs."""
    out = fdi("up", "-d", str(scenario), *args, "--runs-dir", str(runs), "--no-plots", timeout=120).stdout
    assert f"started {load(scenario).name} in the background" in out, out
    run_dir = (runs / "latest").resolve()
    return run_dir, json.loads((run_dir / "state.json").read_text())


def offline(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in e.items() if k != "wall"} for e in events]  # wall clock: distributed only


def assert_realtime_equals_the_simulator(out: dict[str, Any], run_dir: Path, thresholds: Path) -> bool:
    """What the timing model guarantees: until a robot holds a stale input, realtime is the simulator.

    Every robot computes step k from its neighbours' messages of step k - 1 (it waits for them
    while they are talking), so its residuals are bitwise those of ``fdi sim`` with the same seed;
    a robot that had to hold an older message says so (``stale``) in every residual it sent.
    Returns whether no robot ever did (then the whole diagnosis is the simulator's).
    """
    rec = read_recording(run_dir / "recording.mcap")
    sim = simulate(rec.scenario)
    stale = [m.k for rt in rec.trace.robots.values() for m in rt.residual if m.stale > 0]
    upto = min(stale, default=rec.scenario.steps)
    for robot in rec.scenario.ids:
        a, b = rec.trace.robots[robot], sim.robots[robot]
        np.testing.assert_array_equal(a.x()[:upto], b.x()[:upto])
        np.testing.assert_array_equal(a.ref()[:upto], b.ref()[:upto])
        assert out["timing"][robot]["ticks"] == rec.scenario.steps
        assert out["timing"][robot]["stale_ticks"] == sum(m.stale > 0 for m in a.residual)
    if stale:
        return False
    expected = sim_summary((rec.scenario, th.load(thresholds), rec.scenario.seed))
    assert offline(out["events"]) == expected["events"]
    assert offline(out["alarms"]) == expected["alarms"]
    return True


# --------------------------------------------------------------------------- synthetic residual streams

IDS = ("m", "s1", "s2")
CHAIN = ((0, 0, 0), (1, 0, 0), (0, 1, 0))
TE = 0.01


def unit_thresholds(ids: tuple[str, ...] = IDS) -> Thresholds:
    bands = {r: {c: Band(0.0, 1.0 if c != "nis" else 2.0) for c in CHANNELS} for r in ids}
    return Thresholds("synthetic", ids, bands, warmup=0.0, runs=1)


def res(robot: str, k: int, ref: float = 0.0, nis: float = 1.0, measured: bool = True, innov: float = 0.0) -> Residual:
    nan = math.nan
    return Residual(
        robot,
        k,
        k * TE,
        (ref, 0.0, 0.0, 0.0),
        (innov, 0.0) if measured else (nan, nan),
        nis if measured else nan,
        measured,
        (0.0, 0.0, 0.0, 0.0),
    )


def settings(**kw: object) -> DiagnoserSettings:
    """Short windows; the ``cusum`` detector and the ``table`` rule unless ``kw`` picks others."""
    base = DiagnoserSettings(warmup=0.0, decision_window=0.5, clear_after=0.2, detector="cusum", decision="table")
    return replace(base, **kw)  # type: ignore[arg-type]


def fleet_stream(n: int, faulty: dict[str, tuple[int, float, float]]) -> list[Residual]:
    """Residuals of the chain; ``faulty[robot] = (from_step, ref value, nis value)``."""
    out = []
    for k in range(n):
        for r in IDS:
            start, ref, nis = faulty.get(r, (n + 1, 0.0, 1.0))
            out.append(
                res(r, k, ref if k >= start else 0.0, nis if k >= start else 1.0, innov=nis if k >= start else 0)
            )
    return out


# --------------------------------------------------------------------------- synthetic recordings

FLEET = "f1"
ROBOTS = ("m", "s1", "s2")
FAULTS = [Fault("m", "offset", "x", 0.5, 15.0), Fault("s1", "drift", "y", 0.1, 5.0, 8.0)]
T0 = 1_700_000_000_000_000_000  # ns


def crashed_s1(n: int = 300, stop: int = 100) -> list[Residual]:
    """s1 stops talking at step ``stop``; s2 holds its last message (staler every step) and drifts off."""
    out = []
    for m in fleet_stream(n, {}):
        if m.robot == "s1" and m.k >= stop:
            continue
        if m.robot == "s2" and m.k >= stop:
            m = replace(m, stale=m.k - stop + 1, ref=(5.0, 0, 0, 0) if m.k >= stop + 30 else m.ref)
        out.append(m)
    return out


def recorded_step(r: str, k: int) -> Step:
    """A plausible step of robot ``r`` (every 7th without a measurement), as a recording holds it."""
    t = k * 0.01
    x = (t, math.sin(t), 0.1 * k, 0.5)
    innov = (math.nan, math.nan) if k % 7 == 0 else (0.01, -0.02)
    res = Residual(r, k, t, (0.0, 0.0, 0.0, 0.0), innov, 0.5, k % 7 != 0, (0.0, 0.0, 0.0, 0.0))
    return Step.of(Truth(r, k, t, x, (0.0, 0.1)), State(r, k, t, x, (0.0, 0.1)), res)


def robot_batches(k: int, n: int = 1) -> list[tuple[str, bytes]]:
    """The batch each robot publishes after steps ``k`` to ``k + n - 1``."""
    return [
        (keys.steps(FLEET, r), encode(Steps(r, tuple(recorded_step(r, j) for j in range(k, k + n))), k, k * 0.01))
        for r in ROBOTS
    ]


def open_recording(path: Path, **kw: int | None) -> RecordingWriter:
    """A recording writer with the run header of the synthetic fleet ``FLEET`` (the paper's text, seed 3)."""
    w = RecordingWriter(path, **kw)  # type: ignore[arg-type]
    write_run_header(w, FLEET, PAPER.read_text(), 3, [f.as_dict() for f in FAULTS])
    return w


def sim_summary(args: tuple[Scenario, Thresholds, int]) -> dict[str, Any]:
    """``fdi sim``'s summary of one (scenario, thresholds, seed): the diagnosis the tests compare deployments with."""
    scenario, thresholds, seed = args
    scenario = scenario.with_seed(seed)
    return diagnose(scenario, simulate(scenario).residuals_in_order(), thresholds)[1]
