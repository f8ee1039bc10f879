"""What this machine allows a 100 Hz process, whoever writes it.

Three measurements, none of them of fdi's own processes:

1. N bare Python processes sleeping to common 10 ms deadlines: how many of
   their ticks start more than a tick late (the floor of ``late_ticks``);
2. one process spinning on the clock: gaps over 5 ms (the vCPU descheduled);
3. one robot core step run back to back, and after 1 ms and 10 ms of sleep: the
   CPU it costs when the caches and the vCPU have gone cold.

    .venv/bin/python benchmarks/machine.py [--loops 1,10,20,50] [--seconds 15]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from fdi.bench.fleet import bare_loops

ROOT = Path(__file__).resolve().parent.parent


def spin_gaps(seconds: float) -> list[float]:
    """Gaps (ms) over 5 ms between two readings of the clock by a process that never sleeps."""
    end = time.time() + seconds
    last = time.time()
    gaps = []
    while (now := time.time()) < end:
        if now - last > 0.005:
            gaps.append((now - last) * 1e3)
        last = now
    return gaps


def cold_step_us(n: int = 500) -> dict[float, float]:
    """CPU (us) of one core step after ``gap`` seconds of sleep, for gaps 0, 1 ms, 10 ms."""
    from fdi.agents.params import robot_params
    from fdi.agents.robot import RobotCore
    from fdi.base.loader import load

    sc = load(ROOT / "scenarios" / "paper.toml")
    core = RobotCore(robot_params(sc)[0], 1)
    out = {}
    k = 0
    for gap in (0.0, 0.001, 0.01):
        total = 0
        for _ in range(n):
            if gap:
                time.sleep(gap)
            t0 = time.thread_time_ns()
            core.step(k % sc.steps, {})
            total += time.thread_time_ns() - t0
            k += 1
        out[gap] = total / n / 1e3
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--loops", default="1,10,20,50", help="numbers of bare loops, comma-separated")
    ap.add_argument("--seconds", type=float, default=15.0, help="length of each measurement")
    args = ap.parse_args()
    ticks = int(args.seconds / 0.01)
    for n in (int(v) for v in args.loops.split(",")):
        print(f"{n:3} bare loops at 100 Hz: {bare_loops(n, ticks):5.1f} % of ticks late (> 10 ms)", flush=True)
    gaps = spin_gaps(min(args.seconds, 10.0))
    worst = ", ".join(f"{g:.0f}" for g in sorted(gaps)[-5:])
    print(f"a spinning process: {len(gaps)} gaps over 5 ms in {min(args.seconds, 10.0):g} s, the worst {worst} ms")
    for gap, us in cold_step_us().items():
        print(f"one core step after {gap * 1e3:4.0f} ms of sleep: {us:6.1f} us of CPU")


if __name__ == "__main__":
    main()
