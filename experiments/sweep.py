"""``fdi sweep``: link delay against detection, isolation, false alarms and tracking.

Every combination of a delay and a seed is one *point*: the scenario with the
delay (and ``jitter``, ``loss``) on the swept edges, thresholds calibrated under
that delay (a delay changes the nominal residuals, DESIGN.md), one run, and one
row per robot. Two backends run a point:

``deploy`` (the default)
    a real deployment, ``fdi up --json`` as a child process: robots, diagnoser,
    recorder and router as processes, messages that really travel, the latency
    measured on each edge;
``sim``
    the in-process simulator, where a delay holds a message back whole steps.

Points are appended to ``OUT/points.jsonl`` as they finish, so an interrupted
sweep goes on with ``--resume``; the tables (``rows.csv``, ``rows.json``) and the
figure (``sweep.png``) are written from every finished point at the end.

On a dask cluster (``--workers``, ``--scheduler``) every point is a shard. A
deployment's shard asks for the worker resource that one worker per machine holds
(``fdi.experiments.cluster.DEPLOY_RESOURCE``), so two deployments never share a
machine's cores; its run folder is kept on the machine that ran it, under the same
output path, and each of its rows names that ``host``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import statistics
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fdi.base.scenario import Scenario
from fdi.errors import UserError
from fdi.experiments.sweep_points import ROW_FIELDS, deploy_point, deploy_shard, sim_point, sim_shard
from fdi.protocol.links import LinkSpec

if TYPE_CHECKING:
    from fdi.experiments.cluster import Cluster

__all__ = ["SweepSpec", "median_of", "parse_delays", "parse_edge", "parse_numbers", "plot_sweep", "run_sweep", "table"]

log = logging.getLogger("fdi.sweep")

BACKENDS = ("deploy", "sim")


@dataclass(frozen=True, slots=True)
class SweepSpec:
    """What ``fdi sweep`` was asked for, checked when made (the messages name each parameter)."""

    scenario_path: Path
    delays_ms: tuple[float, ...]
    seeds: tuple[int, ...]
    edges: tuple[tuple[str, str], ...]
    out: Path
    jitter_ms: float = 0.0
    loss: float = 0.0
    backend: str = "deploy"
    speed: float = 1.0
    workers: int = 2

    def __post_init__(self) -> None:
        if not self.delays_ms or any(not math.isfinite(d) or d < 0 for d in self.delays_ms):
            raise UserError(f"delays: expected milliseconds >= 0, got {list(self.delays_ms)}")
        if not self.seeds:
            raise UserError("seeds: expected a count >= 1, got 0")
        if not self.edges:
            raise UserError(f"edges: {self.scenario_path}: the graph has no edge to sweep")
        if not (math.isfinite(self.jitter_ms) and self.jitter_ms >= 0.0):
            raise UserError(f"jitter: expected ms >= 0, got {self.jitter_ms:g}")
        if not 0.0 <= self.loss <= 1.0:
            raise UserError(f"loss: expected a probability 0-1, got {self.loss:g}")
        if self.backend not in BACKENDS:
            raise UserError(f"backend: expected one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if not self.speed > 0:
            raise UserError(f"speed: expected a number > 0, got {self.speed:g}")
        if self.workers < 1:
            raise UserError(f"workers: expected a count >= 1, got {self.workers}")

    @classmethod
    def of(
        cls,
        base: Scenario,
        out: Path,
        delays: str = "0,50,100,200",
        seeds: int = 3,
        edge: str | None = None,
        all_edges: bool = False,
        **rest: Any,
    ) -> SweepSpec:
        """A sweep of ``base`` as the command line gives it: delays as text, a seed count, an edge as ``SRC->DST``.

        The seeds are the scenario's and the ``seeds - 1`` next; the edge is the graph's
        first unless ``edge`` or ``all_edges`` say otherwise.
        """
        if seeds < 1:
            raise UserError(f"seeds: expected a count >= 1, got {seeds}")
        edges = list(base.edges) if all_edges else [parse_edge(edge, base)] if edge else list(base.edges[:1])
        path = Path(base.source).resolve()
        return cls(path, parse_delays(delays), tuple(base.seed + i for i in range(seeds)), tuple(edges), out, **rest)


def parse_delays(text: str) -> tuple[float, ...]:
    """``"0,50,100"`` -> ``(0.0, 50.0, 100.0)`` milliseconds; each finite and >= 0."""
    return parse_numbers(text, "delays", "milliseconds")


def parse_numbers(text: str, what: str, unit: str, positive: bool = False) -> tuple[float, ...]:
    """Numbers separated by commas, each finite and >= 0 (> 0 if ``positive``); a :class:`UserError` naming
    ``what`` and ``unit`` otherwise."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise UserError(f"{what}: expected {unit} separated by commas, got {text!r}") from None
    if not values or any(not math.isfinite(v) or v < 0 or (positive and v == 0) for v in values):
        raise UserError(f"{what}: expected {unit} {'>' if positive else '>='} 0 separated by commas, got {text!r}")
    return values


