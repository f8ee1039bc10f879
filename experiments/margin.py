"""``fdi margin``: consensus under delay, and the delay at which the followers stop tracking.

Every edge of the graph gets the same delay. A follower steers towards its
in-neighbours' pose as it last heard it, so in this controller a delay does not
feed back into the follower's own loop: on a graph without cycles (chain, star,
tree) nothing becomes unstable, and the follower simply runs late. The follower
at depth ``d`` of the graph lags the path by ``d`` message ages. The transport
produces a late message: the newest one with step ``<= k - 1`` whose emulated
delay has passed, so a message is ``ceil(delay / te) + 1`` steps old when it is used.

**Theory.** If the path ``p(t)`` is followed exactly but ``d (ceil(delay/te) + 1) te``
late, the follower's distance from its place on the path is ``|p(t) - p(t - lag)|``.
Its RMS after the warm-up is the predicted tracking error
(:func:`predicted_rmse`).

**Criterion.** A follower *stops tracking* when its RMS distance from its place
on the path, after the warm-up, exceeds ``criterion`` (default 0.5 m, larger than
the formation spacing of 0.3 m, so it no longer holds its place in the fleet).
The *delay margin* is the smallest delay at which a follower stops tracking.
"""

from __future__ import annotations

import itertools
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fdi.base.fleets import fleet_toml
from fdi.base.loader import loads
from fdi.base.scenario import Scenario
from fdi.errors import UserError
from fdi.experiments.sweep_points import tracking_rmse
from fdi.protocol.links import LinkSpec

__all__ = [
    "DELAYS_MS",
    "FLEETS",
    "MarginSpec",
    "crossing",
    "depths",
    "format_margin",
    "measure_margin",
    "predicted_rmse",
]

DELAYS_MS = (0.0, 100.0, 200.0, 300.0, 400.0, 600.0, 800.0, 1000.0, 1500.0)
#: Topology -> robots of the margin's fleets (generated from the base scenario, without faults).
FLEETS = {"chain": 3, "star": 4}


def depths(scenario: Scenario) -> dict[str, int]:
    """Each robot's depth in the graph: 0 for a robot that hears nobody, 1 + its deepest in-neighbour's."""
    out: dict[str, int] = {}

    def depth(r: str, seen: frozenset[str]) -> int:
        if r in out:
            return out[r]
        if r in seen:
            raise ValueError(f"the graph has a cycle through {r}: no depth")
        nbs = scenario.in_neighbours(r)
        out[r] = 0 if not nbs else 1 + max(depth(n, seen | {r}) for n in nbs)
        return out[r]

    for r in scenario.ids:
        depth(r, frozenset())
    return out


def message_age_s(delay_ms: float, te: float) -> float:
    """How old a neighbour's message is when it is used: ``ceil(delay / te) + 1`` steps."""
    return (math.ceil(round(delay_ms / 1e3 / te, 9)) + 1) * te


def lag_rmse(scenario: Scenario, lag: float) -> float:
    """RMS over the run after the warm-up of ``|p(t) - p(t - lag)|``: the path followed ``lag`` seconds late."""
    t = np.arange(scenario.diagnoser.warmup, scenario.duration, scenario.te)
    path = scenario.path
    now = np.array([path.at(float(x)).p for x in t])
    then = np.array([path.at(float(x - lag)).p for x in t])
    return float(np.sqrt(np.mean(np.sum((now - then) ** 2, axis=1))))


def predicted_rmse(scenario: Scenario, depth: int, delay_ms: float) -> float:
    """The theory's tracking error of a follower at ``depth``: :func:`lag_rmse` of depth message ages."""
    return lag_rmse(scenario, depth * message_age_s(delay_ms, scenario.te))


def fleet(base: Scenario, topology: str) -> Scenario:
    """The fault-free ``topology`` fleet of :data:`FLEETS` generated from ``base``."""
    doc = base.without_faults().as_dict()
    return loads(fleet_toml(doc, topology, FLEETS[topology], f"{topology}{FLEETS[topology]}"), source=f"<{topology}>")


def _delayed(scenario: Scenario, delay_ms: float) -> Scenario:
    out = scenario
    for src, dst in scenario.edges:
        out = out.with_link(LinkSpec(src, dst, delay=delay_ms / 1e3))
    return out


def _deployed_rmse(scenario: Scenario, speed: float) -> dict[str, float | None]:
    """Tracking RMS per robot of one real deployment of ``scenario`` (its links delayed)."""
    from fdi.deploy.child import up_child
    from fdi.recorder.reader import read_recording

    with tempfile.TemporaryDirectory(prefix="fdi-margin-") as tmp:
        toml = Path(tmp) / "fleet.toml"
        toml.write_text(scenario.to_toml())
        delay = max((spec.delay for spec in scenario.links), default=0.0)
        args = ["--no-plots", "--speed", f"{speed:g}", "--runs-dir", str(Path(tmp) / "runs")]
        summary = up_child(toml, args, scenario.duration / speed + 180, f"{scenario.name}, delay {delay * 1e3:g} ms")
        trace = read_recording(Path(summary["run_dir"]) / "recording.mcap").trace
        return tracking_rmse(scenario, trace)


