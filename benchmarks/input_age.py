"""How stale neighbour data moves the residuals, and whether a predictor earns its place.

The in-process simulator replays patterns of late *arrival* on every robot -> robot
link (fault-free paper scenario, thresholds from seeds 1000..1004): a message that
has not arrived by the step that may use it is not there, so the robot holds an
older one and counts it stale, exactly as a realtime robot does:

- sustained: every message arrives ``n`` steps late;
- hiccups: a random fraction of messages arrives ``n`` steps late;
- stalls: the master goes quiet for ``n`` steps at t = 10 s, then its backlog arrives
  at once (what its followers see when its process is stopped, then resumed).

For each it prints the largest CUSUM statistic of the reference residuals (an alarm
at ``cusum_h``, 80 by default), the largest |z|, and whether the diagnoser declares a robot ``late``: a
staleness that moves the residuals should be late (not judged), one that does not
should pass unremarked. With ``--predictor`` it repeats every case with a prototype
networked-control predictor that extrapolates each stale neighbour from its own
step to ``k - 1`` with the unicycle model and the input it published.

    .venv/bin/python benchmarks/input_age.py [--seeds 3] [--predictor]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fdi.agents.sim
from fdi.agents.inbox import Held, Inbox
from fdi.agents.robot import NeighbourMsg
from fdi.base.loader import load
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.diagnoser.channels import REFERENCE
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.detectors import RobotDetector
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Thresholds
from fdi.plants import unicycle
from fdi.protocol.messages import Truth

Pattern = Callable[[int], int]  # sender's step -> extra steps late


class LateInbox(Inbox):
    """An inbox whose messages arrive ``pattern(j)`` steps after the step they were due at."""

    pattern: Pattern = staticmethod(lambda j: 0)

    def __init__(self, link: fdi.agents.sim.Link, te: float) -> None:
        super().__init__(link, te)
        self._in_flight: list[tuple[int, Truth]] = []

    def offer(self, msg: NeighbourMsg, sent: float = 0.0) -> float | None:
        self._in_flight.append((msg.k + 1 + self.pattern(msg.k), msg))  # type: ignore[arg-type]
        return 0.0

    def at(self, k: int) -> Held | None:
        while self._in_flight and self._in_flight[0][0] <= k:
            super().offer(self._in_flight.pop(0)[1])
        return super().at(k)


class PredictingInbox(LateInbox):
    """Prototype predictor, for this measurement only: extrapolate a stale neighbour to ``k - 1``."""

    def at(self, k: int) -> Held | None:
        held = super().at(k)
        if held is None or not isinstance(held.msg, Truth) or held.msg.k >= k - 1:
            return held
        x, u = np.array(held.msg.x), np.array(held.msg.u)
        for _ in range(k - 1 - held.msg.k):
            x = unicycle.f(0.0, x, u, self.te)
        vec = (float(x[0]), float(x[1]), float(x[2]), float(x[3]))
        return replace(held, msg=replace(held.msg, x=vec))


def measure(scenario: Scenario, th: Thresholds, seed: int) -> tuple[float, float, bool]:
    """Largest reference CUSUM statistic and |z| over the fleet, and whether anyone was declared late."""
    trace = fdi.agents.sim.simulate(scenario, seed=seed)
    g_max = z_max = 0.0
    for r in scenario.ids:
        det = RobotDetector(r, th, scenario.diagnoser)
        for m in trace.robots[r].residual:
            if m.t < scenario.diagnoser.warmup:
                continue
            z_max = max(z_max, det.reference_z(m))
            g_max = max(g_max, max(s.statistic for s in det.update(m) if s.channel in REFERENCE))
    d = Diagnoser(SignatureTable.from_inputs(scenario.ids, scenario.inputs), th, scenario.diagnoser)
    for m in trace.residuals_in_order():
        d.push(m)
    d.finish()
    return g_max, z_max, any(e.kind == "late" for e in d.events)


def cases(rng: np.random.Generator) -> dict[str, Pattern]:
    def stall(n: int) -> Pattern:
        return lambda j: 1000 + n - j if 1000 <= j < 1000 + n else 0

    def hiccup(p: float, n: int) -> Pattern:
        draws = rng.random(3000) < p
        return lambda j: n if draws[j % 3000] else 0

    out: dict[str, Pattern] = {"none (as calibrated)": lambda j: 0}
    for n in (1, 2, 3, 5):
        out[f"sustained +{n}"] = lambda j, n=n: n  # type: ignore[misc]
    out["hiccups 1 % x 5"] = hiccup(0.01, 5)
    out["hiccups 0.5 % x 10"] = hiccup(0.005, 10)
    for n in (10, 30, 50, 100):
        out[f"stall {n} steps"] = stall(n)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="scenarios/paper.toml")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--predictor", action="store_true", help="repeat every case with the prototype predictor")
    args = ap.parse_args()
    scenario = load(args.scenario).without_faults()
    started = time.perf_counter()
    th = calibrate_scenario(scenario)
    seeds = range(1, args.seeds + 1)
    variants = [("hold", LateInbox), ("predictor", PredictingInbox)] if args.predictor else [("hold", LateInbox)]
    print(f"{scenario.name}, fault-free, seeds {list(seeds)}; CUSUM alarm at {scenario.diagnoser.cusum_h:g}\n")
    print(f"{'staleness':<22}" + "".join(f"{name + ': g max':>18}{'|z| max':>9}{'late':>6}" for name, _ in variants))
    original = fdi.agents.sim.Inbox
    try:
        for label, pattern in cases(np.random.default_rng(0)).items():
            line = f"{label:<22}"
            for _, inbox in variants:
                inbox.pattern = staticmethod(pattern)  # type: ignore[assignment]
                fdi.agents.sim.Inbox = inbox  # type: ignore[misc]
                got = [measure(scenario, th, s) for s in seeds]
                line += f"{max(g for g, _, _ in got):>18.1f}{max(z for _, z, _ in got):>9.1f}"
                line += f"{sum(late for _, _, late in got):>4}/{len(got)}"
            print(line, flush=True)
    finally:
        fdi.agents.sim.Inbox = original  # type: ignore[misc]
    print(f"\n({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
