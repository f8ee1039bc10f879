"""Calibrating thresholds by running the scenario fault-free in the simulator.

The runs use seeds ``calibration_seed + i``, distinct from the scenario's seed, so a
run is never diagnosed with thresholds learnt from its own noise. Network
impairments stay in: delay changes the nominal residuals, so thresholds are tied
to the conditions they were computed under.

Where the batch simulator models the scenario (``fdi.agents.batch``: no link
impairments, no relative sensing noise) the runs are one batch, whose bands are
the scalar runs' to rounding (:func:`calibrate_batch`); otherwise they are scalar
runs in a process pool.
"""

from __future__ import annotations

import functools
import logging
import os
import sys
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from multiprocessing.context import BaseContext
from pathlib import Path
from typing import Literal

import numpy as np

from fdi.agents.batch import Array, Batch, check_supported, supported
from fdi.agents.hostcore import EdgeInputs, HostCore
from fdi.agents.params import robot_params
from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.base.trace import Trace
from fdi.diagnoser.channels import CHANNELS, ISUM, WindowSums
from fdi.diagnoser.drives import drives
from fdi.diagnoser.glr import PROBE, GlrModel, fit, response
from fdi.diagnoser.identify import DIRECTIONS, FIXED, PHASES, PROBES, Signatures, fit_bank, window_steps
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Band, RunSamples, Staleness, Thresholds, calibrate, channel_samples, staleness
from fdi.errors import ScenarioError

log = logging.getLogger(__name__)


def _fault_free_samples(args: tuple[Scenario, int]) -> RunSamples:
    scenario, seed = args
    residuals = simulate(scenario, seed=seed).residuals_in_order()
    d = scenario.diagnoser
    return channel_samples(residuals, scenario.ids, d.warmup, d.isum_window), staleness(
        residuals, scenario.ids, d.warmup, d.late_window
    )


def _context() -> BaseContext:
    """``fork`` (workers inherit the imports, ~1 s saved each) unless Zenoh is loaded.

    A child forked after a Zenoh session is open hangs in ``zenoh.open``, so a
    process that has imported zenoh gets ``spawn`` workers instead.
    """
    if "zenoh" in sys.modules or sys.platform != "linux":
        return get_context("spawn")
    return get_context("fork")


def calibration_seeds(scenario: Scenario, runs: int | None = None) -> tuple[int, ...]:
    n = scenario.diagnoser.calibration_runs if runs is None else runs
    return tuple(scenario.diagnoser.calibration_seed + i for i in range(n))


def calibrate_scenario(
    scenario: Scenario, runs: int | None = None, workers: int | None = None, fork: bool | None = None
) -> Thresholds:
    """Thresholds of ``scenario`` from fault-free simulator runs (in parallel processes).

    ``fork=True`` promises that no Zenoh session is open in this process (forked
    workers then skip re-importing numpy and filterpy); None decides by whether
    zenoh is imported at all.
    """
    return calibrate_and_simulate(scenario, runs, workers, simulate_too=False, fork=fork)[0]


def calibrate_and_simulate(
    scenario: Scenario,
    runs: int | None = None,
    workers: int | None = None,
    simulate_too: bool = True,
    fork: bool | None = None,
    glr: bool | None = None,
) -> tuple[Thresholds, Trace | None]:
    """Calibrate and, in the same process pool, simulate the scenario itself.

    The fault-free runs and the scenario's own run are independent, so on a
    two-core machine they share the cores instead of queueing. ``glr``: also the
    ``glr`` test's models (:func:`glr_models`; default: if the scenario's detector is ``glr``).
    """
    clean = replace(scenario.without_faults(), recovery=False)  # fault-free, and nothing acts
    seeds = calibration_seeds(scenario, runs)
    if supported(clean):
        # The batch gives the scalar runs' bands (to 2e-14) in a fifth of the time, in this process.
        log.info("calibrating %s on %d fault-free batch runs (seeds %s)", scenario.name, len(seeds), list(seeds))
        return calibrate_batch(scenario, seeds, glr=glr), (simulate(scenario) if simulate_too else None)
    workers = workers if workers is not None else min(len(seeds), os.cpu_count() or 1, 4)
    log.info("calibrating %s on %d fault-free runs (seeds %s)", scenario.name, len(seeds), list(seeds))
    jobs = [(clean, s) for s in seeds]
    trace: Trace | None = None
    if workers <= 1:
        results = [_fault_free_samples(j) for j in jobs]
        if simulate_too:
            trace = simulate(scenario)
    else:
        context = _context() if fork is None else get_context("fork" if fork else "spawn")
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            pending = pool.map(_fault_free_samples, jobs)
            # The scenario's own run happens here meanwhile: no pickling of its trace.
            trace = simulate(scenario) if simulate_too else None
            results = list(pending)
    d = scenario.diagnoser
    th = calibrate(results, scenario.ids, d.warmup, scenario.name, seeds, d.isum_window)
    return _models(th, scenario, seeds, glr), trace