def parse_edge(text: str, scenario: Scenario) -> tuple[str, str]:
    """``"m->s1"`` -> ``("m", "s1")``, an edge of the scenario's graph."""
    src, sep, dst = text.partition("->")
    edges = list(scenario.edges)
    if not sep or (src.strip(), dst.strip()) not in edges:
        shown = ", ".join(f"{a}->{b}" for a, b in edges)
        raise UserError(f"edge: {text!r} is not an edge of the graph (edges: {shown})")
    return src.strip(), dst.strip()


def swept(base: Scenario, spec: SweepSpec, delay_ms: float) -> Scenario:
    """``base`` with ``delay_ms`` (and the spec's jitter and loss) on every swept edge."""
    out = base
    for src, dst in spec.edges:
        out = out.with_link(LinkSpec(src, dst, delay=delay_ms / 1e3, jitter=spec.jitter_ms / 1e3, loss=spec.loss))
    return out


# --------------------------------------------------------------------------- the sweep


def _finished(points_file: Path) -> dict[tuple[float, int], dict[str, Any]]:
    done: dict[tuple[float, int], dict[str, Any]] = {}
    if points_file.exists():
        for line in points_file.read_text().splitlines():
            try:
                point = json.loads(line)
                done[(float(point["delay_ms"]), int(point["seed"]))] = point
            except (ValueError, KeyError, TypeError):
                log.warning("%s: a line that is no finished point (cut by an interrupt?) ignored", points_file)
    return done


def thresholds_for(scenario: Scenario, delay_ms: float, out: Path) -> Path:
    """Thresholds calibrated under the point's delay, once per delay (kept in ``OUT/thresholds``)."""
    from fdi.diagnoser.calibration import calibrate_scenario

    folder = out / "thresholds"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"delay-{delay_ms:g}ms.json"
    if not path.exists():
        calibrate_scenario(scenario, fork=True).save(path)
    return path


def run_sweep(
    spec: SweepSpec,
    base: Scenario,
    resume: bool = False,
    on_point: Callable[[dict[str, Any], int, int], None] | None = None,
    cluster: Cluster | None = None,
) -> list[dict[str, Any]]:
    """Run every (delay, seed) point not finished yet; return every row, in (delay, seed, robot) order.

    ``on_point(point, done, total)`` is called after each point (progress). With
    ``cluster``, every point is a shard: the sim backend's side by side, the deploy
    backend's one machine at a time each.
    """
    spec.out.mkdir(parents=True, exist_ok=True)
    points_file = spec.out / "points.jsonl"
    done = _finished(points_file)
    if done and not resume:
        raise UserError(
            f"{spec.out}: holds a sweep already ({len(done)} points); "
            "resume (--resume) goes on with it, another output folder (-o) starts afresh"
        )
    todo = [(d, s) for d in spec.delays_ms for s in spec.seeds if (d, s) not in done]
    total = len(spec.delays_ms) * len(spec.seeds)
    count = total - len(todo)
    if count:
        log.info("resuming: %d of %d points are done already", count, total)
    with points_file.open("a") as sink:

        def finished(point: dict[str, Any]) -> None:
            nonlocal count
            sink.write(json.dumps(point) + "\n")
            sink.flush()
            done[(point["delay_ms"], point["seed"])] = point
            count += 1
            if on_point is not None:
                on_point(point, count, total)

        if cluster is not None:
            _run_on_cluster(spec, base, todo, cluster, finished)
        else:
            for point in _run_points(spec, base, todo):
                finished(point)
    rows = [row for d in spec.delays_ms for s in spec.seeds if (d, s) in done for row in done[(d, s)]["rows"]]
    write_tables(rows, spec.out)
    return rows