@dataclass(frozen=True, slots=True)
class MarginSpec:
    """What ``fdi margin`` measures, checked when made: fleets, delays, the criterion, where to deploy."""

    topologies: tuple[str, ...] = tuple(FLEETS)
    delays_ms: tuple[float, ...] = DELAYS_MS
    criterion: float = 0.5
    deploy_at: tuple[float, ...] = ()
    speed: float = 1.0

    def __post_init__(self) -> None:
        for t in self.topologies:
            if t not in FLEETS:
                raise UserError(f"topologies: {t!r} is not one of {', '.join(FLEETS)} (graphs without cycles)")
        if not self.delays_ms or any(not math.isfinite(d) or d < 0 for d in self.delays_ms):
            raise UserError(f"delays: expected milliseconds >= 0, got {list(self.delays_ms)}")
        if not set(self.deploy_at) <= set(self.delays_ms):
            raise UserError("deploy_at: every delay must also be one of the delays")
        if not self.criterion > 0:
            raise UserError(f"criterion: expected metres > 0, got {self.criterion:g}")
        if not self.speed > 0:
            raise UserError(f"speed: expected a number > 0, got {self.speed:g}")


def measure_margin(base: Scenario, spec: MarginSpec = MarginSpec(), on_point: Any = None) -> dict[str, Any]:
    """Tracking error against delay for each fleet, simulated and predicted; margins; deployments at ``deploy_at``."""
    from fdi.agents.sim import simulate

    criterion = spec.criterion
    out: dict[str, Any] = {"criterion_m": criterion, "delays_ms": list(spec.delays_ms), "fleets": {}}
    for topology in spec.topologies:
        scenario = fleet(base, topology)
        depth = depths(scenario)
        followers = [r for r in scenario.ids if depth[r] > 0]
        rows = []
        for d in spec.delays_ms:
            sc = _delayed(scenario, d)
            measured = tracking_rmse(sc, simulate(sc))
            row: dict[str, Any] = {
                "delay_ms": d,
                "message_age_ms": round(message_age_s(d, scenario.te) * 1e3, 3),
                "simulated": {r: measured[r] for r in followers},
                "predicted": {r: round(predicted_rmse(scenario, depth[r], d), 6) for r in followers},
            }
            if d in spec.deploy_at:
                deployed = _deployed_rmse(sc, spec.speed)
                row["deployed"] = {r: deployed[r] for r in followers}
            rows.append(row)
            if on_point is not None:
                on_point(topology, d)
        worst = max(followers, key=lambda r: depth[r])
        out["fleets"][topology] = {
            "robots": list(scenario.ids),
            "depth": depth,
            "rows": rows,
            "deepest": worst,
            "margin_ms_simulated": crossing(rows, "simulated", worst, criterion),
            "margin_ms_predicted": crossing(rows, "predicted", worst, criterion),
            "margin_ms_predicted_exact": _solve(scenario, depth[worst], criterion),
        }
    return out


def crossing(rows: list[dict[str, Any]], kind: str, robot: str, criterion: float) -> float | None:
    """The delay (ms) where ``robot``'s ``kind`` RMS first crosses ``criterion``, linear between grid points."""
    for a, b in itertools.pairwise(rows):
        ya, yb = float(a[kind][robot] or 0.0), float(b[kind][robot] or 0.0)
        if ya <= criterion < yb:
            da, db = float(a["delay_ms"]), float(b["delay_ms"])
            return round(da + (criterion - ya) / (yb - ya) * (db - da), 1)
    return None


def _solve(scenario: Scenario, depth: int, criterion: float) -> float | None:
    """The delay (ms) at which the predicted RMS of a follower at ``depth`` reaches ``criterion`` (continuous lag)."""
    lo, hi = 0.0, 5000.0

    def err(delay_ms: float) -> float:
        return lag_rmse(scenario, depth * (delay_ms / 1e3 + scenario.te))  # the message age, continuous

    if err(hi) < criterion:
        return None
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if err(mid) < criterion else (lo, mid)
    return round(0.5 * (lo + hi), 1)


def format_margin(m: dict[str, Any]) -> str:
    lines = [f"criterion: a follower stops tracking when its RMS distance from its place on the path > "
             f"{m['criterion_m']:g} m (after the warm-up)"]  # fmt: skip
    for topology, f in m["fleets"].items():
        followers = [r for r in f["robots"] if f["depth"][r] > 0]
        lines.append(f"== {topology} of {len(f['robots'])} (depths {f['depth']})")
        head = f"{'delay ms':>9}{'age ms':>8}" + "".join(f"{r + ' sim':>10}{r + ' theory':>11}" for r in followers)
        has_deploy = any("deployed" in row for row in f["rows"])
        if has_deploy:
            head += "".join(f"{r + ' real':>10}" for r in followers)
        lines.append(head)
        for row in f["rows"]:
            line = f"{row['delay_ms']:>9g}{row['message_age_ms']:>8g}"
            line += "".join(f"{row['simulated'][r]:>10.3f}{row['predicted'][r]:>11.3f}" for r in followers)
            if has_deploy:
                line += "".join(f"{row['deployed'][r]:>10.3f}" if "deployed" in row else f"{'':>10}" for r in followers)
            lines.append(line)
        lines.append(
            f"delay margin ({f['deepest']}, the deepest follower): simulated {f['margin_ms_simulated']} ms, "
            f"theory {f['margin_ms_predicted_exact']} ms (on this grid {f['margin_ms_predicted']} ms)"
        )
    return "\n".join(lines)