def _models(th: Thresholds, scenario: Scenario, seeds: tuple[int, ...], glr: bool | None) -> Thresholds:
    """``th`` with the ``glr`` models if wanted, and identification's signatures (:func:`signatures_of`)."""
    th = with_glr(th, scenario, seeds) if _wants_glr(scenario, glr) else th
    return replace(th, signatures=signatures_of(replace(scenario, recovery=False), seeds[0]))


def _wants_glr(scenario: Scenario, glr: bool | None) -> bool:
    return scenario.diagnoser.detector == "glr" if glr is None else glr


def with_glr(thresholds: Thresholds, scenario: Scenario, seeds: tuple[int, ...]) -> Thresholds:
    """``thresholds`` with the ``glr`` test's models of every robot (:func:`glr_models`)."""
    return replace(thresholds, glr=glr_models(replace(scenario, recovery=False), seeds))


def with_glr_if_needed(thresholds: Thresholds, scenario: Scenario) -> Thresholds:
    """``thresholds``, with the ``glr`` models made now if ``scenario``'s detector needs them and they lack them
    (a run calibrated for another detector, diagnosed again with ``glr``)."""
    if scenario.diagnoser.detector != "glr" or thresholds.glr:
        return thresholds
    log.info("calibrating the glr models of %s on %d fault-free runs", scenario.name, thresholds.runs)
    return with_glr(thresholds, scenario, thresholds.seeds or calibration_seeds(scenario))


#: Fault-free runs the ``glr`` models are fitted on, at least (the seeds after the calibration's, if it has fewer).
GLR_RUNS = 16


def glr_models(scenario: Scenario, seeds: tuple[int, ...]) -> dict[str, GlrModel]:
    """Each robot's whitening filter, from its fault-free innovations after the warm-up (of at least
    :data:`GLR_RUNS` runs), and its response to a
    :data:`~fdi.diagnoser.glr.PROBE` offset in x and in y from the middle of the run on.

    The offsets are on every robot at once, in paired runs (the same seeds): a robot's
    innovation reads its own sensor against a prediction from its own commands, so
    the others' offsets do not reach it.
    """
    clean = replace(scenario.without_faults(), recovery=False)  # fault-free, and nothing acts
    d, te, ids = clean.diagnoser, clean.te, clean.ids
    start = round(d.warmup / te)
    onset = (start + clean.steps) // 2
    if onset + d.glr_window > clean.steps:
        raise ScenarioError(
            f"diagnoser.glr_window: {d.glr_window} samples do not fit in the second half of the run after its "
            f"warm-up ({clean.steps - onset} samples), where calibration measures the response: a shorter window"
        )
    if len(seeds) < GLR_RUNS:  # the whitening filter has 80 coefficients a robot: more runs than the bands need
        seeds = (*seeds, *range(max(seeds) + 1, max(seeds) + 1 + GLR_RUNS - len(seeds)))
    base = _innovations(clean, seeds)
    probes = [replace(clean, faults=tuple(Fault(r, "offset", target, PROBE, onset * te) for r in ids))
              for target in ("x", "y")]  # fmt: skip
    faulty = [_innovations(p, seeds)[:, onset : onset + d.glr_window] for p in probes]
    models = {}
    for i, r in enumerate(ids):
        mean, coef, w_inv = fit(base[:, start:, i])
        change = response(base[:, onset : onset + d.glr_window, i], [f[:, :, i] for f in faulty])
        models[r] = GlrModel(mean, coef, w_inv, change)
    return models


def _innovations(scenario: Scenario, seeds: tuple[int, ...]) -> Array:
    """Every robot's innovation, every step, of the runs ``seeds``: ``(runs, steps, robots, 2)``."""
    if supported(scenario):
        return np.stack(list(batched_samples(scenario, seeds, warmup=True)), axis=1)[..., 4:6]
    index = {r: i for i, r in enumerate(scenario.ids)}
    out = np.full((len(seeds), scenario.steps, len(index), 2), np.nan)
    for run, seed in enumerate(seeds):
        for msg in simulate(scenario, seed=seed).residuals_in_order():
            if msg.robot in index and 0 <= msg.k < scenario.steps:
                out[run, msg.k, index[msg.robot]] = msg.innov
    return out