def _run_points(spec: SweepSpec, base: Scenario, todo: list[tuple[float, int]]) -> Iterator[dict[str, Any]]:
    by_delay: dict[float, list[int]] = {}
    for d, s in todo:
        by_delay.setdefault(d, []).append(s)
    for d, seeds in by_delay.items():
        scenario = swept(base, spec, d)
        thresholds = thresholds_for(scenario, d, spec.out)
        if spec.backend == "deploy":
            for s in seeds:
                yield deploy_point(scenario, d, s, thresholds, spec.edges, spec.speed, spec.out)
            continue
        jobs = [(scenario, thresholds, d, s, spec.edges) for s in seeds]
        if spec.workers <= 1 or len(jobs) == 1:
            yield from map(sim_point, jobs)
            continue
        with ProcessPoolExecutor(max_workers=spec.workers, mp_context=get_context("fork")) as pool:
            yield from pool.map(sim_point, jobs)


def _run_on_cluster(
    spec: SweepSpec,
    base: Scenario,
    todo: list[tuple[float, int]],
    cluster: Cluster,
    finished: Callable[[dict[str, Any]], None],
) -> None:
    """Every point of ``todo`` a shard, all submitted at once; ``finished(point)`` as each comes back."""
    from fdi.diagnoser.thresholds import load
    from fdi.experiments.cluster import DEPLOY_RESOURCE

    if not todo:
        return
    delays = sorted({d for d, _ in todo}, key=spec.delays_ms.index)
    scenarios = {d: swept(base, spec, d) for d in delays}
    thresholds = {d: load(thresholds_for(scenarios[d], d, spec.out), robots=base.ids) for d in delays}
    if spec.backend == "deploy":
        machines = cluster.one_deployment_per_host()
        log.info("%d points, one deployment at a time on each of %d machines", len(todo), machines)
        items: list[Any] = [(scenarios[d], thresholds[d], d, s, spec.edges, spec.speed, str(spec.out.resolve()))
                            for d, s in todo]  # fmt: skip
        cluster.map(deploy_shard, items, on_done=lambda _, point: finished(point), name="sweep-deploy",
                    resources={DEPLOY_RESOURCE: 1})  # fmt: skip
        return
    items = [(scenarios[d], thresholds[d], d, s, spec.edges) for d, s in todo]
    cluster.map(sim_shard, items, on_done=lambda _, point: finished(point), name="sweep-sim")


# --------------------------------------------------------------------------- tables and figure


