"""Why the ``isum`` detector works: the innovations' correlation, their window sums, and the statistic's margin.

On fault-free batch runs of the paper scenario (after the warm-up) it prints the
per-sample innovation sigma, its lag-1 autocorrelation, the sigma of a sum of
``isum_window`` innovations beside what white innovations would give, and the
largest ``isum`` CUSUM statistic any robot reached (against ``isum_h``). Then, on runs
with a 0.1 m x offset on m at t = 15 s, the mean rise of m's x sum over the first
10 samples of the fault, in metres and in the sum's sigma. The bands are the
calibrated ones, as the diagnoser uses them.

    .venv/bin/python benchmarks/innovation_sums.py [--runs 400]
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from fdi.agents.batch import Batch
from fdi.base.fault import Fault
from fdi.base.loader import load
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import calibrate_batch, calibration_seeds
from fdi.diagnoser.channels import ISUM, WindowSums

ROOT = Path(__file__).resolve().parent.parent


def innovations(scenario: Scenario, seeds: list[int]) -> np.ndarray:
    """Every robot's innovations after the warm-up: (steps, runs, robots, 2)."""
    batch = Batch(scenario, seeds)
    out = []
    for k in range(scenario.steps):
        step = batch.step()
        if k * scenario.te >= scenario.diagnoser.warmup:
            out.append(np.stack([step[r][1] for r in scenario.ids], axis=1))
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=400)
    args = ap.parse_args()
    paper = load(ROOT / "scenarios" / "paper.toml")
    d = paper.diagnoser
    window = d.isum_window
    th = calibrate_batch(paper, calibration_seeds(paper))
    clean = innovations(paper.without_faults(), list(range(20_000, 20_000 + args.runs)))
    sigma = float(clean.std())
    x = clean - clean.mean(axis=0)
    lag1 = float((x[1:] * x[:-1]).mean() / x.var())
    sums = WindowSums(clean.shape[1:], window)
    mean = np.array([[th.band(r, c).mean for c in ISUM] for r in paper.ids])
    std = np.array([[th.band(r, c).std for c in ISUM] for r in paper.ids])
    up = np.zeros(clean.shape[1:])
    down = np.zeros(clean.shape[1:])
    largest, totals = 0.0, []
    for row in clean:
        total = sums.push(row)
        if not sums.full:
            continue
        totals.append(total)
        z = (total - mean) / std
        up = np.maximum(0.0, np.minimum(up + z - d.isum_nu, 2.0 * d.isum_h))
        down = np.maximum(0.0, np.minimum(down - z - d.isum_nu, 2.0 * d.isum_h))
        largest = max(largest, float(up.max()), float(down.max()))
    sum_sigma = float(np.array(totals).std())
    hours = args.runs * len(paper.ids) * (paper.duration - d.warmup) / 3600.0
    print(f"fault-free: {args.runs} runs ({hours:.1f} robot-hours), seeds 20000-{20_000 + args.runs - 1}")
    print(f"  innovation sigma {sigma:.4f} m, lag-1 autocorrelation {lag1:+.3f}")
    print(f"  sum of {window}: sigma {sum_sigma:.4f} m (white innovations: {sigma * math.sqrt(window):.4f} m)")
    print(f"  largest isum CUSUM statistic {largest:.1f} (alarm at isum_h = {d.isum_h:g})")
    faulty = replace(paper, faults=(Fault("m", "offset", "x", 0.1, 15.0),))
    runs = max(1, args.runs // 2)
    inn = innovations(faulty, list(range(30_000, 30_000 + runs)))[:, :, 0, 0]  # m's x innovation
    onset = round((15.0 - d.warmup) / paper.te)
    rise = float(inn[onset : onset + 10].sum(axis=0).mean() - inn[onset - 10 : onset].sum(axis=0).mean())
    print(f"0.1 m x offset on m ({runs} runs): the sum rises {rise:.3f} m in 10 samples = {rise / sum_sigma:.1f} sigma")


if __name__ == "__main__":
    main()