def calibrate_batch(
    scenario: Scenario,
    seeds: tuple[int, ...],
    over: Literal["runs", "robots"] | None = None,
    glr: bool | None = None,
) -> Thresholds:
    """Thresholds from fault-free batch runs: ``calibrate``'s mean and std of every channel, in one pass.

    The same seeds give the same bands as :func:`fdi.diagnoser.calibration.calibrate_scenario`
    to rounding (the batch follows the scalar runs; the moments are accumulated
    about the first sample, so no precision is lost to large means). A fleet of more
    robots than twice its runs is stepped over its robots (one :class:`~fdi.agents.hostcore.HostCore`
    per run), a small one over its runs (:class:`~fdi.agents.batch.Batch`): a 500-robot
    fleet calibrates in seconds, not minutes. ``over`` picks one (the tests compare them). ``glr``: as
    :func:`calibrate_and_simulate`'s.
    """
    clean = replace(scenario.without_faults(), recovery=False)  # fault-free, and nothing acts
    check_supported(clean)
    ids = clean.ids
    window = clean.diagnoser.isum_window
    hosted = len(ids) > 2 * len(seeds) and clean.consensus.rule == "mean"  # hosts take the mean only
    if (over or ("robots" if hosted else "runs")) == "robots":  # measured: even at 10
        groups = [_hosted_samples(clean, seed) for seed in seeds]
    else:
        groups = [batched_samples(clean, seeds)]
    plain, summed = _Moments(), _Moments()
    for samples in groups:
        sums: WindowSums | None = None
        for v in samples:  # (N, R, 7) per step after the warm-up
            plain.add(v)
            sums = sums or WindowSums((v.shape[0], len(ids), len(ISUM)), window)
            total = sums.push(v[:, :, 4:6])
            if sums.full:
                summed.add(total)
    if plain.count < 2 or summed.count < 2:
        after = clean.steps - round(clean.diagnoser.warmup / clean.te)
        raise ScenarioError(
            f"{clean.source}: duration: {clean.duration:g} s leaves {max(after, 0)} steps after the "
            f"{clean.diagnoser.warmup:g} s warm-up, too few to calibrate on (diagnoser.isum_window = {window} "
            f"needs at least {window + 1}): a longer duration or a shorter diagnoser.warmup"
        )
    columns = (*CHANNELS, *ISUM)
    mean = np.concatenate([plain.mean(), summed.mean()], axis=1)
    std = np.concatenate([plain.std(), summed.std()], axis=1)
    bands = {
        r: {c: Band(float(mean[i, j]), max(float(std[i, j]), 1e-12)) for j, c in enumerate(columns)}
        for i, r in enumerate(ids)
    }
    # Links are unimpaired in a batch: no robot ever holds a stale input.
    th = Thresholds(clean.name, ids, bands, clean.diagnoser.warmup, len(seeds), tuple(seeds),
                    {r: Staleness() for r in ids}, window)  # fmt: skip
    return _models(th, scenario, seeds, glr)


#: The most robots the signatures' batch steps, and the most robot-runs (robots x runs): each group of robots that
#: do not reach each other, each direction and each phase is a run, and every robot steps in every run. Measured
#: here: a paper chain (3 x 97) in 2.3 s, a 5-ring (5 x 241) in 4.6 s, a 12-star (13 x 97) in 8 s. Beyond: none.
IDENTIFY_UP_TO = 8
IDENTIFY_BUDGET = 2000
#: The signatures' onsets are measured this long after the warm-up (s), once the fleet has settled.
SETTLE_S = 3.0
#: Fault-free stretches the size spreads are measured on, every this many steps.
STRETCH = 15
STRETCHES = 40


