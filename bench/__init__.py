"""fdi bench: speed, cost and scale, each figure against a baseline measured in the same run.

    fdi bench [--quick] [--json] [--only NAME,...] [-o FILE]

Prints a table and writes bench-results.json (in the current folder, or -o); with --json it prints the same
object: {name: {"figure", "baseline", "ratio", "unit", "command", "baseline_is",
"detail"}}. ``ratio`` is figure / baseline. Figures:

- step_us: one robot core step (EKF, controller, residuals) against a bare
  filterpy ExtendedKalmanFilter predict + update on the same model (stock
  filterpy, scipy's inv, in a fresh process);
- latency_p50_ms, latency_p99_ms: robot -> diagnoser through the project (a paper
  run) against a raw zenoh-python publisher/subscriber pair through a router, same
  payload size;
- isolation_latency_p50_ms, isolation_latency_p99_ms: from a faulty step's due time to
  its ``isolated`` event leaving the diagnoser (the paper's chain, its robots faulty in
  turn), against the transport's own robot -> diagnoser latency in the same runs;
- scale_star, scale_chain: the largest star / chain that runs in real time at
  100 Hz with no event, no lost message and a diagnoser that kept up, found by
  stepping N, one process per robot; baseline: the bare zenoh clients at 100 Hz
  the machine's cores would hold (from the skeleton's measured CPU). ``detail``
  holds CPU and RSS per process, the late ticks at each N, and the target;
- scale_star_hosts, scale_chain_hosts: the same with robot hosts of 250 robots,
  against the largest clean fleet at one process per robot of this run (up to
  2,000 robots; --quick: hosts of 100, up to 500);
- robot_cpu_pct_hosts: CPU per robot in a host (the hosts' CPU over the robots, at
  the largest star tried), against a robot's CPU at one process per robot;
- start_s: how long a 1,000-robot star in hosts of 250 takes to be ready (started with
  ``fdi up -d``, stopped once ready; each process's CPU seconds by then in ``detail``),
  against the start-up of the smallest star in hosts of the scale runs;
- late_ticks_pct_star: late ticks of that largest star against N bare Python
  loops sleeping to the same 10 ms deadlines, at the same time of the run (its
  target, 0.1 %, is in ``detail``: targets are never baselines);
- diagnoser_msgs_per_s: residuals per second the diagnoser (decode + core) takes,
  against msgpack's bare unpacking of the same batches;
- diagnoser_judge_per_s: residuals per second the diagnoser's core judges of a
  100-robot star (a quiet fleet step at once over arrays, ``fdi.diagnoser.fleet``),
  against its scalar path on the same residuals (the verdicts must be the same);
  ``detail.per_shard_per_s``: each of two diagnoser shards' cores on its part;
- recorder_msgs_per_s: batches per second the MCAP writer writes (all read back),
  against a bare file write of the same bytes;
- sim_robot_steps_per_s: the in-process simulator against the robot cores alone.

--quick (under 5 minutes here) shortens every run; the figures are the same kind.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fdi.bench.common import say
from fdi.bench.core import bench_diagnoser_recorder, bench_fleet_judge, bench_identify, bench_sim, bench_step
from fdi.bench.fleet import bench_isolation, bench_latency, bench_scale, bench_scale_hosts
from fdi.errors import UserError

__all__ = ["BENCHES", "RESULTS", "measure", "run", "table"]

#: Where the results go unless ``-o`` says otherwise: the current folder.
RESULTS = Path("bench-results.json")

BENCHES: dict[str, Callable[[bool], dict[str, Any]]] = {
    "step_us": bench_step,
    "sim_robot_steps_per_s": bench_sim,
    "diagnoser_msgs_per_s": bench_diagnoser_recorder,
    "diagnoser_judge_per_s": bench_fleet_judge,
    "diagnoser_identify_per_s": bench_identify,
    "recorder_msgs_per_s": bench_diagnoser_recorder,
    "latency": bench_latency,
    "isolation_latency": bench_isolation,
    "scale_star": bench_scale,
    "scale_chain": bench_scale,
    "scale_star_hosts": bench_scale_hosts,
    "scale_chain_hosts": bench_scale_hosts,
    "robot_cpu_pct_hosts": bench_scale_hosts,
    "start_s": bench_scale_hosts,
}


def run(quick: bool, only: list[str] | None = None) -> dict[str, Any]:
    """Measure every figure (or those ``only`` names); each against its same-run baseline."""
    if only and (bad := [o for o in only if o not in BENCHES]):
        raise UserError(f"only: unknown {', '.join(bad)}; expected {', '.join(BENCHES)}")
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


def measure(quick: bool, only: list[str] | None, output: Path = RESULTS) -> tuple[dict[str, Any], dict[str, Any]]:
    """:func:`run`, and the results written to ``output`` with the run's facts (``_run``); both returned."""
    t0 = time.time()
    results = run(quick, only)
    meta = {
        "quick": quick,
        "seconds": round(time.time() - t0, 1),
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
        "when": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    output.write_text(json.dumps(results | {"_run": meta}, indent=2) + "\n")
    return results, meta


def table(results: dict[str, Any]) -> str:
    """The figures as a table: value, baseline, ratio, unit and what the baseline is."""
    lines = [f"{'figure':24} {'value':>12} {'baseline':>12} {'ratio':>8}  unit / baseline"]
    for name, r in results.items():
        ratio = f"{r['ratio']:.3g}" if r["ratio"] is not None else "-"
        value, base = f"{r['figure']:>12.4g}", f"{r['baseline']:>12.4g}"
        lines.append(f"{name:24} {value} {base} {ratio:>8}  {r['unit']} / {r['baseline_is']}")
    return "\n".join(lines)