def write_tables(rows: list[dict[str, Any]], out: Path) -> None:
    """``rows.json`` (``{"rows": [...]}``) and ``rows.csv`` (``isolated`` joined with ``+``)."""
    (out / "rows.json").write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    with (out / "rows.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=ROW_FIELDS)
        w.writeheader()
        for row in rows:
            w.writerow({**row, "isolated": "+".join(row["isolated"])})


def median_of(values: Iterable[float | None]) -> float | None:
    """The median of the values that are not None (None if none is)."""
    got = [v for v in values if v is not None]
    return statistics.median(got) if got else None


def table(rows: list[dict[str, Any]], robots: tuple[str, ...]) -> str:
    """The sweep as text: one line per delay, medians over the seeds."""
    delays = sorted({r["delay_ms"] for r in rows})
    head = f"{'delay ms':>9}" + "".join(f"{'detect ' + r + ' s':>12}" for r in robots)
    head += f"{'isolated':>10}{'false al.':>10}{'track rms m':>12}{'latency ms':>11}"
    lines = [head]
    for d in delays:
        at = [r for r in rows if r["delay_ms"] == d]
        cells = []
        for robot in robots:
            v = median_of(r["detection_delay_s"] for r in at if r["robot"] == robot)
            cells.append(f"{v:>12.3f}" if v is not None else f"{'-':>12}")
        seeds = sorted({r["seed"] for r in at})
        correct = sum(next(r["correct"] for r in at if r["seed"] == s) for s in seeds)
        fa = sum(r["false_alarms"] for r in at)
        track = median_of(r["tracking_rmse_m"] for r in at)
        lat = median_of(r["measured_latency_ms"] for r in at)
        line = f"{d:>9g}" + "".join(cells) + f"{f'{correct}/{len(seeds)}':>10}{fa:>10}"
        line += f"{track:>12.4f}" if track is not None else f"{'-':>12}"
        line += f"{lat:>11.1f}" if lat is not None else f"{'-':>11}"
        lines.append(line)
    return "\n".join(lines)


def plot_sweep(rows: list[dict[str, Any]], robots: tuple[str, ...], out: Path) -> Path:
    """``sweep.png``: detection delay, isolation, false alarms, tracking and measured latency against delay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    delays = sorted({r["delay_ms"] for r in rows})
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    ax = axes[0][0]
    for robot in robots:
        med, lo, hi = [], [], []
        for d in delays:
            vals = [r["detection_delay_s"] for r in rows if r["delay_ms"] == d and r["robot"] == robot]
            got = [v for v in vals if v is not None]
            med.append(statistics.median(got) if got else np.nan)
            lo.append(min(got) if got else np.nan)
            hi.append(max(got) if got else np.nan)
        ax.errorbar(delays, med, yerr=[np.subtract(med, lo), np.subtract(hi, med)], marker="o", capsize=3, label=robot)
    ax.set(title="detection delay (median, min-max over seeds)", xlabel="link delay (ms)", ylabel="s")
    ax.legend()
    ax = axes[0][1]
    frac = []
    for d in delays:
        seeds = {r["seed"]: r["correct"] for r in rows if r["delay_ms"] == d}
        frac.append(sum(seeds.values()) / len(seeds))
    ax.plot(delays, frac, marker="o")
    ax.set(
        title="isolated at the faulty robot", xlabel="link delay (ms)", ylabel="fraction of seeds", ylim=(-0.05, 1.05)
    )
    ax = axes[0][2]
    for robot in robots:
        ax.plot(delays, [sum(r["false_alarms"] for r in rows if r["delay_ms"] == d and r["robot"] == robot)
                         for d in delays], marker="o", label=robot)  # fmt: skip
    ax.set(title="false alarms (sum over seeds)", xlabel="link delay (ms)", ylabel="count")
    ax.legend()
    ax = axes[1][0]
    for robot in robots:
        ax.plot(delays, [median_of(r["tracking_rmse_m"] for r in rows if r["delay_ms"] == d and r["robot"] == robot)
                         or np.nan for d in delays], marker="o", label=robot)  # fmt: skip
    ax.set(title="tracking error after warm-up, faults included (RMS, median)", xlabel="link delay (ms)", ylabel="m")
    ax.legend()
    ax = axes[1][1]
    lat = [(r["delay_ms"], r["measured_latency_ms"]) for r in rows if r["measured_latency_ms"] is not None]
    if lat:
        ax.plot(*zip(*lat, strict=True), "o", alpha=0.6, label="measured p50 per run")
        ax.plot(delays, delays, "k--", lw=1, label="configured delay")
        ax.legend()
    else:
        ax.text(0.5, 0.5, "sim backend: no measured latency", ha="center", va="center", transform=ax.transAxes)
    ax.set(title="swept edge latency", xlabel="link delay (ms)", ylabel="ms")
    axes[1][2].axis("off")
    backend = rows[0]["backend"] if rows else "?"
    fig.suptitle(f"fdi sweep ({backend} backend, {len({r['seed'] for r in rows})} seeds per delay)")
    fig.tight_layout()
    path = out / "sweep.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