def signatures_of(scenario: Scenario, seed: int) -> dict[str, Signatures]:
    """Each robot's bank of fault signatures (``fdi.diagnoser.identify``), from one batch of paired runs.

    Run 0 is fault-free; every other run probes one robot in one fixed direction at one of
    :data:`~fdi.diagnoser.identify.PHASES` onsets spread over the path's period, with the same seed, so
    its difference from run 0 is the fault's response alone. The sizes' spreads are measured on run 0's
    fault-free stretches. Link impairments and relative sensing noise are left out (the batch does not
    model them): the signature is the robot's own loop's. Robots that do not reach each other share
    their runs (a probe on one cannot move the other's residuals). None beyond :data:`IDENTIFY_UP_TO` robots
    or :data:`IDENTIFY_BUDGET`.
    """
    clean = replace(scenario.without_faults(), links=(), noise=replace(scenario.noise, relative=0.0))
    # What the signatures depend on, and nothing else: a run of the same fleet for longer, or under another
    # detector, reuses them (a process calibrates the paper many times over in the tests).
    d = type(clean.diagnoser)(warmup=clean.diagnoser.warmup)
    same = replace(clean, name="", description="", duration=1.0, source="", deploy=type(clean.deploy)(), diagnoser=d)
    return dict(_signatures(same, seed))


@functools.lru_cache(maxsize=8)
def _signatures(clean: Scenario, seed: int) -> dict[str, Signatures]:
    """:func:`signatures_of` of a scenario stripped of what they do not depend on."""
    ids, te = clean.ids, clean.te
    groups = _apart(clean)
    runs = 1 + len(groups) * len(FIXED) * (PHASES if clean.path.frequency > 0 else 1)
    if len(ids) > IDENTIFY_UP_TO or runs * len(ids) > IDENTIFY_BUDGET:
        log.info("identification: no signatures for %d robots: %d runs of them exceed %d robot-runs", len(ids),
                 runs, IDENTIFY_BUDGET)  # fmt: skip
        return {}
    w, start = window_steps(te), round((clean.diagnoser.warmup + SETTLE_S) / te)
    period = 2 * np.pi / clean.path.frequency if clean.path.frequency > 0 else np.inf
    n_phases = PHASES if np.isfinite(period) else 1
    onsets = [start + round(j * period / n_phases / te) if n_phases > 1 else start for j in range(n_phases)]
    stretches = np.arange(start, start + STRETCH * STRETCHES, STRETCH)
    steps = max(onsets[-1], int(stretches[-1])) + w + 1
    cases = [(g, d, j) for g in range(len(groups)) for d in range(len(FIXED)) for j in range(n_phases)]
    probes = [(1 + n, i, d, j) for n, (g, d, j) in enumerate(cases) for i in groups[g]]  # (run, robot, ...)
    run_faults = tuple((run, Fault(ids[i], FIXED[d][0], FIXED[d][1], PROBES[d], onsets[j] * te))
                       for run, i, d, j in probes)  # fmt: skip
    batch = Batch(replace(clean, duration=steps * te), [seed] * (1 + len(cases)), run_faults=run_faults)
    change = np.zeros((len(ids), n_phases, w, 6, len(FIXED)))
    base = np.empty((steps, len(ids), 6))
    command = np.empty((steps, len(ids), 2))  # the clean run's commands: a lost actuator's drive
    table = np.array([(run, i, d, j, onsets[j]) for run, i, d, j in probes], dtype=np.int64)
    of_robot = [table[table[:, 1] == i] for i in range(len(ids))]  # per robot: its runs, directions, phases, onsets
    per_unit = 1.0 / np.array(PROBES)
    for k in range(steps):
        out = batch.step()
        for i, r in enumerate(ids):
            ref, innov, _ = out[r]
            y = np.concatenate([innov, ref], axis=1)
            base[k, i] = y[0]
            command[k, i] = batch.robots[i].u[0]
            rows = of_robot[i][(of_robot[i][:, 4] <= k) & (k < of_robot[i][:, 4] + w)]
            if len(rows):
                d = rows[:, 2]
                change[i, rows[:, 3], k - rows[:, 4], :, d] = (y[rows[:, 0]] - y[0]) * per_unit[d][:, None]
    phases = np.array([(o * te) % period if np.isfinite(period) else 0.0 for o in onsets])
    params = robot_params(clean)
    banks = {}
    for i, r in enumerate(ids):
        quiet = base[start:, i]
        mean, scale = quiet.mean(axis=0), np.maximum(quiet.std(axis=0), 1e-9)
        bank = Signatures(phases, float(period), change[i], mean, scale, np.ones(len(DIRECTIONS)))
        windows = base[stretches[:, None] + np.arange(w)[None, :], i]
        made = command[stretches[:, None] + np.arange(-1, w - 1)[None, :], i]  # each step's, made a step before
        drive = drives(clean.path, params[i].offset, te, stretches.astype(float), w, made)
        y = (windows - mean) / scale  # fault-free windows
        s, f = fit_bank(bank, y, np.ones_like(y), stretches.astype(float), drive, te)
        spread = np.std(s / np.maximum(f, 1e-300), axis=0) * np.sqrt(np.mean(f, axis=0))
        banks[r] = replace(bank, kappa=np.maximum(spread, 1.0))  # never narrower than white noise
    return banks


