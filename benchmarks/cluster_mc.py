"""What a local dask cluster gains on ``fdi mc``: the same batch in this process and on N workers, in one run.

Calibrates once, then runs ``--runs`` fault-free runs of the paper scenario in-process
and with ``--workers N`` (``fdi.api.mc``), and prints both wall times, their ratio, the
figures of both (which must be equal, to the bit) and the time a worker killed by its
pid costs (``--kill``: the same batch again, one worker SIGKILLed after its first shard).

    .venv/bin/python benchmarks/cluster_mc.py [--runs 4800] [--workers 2] [--kill]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import time
from typing import Any

from fdi import api
from fdi.base.loader import load
from fdi.diagnoser.calibration import calibration_seeds
from fdi.experiments.cluster import ClusterSpec
from fdi.experiments.mc import calibrate_batch

TIMINGS = ("wall_s", "robot_steps_per_s", "scalar_robot_steps_per_s", "speedup")


def figures(result: Any) -> dict[str, Any]:
    return {k: v for k, v in result.to_dict().items() if k not in TIMINGS}


def timed(*args: Any, **kw: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    result = api.mc(*args, **kw)
    return result, time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=4800, help="runs (default 4800: 100 robot-hours)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--kill", action="store_true", help="also: one worker killed after the first shard")
    args = p.parse_args()
    scenario = load("paper").without_faults()
    thresholds = calibrate_batch(scenario, calibration_seeds(scenario))
    here, here_s = timed(scenario, args.runs, thresholds=thresholds)
    spread, spread_s = timed(scenario, args.runs, thresholds=thresholds, cluster=ClusterSpec(workers=args.workers))
    out: dict[str, Any] = {
        "runs": args.runs, "robot_hours": here.to_dict()["robot_hours"], "in_process_s": round(here_s, 2),
        f"workers_{args.workers}_s": round(spread_s, 2), "ratio": round(here_s / spread_s, 2),
        "false_alarms": [here.to_dict()["false_alarms"], spread.to_dict()["false_alarms"]],
        "same_figures": figures(here) == figures(spread),
    }  # fmt: skip
    if args.kill:
        killed: list[float] = []

        def kill_first(done: int, total: int, what: str) -> None:
            if not killed and done < total:
                from distributed import get_client

                pids = get_client().run(os.getpid)
                os.kill(sorted(pids.values())[0], signal.SIGKILL)
                killed.append(time.perf_counter())

        hurt, hurt_s = timed(scenario, args.runs, thresholds=thresholds, on_progress=kill_first,
                             cluster=ClusterSpec(workers=args.workers))  # fmt: skip
        out |= {"killed_s": round(hurt_s, 2), "killed_cost_s": round(hurt_s - spread_s, 2),
                "killed_same_figures": figures(hurt) == figures(here), "killed": bool(killed)}  # fmt: skip
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
