"""One point of ``fdi sweep``: a run of the scenario at one delay and seed, and its rows (one per robot).

A point runs in the simulator (:func:`sim_point`) or as a real deployment, ``fdi up
--json`` as a child process (:func:`deploy_point`), here or as a dask cluster's shard
(:func:`sim_shard`, :func:`deploy_shard`: the scenario and thresholds travel with it).
Its rows hold the verdicts, the measured latency on the swept edges, the tracking error
and, for a deployment, the host it ran on.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fdi.agents.params import robot_params
from fdi.base.scenario import Scenario
from fdi.base.trace import Trace

if TYPE_CHECKING:
    from fdi.diagnoser.thresholds import Thresholds

__all__ = [
    "ROW_FIELDS", "deploy_point", "deploy_shard", "rows_of", "sim_point", "sim_point_on", "sim_shard", "tracking_rmse",
]  # fmt: skip

#: The fields of a row, one per (delay, seed, robot), in the CSV's column order.
ROW_FIELDS = (
    "delay_ms", "seed", "robot", "detection_delay_s", "isolated", "correct", "false_alarms",
    "measured_latency_ms", "tracking_rmse_m", "backend", "host",
)  # fmt: skip


def tracking_rmse(scenario: Scenario, trace: Trace) -> dict[str, float | None]:
    """Per robot: RMS distance (m) of its body from its place on the path, after the warm-up."""
    out: dict[str, float | None] = {}
    warmup = scenario.diagnoser.warmup
    for p in robot_params(scenario):
        rt = trace.robots.get(p.id)
        if rt is None or not rt.truth:
            out[p.id] = None
            continue
        t, x = rt.t(), rt.x()
        keep = t >= warmup
        if not keep.any():
            out[p.id] = None
            continue
        offset = np.array(p.offset, dtype=float)
        nominal = np.array([p.path.nominal_state(float(ti), offset)[:2] for ti in t[keep]])
        out[p.id] = round(float(np.sqrt(np.mean(np.sum((x[keep, :2] - nominal) ** 2, axis=1)))), 6)
    return out


def rows_of(
    scenario: Scenario,
    delay_ms: float,
    seed: int,
    summary: dict[str, Any],
    tracking: dict[str, float | None],
    backend: str,
    swept_edges: Iterable[tuple[str, str]],
    host: str | None = None,
) -> list[dict[str, Any]]:
    """One row per robot of one finished point (``host``: the machine a deployment ran on)."""
    truth = sorted({f["robot"] for f in summary.get("faults", [])})
    isolated = list(summary.get("isolated", []))
    edges = list(swept_edges)
    rows = []
    for r in scenario.ids:
        latency = None
        stats = [summary.get("latency_ms", {}).get(f"{src}->{dst}", {}) for src, dst in edges if dst == r]
        p50s = [st["p50"] for st in stats if st.get("n")]
        if p50s:
            latency = round(max(p50s), 4)
        rows.append(
            {
                "delay_ms": delay_ms,
                "seed": seed,
                "robot": r,
                "detection_delay_s": summary.get("detection_delay_s", {}).get(r),
                "isolated": isolated,
                "correct": isolated == truth,
                "false_alarms": sum(1 for a in summary.get("false_alarms", []) if a.get("robot") == r),
                "measured_latency_ms": latency,
                "tracking_rmse_m": tracking.get(r),
                "backend": backend,
                "host": host,
            }
        )
    return rows


# --------------------------------------------------------------------------- backends


def sim_point(args: tuple[Scenario, Path, float, int, tuple[tuple[str, str], ...]]) -> dict[str, Any]:
    """One point in the simulator, its thresholds read from their file (a forked process's job)."""
    from fdi.diagnoser.thresholds import load

    scenario, thresholds, delay_ms, seed, edges = args
    return sim_point_on(scenario, load(thresholds, robots=scenario.ids), delay_ms, edges, seed)


def sim_point_on(
    scenario: Scenario, thresholds: Thresholds, delay_ms: float, edges: tuple[tuple[str, str], ...], seed: int
) -> dict[str, Any]:
    """:func:`sim_point` as a cluster's shard: the thresholds themselves travel, not their file's path."""
    from fdi.agents.sim import simulate
    from fdi.diagnoser.pipeline import diagnose

    sc = scenario.with_seed(seed)
    trace = simulate(sc)
    _, summary = diagnose(sc, trace.residuals_in_order(), thresholds)
    rows = rows_of(sc, delay_ms, seed, summary, tracking_rmse(sc, trace), "sim", edges)
    return {"delay_ms": delay_ms, "seed": seed, "rows": rows}


def deploy_point(
    scenario: Scenario,
    delay_ms: float,
    seed: int,
    thresholds: Path,
    edges: tuple[tuple[str, str], ...],
    speed: float,
    out: Path,
) -> dict[str, Any]:
    """One real deployment (``fdi up --json`` as a child) of the point, its rows from its summary and recording."""
    from fdi.deploy.child import up_child
    from fdi.recorder.reader import read_recording

    points = out / "scenarios"
    points.mkdir(parents=True, exist_ok=True)
    toml = points / f"delay-{delay_ms:g}ms.toml"
    _write_once(toml, scenario.to_toml())
    args = ["--seed", str(seed), "--thresholds", str(thresholds), "--no-plots", "--speed", f"{speed:g}",
            "--runs-dir", str(out / "runs")]  # fmt: skip
    limit = scenario.duration / speed + 180
    summary = up_child(toml, args, limit, f"delay {delay_ms:g} ms, seed {seed}")
    sc = scenario.with_seed(seed)
    tracking = tracking_rmse(sc, read_recording(Path(summary["run_dir"]) / "recording.mcap").trace)
    rows = rows_of(sc, delay_ms, seed, summary, tracking, "deploy", edges, socket.gethostname())
    return {"delay_ms": delay_ms, "seed": seed, "rows": rows, "run_dir": summary["run_dir"],
            "complete": summary.get("complete")}  # fmt: skip


#: A deployment shard: the point's scenario and thresholds, delay, seed, swept edges, speed, output folder.
DeployShard = tuple[Scenario, "Thresholds", float, int, tuple[tuple[str, str], ...], float, str]


def deploy_shard(item: DeployShard) -> dict[str, Any]:
    """:func:`deploy_point` as a cluster's shard, on the machine of the worker that holds the deploy resource.

    The scenario and its thresholds travel with it and are written under the same
    output path on that machine, where the run's folder stays.
    """
    scenario, thresholds, delay_ms, seed, edges, speed, out = item
    folder = Path(out) / "thresholds"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"delay-{delay_ms:g}ms.json"
    _write_once(path, thresholds.to_text())
    return deploy_point(scenario, delay_ms, seed, path, edges, speed, Path(out))


def _write_once(path: Path, text: str) -> None:
    """``path`` holds ``text`` (written whole, by whichever process comes first)."""
    if path.exists() and path.read_text() == text:
        return
    part = path.with_suffix(f".part-{os.getpid()}")
    part.write_text(text)
    os.replace(part, path)


def sim_shard(item: tuple[Scenario, Thresholds, float, int, tuple[tuple[str, str], ...]]) -> dict[str, Any]:
    """:func:`sim_point_on` as a cluster's shard that carries its own delay's scenario and thresholds."""
    scenario, thresholds, delay_ms, seed, edges = item
    return sim_point_on(scenario, thresholds, delay_ms, edges, seed)