def _apart(scenario: Scenario) -> list[list[int]]:
    """The robots in groups of robots none of which reaches another (first fit, in fleet order)."""
    table = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    ids, groups = scenario.ids, list[list[int]]()
    for i, r in enumerate(ids):
        home = next((g for g in groups if all(r not in table.reach(ids[m]) and ids[m] not in table.reach(r)
                                              for m in g)), None)  # fmt: skip
        if home is None:
            groups.append([i])
        else:
            home.append(i)
    return groups


def batched_samples(clean: Scenario, seeds: tuple[int, ...], warmup: bool = False) -> Iterator[Array]:
    """Every step after the warm-up (``warmup``: from step 0) of the runs ``seeds``, stepped together over runs:
    (runs, robots, 7) each, the robots in fleet order."""
    batch = Batch(clean, list(seeds))
    for k in range(clean.steps):
        out = batch.step()
        if warmup or k * clean.te >= clean.diagnoser.warmup:
            # ref_x, ref_y, ref_theta, ref_v, innov_x, innov_y, nis
            yield np.stack([np.concatenate([out[r][0], out[r][1], out[r][2][:, None]], axis=1) for r in clean.ids],
                           axis=1)  # fmt: skip


def _hosted_samples(clean: Scenario, seed: int) -> Iterator[Array]:
    """Every step after the warm-up of the run ``seed``, its robots stepped together (one host): (1, robots, 7).

    Unimpaired links: each follower uses its in-neighbours' step ``k - 1``, as the simulator.
    """
    host = HostCore(robot_params(clean), seed)
    index = {r: i for i, r in enumerate(host.ids)}
    src = np.array([index[e.src] for e in host.edges], dtype=int)
    sensed = clean.coupling == "sensed"
    inputs = EdgeInputs.empty(len(src))
    for k in range(clean.steps):
        step = host.step(k, inputs)
        x, u = (step.x, step.u_applied) if sensed else (step.x_hat, step.u)
        inputs = EdgeInputs(x[src], u[src], np.ones(len(src), dtype=bool))
        if k * clean.te >= clean.diagnoser.warmup:
            yield np.concatenate([step.ref, step.innov, step.nis[:, None]], axis=1)[None]


class _Moments:
    """Mean and std over runs and steps, accumulated about the first sample (no precision lost to large means)."""

    def __init__(self) -> None:
        self.shift: Array | None = None
        self.total: Array | None = None
        self.squares: Array | None = None
        self.count = 0

    def add(self, v: Array) -> None:
        """Add one step: ``v`` is (N, R, C)."""
        if self.shift is None:
            self.shift = v[0].copy()
            self.total = np.zeros_like(self.shift)
            self.squares = np.zeros_like(self.shift)
        assert self.total is not None and self.squares is not None
        d = v - self.shift
        self.total += d.sum(axis=0)
        self.squares += (d * d).sum(axis=0)
        self.count += v.shape[0]

    def mean(self) -> Array:
        assert self.shift is not None and self.total is not None
        mean: Array = self.shift + self.total / self.count
        return mean

    def std(self) -> Array:
        assert self.total is not None and self.squares is not None
        mean_d = self.total / self.count
        std: Array = np.sqrt(np.maximum(self.squares / self.count - mean_d**2, 0.0))
        return std


def format_calibration(th: Thresholds, path: str | Path) -> str:
    """What ``fdi calibrate`` prints: where the thresholds went, and each robot's 3-sigma bands."""
    lines = [f"wrote {path}: {len(th.robots)} robots, {th.runs} fault-free runs, warmup {th.warmup:g} s"]
    for r in th.robots:
        bands = ", ".join(f"{c} {3 * b.std:.4f}" for c, b in th.bands[r].items() if c != "nis")
        lines.append(f"  {r}: 3 sigma = {bands}")
    if th.glr:
        m = next(iter(th.glr.values()))
        lines.append(f"  glr: each robot's whitening filter ({m.order} lags) and offset response ({m.window} samples)")
    return "\n".join(lines)
