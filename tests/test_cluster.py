"""Experiments on dask.distributed: the same numbers, to the bit, at any number of workers, a worker killed or not.

The clusters are real: a local one (``--workers 2``), and one started with dask's own
``dask scheduler`` and ``dask worker`` commands on loopback ports. Without the cluster
extra those tests skip, saying so; the refusals and the shard arithmetic run everywhere.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from fdi.errors import UserError
from fdi.experiments.cluster import Cluster, ClusterSpec
from fdi.experiments.mc import merge, run_batch, run_shard, shards

from .helpers import PAPER, ROOT, ctrl_c_as_on_a_terminal

HAS_DASK = importlib.util.find_spec("distributed") is not None
needs_dask = pytest.mark.skipif(
    not HAS_DASK, reason="dask.distributed is not installed: pip install 'fdi-fleet[cluster]'"
)
BIN = Path(sys.executable).parent
#: ``fdi mc --json`` keys that are timings of this run, not its figures.
TIMINGS = ("wall_s", "robot_steps_per_s", "scalar_robot_steps_per_s", "speedup")


def figures(out: str) -> dict[str, Any]:
    result: dict[str, Any] = json.loads(out)
    return {k: v for k, v in result.items() if k not in TIMINGS}


def mc(*args: str, watch: Any = None) -> dict[str, Any]:
    """``fdi mc paper --no-faults --runs 400 --json ARGS``'s figures (``watch(line)`` sees its stderr lines)."""
    argv = [sys.executable, "-m", "fdi.cli", "mc", str(PAPER), "--no-faults", "--runs", "400", "--json", *args]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    err: list[str] = []

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            err.append(line)
            if watch is not None:
                watch(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert proc.stdout is not None
        out = proc.stdout.read()
        proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(10)
    assert proc.returncode == 0, "".join(err)[-3000:]
    return figures(out)


# --------------------------------------------------------------------------- shards (no dask)


def test_shards_cut_the_seeds_in_order_and_merged_give_the_whole(paper_thresholds: Any) -> None:
    from fdi.base.loader import load

    assert shards(10, 100, 4) == [(100, 101, 102, 103), (104, 105, 106, 107), (108, 109)]
    scenario = load(PAPER).replace({"faults[0].start": 6.0}, duration=8.0)
    whole = run_batch(scenario, paper_thresholds, 24, first_seed=500, chunk=24, scalar=1.0)
    parts = [run_shard(scenario, paper_thresholds, [scenario.diagnoser], seeds)[0] for seeds in shards(24, 500, 8)]
    merged = merge(parts)
    for name in ("runs", "false_alarms", "isolated", "alarm_onsets", "detection_delays"):
        assert getattr(merged, name) == getattr(whole, name), name  # 8 at a time or 24: the same runs, same bits
    assert merged.detection_delays["m"] and merged.isolated > 0  # the paper's fault: something to compare


def test_a_cluster_spec_is_one_or_the_other_and_says_what_is_wrong() -> None:
    with pytest.raises(UserError, match="one or the other"):
        ClusterSpec(workers=2, scheduler="tcp://h:8786")
    with pytest.raises(UserError, match="--workers: expected a whole number >= 1, got 0"):
        ClusterSpec(workers=0)
    with pytest.raises(UserError, match="--scheduler: expected an address such as tcp://HOST:8786"):
        ClusterSpec(scheduler="h:8786")


def test_a_shard_store_gives_back_only_what_the_same_inputs_computed_and_only_when_resuming(tmp_path: Path) -> None:
    from fdi.experiments.cluster import ShardStore

    fresh = ShardStore(tmp_path / "shards")
    (key,) = fresh.keys(run_shard, ("scenario", 1.0), [(1, 2)])
    fresh.put(key, {"runs": 2})
    assert fresh.get(key) == (False, None)  # a fresh run computes everything again
    resumed = ShardStore(tmp_path / "shards", resume=True)
    assert resumed.get(key) == (True, {"runs": 2})
    assert resumed.keys(run_shard, ("scenario", 1.0), [(1, 2)]) == [key]
    others = [resumed.keys(run_shard, ("scenario", 2.0), [(1, 2)]),
              resumed.keys(run_shard, ("scenario", 1.0), [(1, 3)]),
              resumed.keys(merge, ("scenario", 1.0), [(1, 2)])]  # fmt: skip
    assert all(other != [key] for other in others)  # another threshold, other seeds, another function
    (tmp_path / "shards" / f"{key}.pkl").write_bytes(b"cut")  # cut short (written whole by put: never so)
    assert resumed.get(key) == (False, None)
    resumed.clear()
    assert not (tmp_path / "shards").exists()
    done = subprocess.run([sys.executable, "-m", "fdi.cli", "mc", str(PAPER), "--runs", "16", "--resume"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "--resume: goes on from a cluster run's shards; add --workers N" in done.stderr


def test_without_the_extra_the_flags_say_what_to_install_and_nothing_else_imports_dask(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)
    with pytest.raises(UserError, match=r"--workers needs dask.distributed.*pip install 'fdi-fleet\[cluster\]'"):
        Cluster(ClusterSpec(workers=2))
    code = (
        "import sys; from fdi.cli import main; "
        f"assert main(['mc', {str(PAPER)!r}, '--runs', '16', '--no-faults']) == 0; "
        "assert 'distributed' not in sys.modules and 'dask' not in sys.modules"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]


# --------------------------------------------------------------------------- real clusters


@pytest.fixture(scope="module")
def in_process() -> dict[str, Any]:
    return mc()


@pytest.mark.multiprocess
@needs_dask
def test_mc_on_two_local_workers_prints_the_same_json(in_process: dict[str, Any]) -> None:
    lines: list[str] = []
    assert mc("--workers", "2", watch=lines.append) == in_process
    said = "".join(lines)
    assert "2 local workers: 2 workers, dashboard http://127.0.0.1:" in said
    assert "400 of 400 runs simulated and judged (8.3 robot-hours)" in said  # 400 runs x 3 robots x 25 s


@pytest.mark.multiprocess
@needs_dask
def test_an_interrupted_mc_on_a_cluster_resumes_from_its_finished_shards(
    in_process: dict[str, Any], tmp_path: Path
) -> None:
    """Ctrl-C after the first shard; ``--resume`` runs the others only, and prints the same JSON.

    One worker (two shards of 200 runs, one after the other), so that the real-time tests
    that the suite runs beside this one keep a core.
    """
    folder = tmp_path / "mc"
    code, total = _interrupt_after_the_first_shard(folder)
    assert code == 130
    kept = len(list((folder / "shards").glob("*.pkl")))
    assert 1 <= kept < total, (kept, total)
    lines: list[str] = []
    assert mc("--workers", "1", "-o", str(folder), "--resume", watch=lines.append) == in_process
    assert f"resuming batch: {kept} of {total} shards finished before ({folder / 'shards'})" in "".join(lines)
    assert not (folder / "shards").exists()  # the result printed, its shards are forgotten


def _interrupt_after_the_first_shard(folder: Path) -> tuple[int, int]:
    """``fdi mc --workers 1 -o FOLDER``, sent SIGINT (as Ctrl-C) when its first shard is done: its exit code and
    how many shards it had."""
    argv = [sys.executable, "-m", "fdi.cli", "mc", str(PAPER), "--no-faults", "--runs", "400", "--json",
            "--workers", "1", "-o", str(folder)]  # fmt: skip
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=ctrl_c_as_on_a_terminal)  # fmt: skip
    total = 0
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            if found := re.search(r"shard 1 of (\d+):", line):
                total = int(found[1])
                os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C does, to the command and its local cluster
                break
        proc.stderr.read()
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc.returncode, total


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def dask_cluster() -> Iterator[tuple[str, list[subprocess.Popen[bytes]]]]:
    """A scheduler and two workers, started with dask's own commands on loopback; ended with their groups."""
    if not HAS_DASK:
        pytest.skip("dask.distributed is not installed: pip install 'fdi-fleet[cluster]'")
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    scheduler = [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                 "--dashboard-address", "127.0.0.1:0"]  # fmt: skip
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "start_new_session": True}
    procs = [subprocess.Popen(scheduler, **quiet)]  # type: ignore[call-overload]
    try:
        for _ in range(2):
            worker = [str(BIN / "dask"), "worker", address, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard"]
            procs.append(subprocess.Popen(worker, **quiet))  # type: ignore[call-overload]
        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=60)
        yield address, procs
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def worker_pids(address: str) -> list[int]:
    from distributed import Client

    with Client(address, timeout="20s") as client:
        return sorted(int(pid) for pid in client.run(os.getpid).values())  # each worker process's own


@pytest.mark.multiprocess
def test_mc_on_a_scheduler_and_two_workers_prints_the_same_json_with_one_killed(
    in_process: dict[str, Any], dask_cluster: tuple[str, list[subprocess.Popen[bytes]]]
) -> None:
    address, _ = dask_cluster
    victim = worker_pids(address)[0]
    killed = threading.Event()

    def kill_on_first_shard(line: str) -> None:
        if "runs simulated and judged" in line and not killed.is_set():
            os.kill(victim, signal.SIGKILL)  # a worker process, by its pid, while shards are still to come
            killed.set()

    started = time.monotonic()
    assert mc("--scheduler", address, watch=kill_on_first_shard) == in_process
    assert killed.is_set(), "the run ended before a worker could be killed"
    assert time.monotonic() - started < 240
    # A real deployment needs a worker that holds the deploy resource, and one such per machine.
    from fdi.experiments.cluster import _hold_deploy_resource

    with Cluster(ClusterSpec(scheduler=address)) as cluster:
        cluster.client.wait_for_workers(2, timeout=60)  # the killed one's nanny started it again
        with pytest.raises(UserError, match="no worker may run a deployment: start one worker per machine"):
            cluster.one_deployment_per_host()
        cluster.client.run(_hold_deploy_resource)  # both workers of this one machine
        with pytest.raises(
            UserError, match=r"2 workers on 127\.0\.0\.1 hold fdi-deploy: their deployments would share"
        ):
            cluster.one_deployment_per_host()


def json_of(*args: str) -> dict[str, Any]:
    done = subprocess.run([sys.executable, "-m", "fdi.cli", *args, "--json"], cwd=ROOT, capture_output=True,
                          text=True, timeout=300, start_new_session=True)  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    result: dict[str, Any] = json.loads(done.stdout)
    return result


@pytest.mark.multiprocess
@needs_dask
def test_compare_and_campaign_on_two_local_workers_give_the_same_tables(tmp_path: Path) -> None:
    from fdi import api
    from fdi.base.loader import load

    short = load(PAPER).replace({"faults[0].start": 6.0}, duration=10.0)  # compare's 9 batches, each a third as long
    here = api.compare(short, 50, 10, offsets=(0.05, 0.1)).to_dict()
    assert here["detectors"]["isum"]["false_alarms"] == 0 and here["roc"] and here["offsets"] == [0.05, 0.1]
    assert api.compare(short, 50, 10, cluster=ClusterSpec(workers=2), offsets=(0.05, 0.1)).to_dict() == here
    campaign = ["campaign", "--topologies", "chain", "--kinds", "offset", "--seeds", "1", "-o"]
    tables = json_of(*campaign, str(tmp_path / "k1"))
    assert [c["coupling"] for c in tables["cases"]] == ["sensed", "communicated"]
    assert json_of(*campaign, str(tmp_path / "k2"), "--workers", "2") == tables


@pytest.mark.multiprocess
@needs_dask
def test_a_sim_sweep_on_two_local_workers_gives_the_same_rows(tmp_path: Path) -> None:
    from .helpers import scenario_file

    short = scenario_file(tmp_path / "short.toml", {"faults[0].start": 6.0}, duration=10.0)
    sweep = ["sweep", str(short), "--backend", "sim", "--delays", "0,100", "--seeds", "2", "-o"]
    here = json_of(*sweep, str(tmp_path / "s1"))
    assert len(here["rows"]) == 2 * 2 * 3  # (delay, seed, robot)
    assert json_of(*sweep, str(tmp_path / "s2"), "--workers", "2") == here


#: A deploy sweep's row fields that are timings of its run (and where it ran), not its verdicts.
DEPLOY_TIMINGS = ("detection_delay_s", "measured_latency_ms", "tracking_rmse_m", "host")


@pytest.mark.multiprocess
@needs_dask
def test_a_deploy_sweep_on_two_local_workers_gives_the_same_rows_one_deployment_at_a_time(tmp_path: Path) -> None:
    """Two workers on one machine: the deploy resource on one of them, so the two deployments do not overlap."""
    from .helpers import scenario_file

    short = scenario_file(tmp_path / "short.toml", {"faults[0].start": 6.0}, duration=10.0)
    sweep = ["sweep", str(short), "--delays", "0,100", "--seeds", "1", "--speed", "2", "-o"]
    here = json_of(*sweep, str(tmp_path / "here"))["rows"]
    there = json_of(*sweep, str(tmp_path / "there"), "--workers", "2")["rows"]
    assert len(there) == 2 * 3 and [r["robot"] for r in there] == [r["robot"] for r in here]
    assert [{k: v for k, v in r.items() if k not in DEPLOY_TIMINGS} for r in there] == [
        {k: v for k, v in r.items() if k not in DEPLOY_TIMINGS} for r in here
    ]
    assert all(r["isolated"] == ["m"] and r["host"] == socket.gethostname() for r in here + there)
    assert all(r["measured_latency_ms"] is not None for r in there if r["robot"] == "s1")  # from the worker's run
    starts = sorted(json.loads(f.read_text())["t0"] for f in (tmp_path / "there" / "runs").glob("*-*/summary.json"))
    assert len(starts) == 2 and starts[1] - starts[0] >= 10.0 / 2, starts  # the second began after the first's end


@pytest.mark.slow
@pytest.mark.one_core
@pytest.mark.multiprocess
@needs_dask
def test_a_report_on_a_local_cluster_writes_the_figures_of_the_runs_here(tmp_path: Path) -> None:
    """The report's sweep, batches and campaign on the cluster: its raw results equal each experiment run here.

    One worker (the figures do not depend on how many: the tests above), so that the
    real-time tests that the suite runs beside this one keep a core.
    """
    from dataclasses import replace

    from fdi import api
    from fdi.base.loader import load
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.campaign import CampaignSpec, run_campaign
    from fdi.experiments.mc import calibrate_batch, run_batch
    from fdi.experiments.report import ReportSpec

    from .helpers import scenario_file

    base = scenario_file(tmp_path / "paper10.toml", {"faults[0].start": 6.0}, duration=10.0)
    index = api.report(base, tmp_path / "report", "tiny", cluster=ClusterSpec(workers=1))
    assert "shards on 1 local worker." in index.read_text()
    spec, scenario = ReportSpec(base, tmp_path / "report", "tiny"), load(base)
    thresholds = calibrate_batch(scenario, calibration_seeds(scenario))
    mc_json = json.loads((index.parent / "mc.json").read_text())
    for name, sc, runs in (
        ("fault_free", scenario.without_faults(), spec.mc_runs),
        ("faulty", scenario, spec.mc_faulty_runs),
    ):
        here = run_batch(sc, thresholds, runs, scalar=1.0).as_dict()
        assert {k: v for k, v in mc_json[name].items() if k not in TIMINGS} == {
            k: v for k, v in here.items() if k not in TIMINGS
        }, name
    topologies, kinds, seeds = spec.campaign
    assert kinds is not None
    camp = run_campaign(replace(CampaignSpec(scenario, topologies=topologies, seeds=seeds), kinds=kinds))
    assert json.loads((index.parent / "campaign.json").read_text()) == json.loads(json.dumps(camp))


def _slow_square(common: int, x: int) -> int:
    time.sleep(0.5)
    return common + x * x


@pytest.mark.one_core
@pytest.mark.multiprocess
@needs_dask
def test_shards_whose_inputs_died_with_the_only_worker_are_sent_again(capfd: pytest.CaptureFixture[str]) -> None:
    """The one local worker killed mid-map takes the scattered inputs with it; its nanny starts it again, and the
    shards that were waiting are sent again with a new copy: every result comes back."""
    with Cluster(ClusterSpec(workers=1)) as cluster:
        (victim,) = cluster.client.run(os.getpid).values()
        killed = threading.Event()

        def kill_after_the_first(i: int, result: int) -> None:
            if not killed.is_set():
                os.kill(victim, signal.SIGKILL)  # the worker process, by its pid, while shards are still to come
                killed.set()

        got = cluster.map(_slow_square, list(range(6)), (100,), on_done=kill_after_the_first, name="square")
    assert killed.is_set()
    assert got == [100 + x * x for x in range(6)]
    assert "square shards lost their inputs with a worker: sent again" in capfd.readouterr().err
