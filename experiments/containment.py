"""Containment: how far a fault takes the fleet off its path, with the recovery on and off (``fdi mc --recover``).

Each run is simulated with its seed as it is, and with ``[recovery] enabled``, the diagnoser
stepped with the simulator (``fdi.diagnoser.pipeline.Online``); with ``--wmsr``, also under
W-MSR resilient consensus (``[graph] consensus = "wmsr"``), without recovery. The first two
take the in-neighbours' mean whatever the scenario says, so the three share the graph. The recovery acts
only on what a diagnosis isolates, so the batch of ``fdi mc``, which steps no diagnoser, cannot
carry it: these runs are the scalar simulator's, on a pool of processes.

Per run and robot, the distance ``d(t)`` of the body from its place on the path (the nominal
state plus its formation offset). Its *band* is the largest ``d`` of the same seed's fault-free
run after the warmup: the robot's own fault-free error (its mean + 3 to 4 sigma; a band from
``mean + 3 std`` of ten seconds is crossed by the fault-free run itself). Then:

- ``max_m``: the largest ``d`` of any robot after the fault, ``late_m`` from :data:`LATE_S` after it,
  ``late_healthy_m`` the same of the robots without a fault (what W-MSR protects);
- ``back_s``: from the fault to the time after which every body stays within its band, to the
  end; None when one is still outside it in the run's last :data:`HOLD_S` seconds (not contained);
- the actions: each ``recovered`` event, and those on a robot with no fault (``wrong_robot``), or
  on a kind and target other than the robot's fault (``wrong_kind``).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from fdi.agents.sim import simulate
from fdi.base.graph import Consensus
from fdi.base.scenario import Scenario
from fdi.base.trace import Trace
from fdi.diagnoser.calibration import _context
from fdi.diagnoser.drives import nominal
from fdi.diagnoser.pipeline import Online
from fdi.diagnoser.summary import summarize
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import UserError
from fdi.experiments.progress import Progress

__all__ = [
    "HOLD_S",
    "LATE_S",
    "campaign_recovery",
    "contained",
    "containment",
    "distances",
    "format_campaign_recovery",
    "format_containment",
    "plot_containment",
    "run_contained",
]  # fmt: skip

#: A run is contained if every body is within its band for at least this long before the end (s).
HOLD_S = 2.0
#: ``late_m``: the largest distance from this long after the fault to the end (the recovery issue's 7 s).
LATE_S = 7.0
#: A fleet this large is stepped as one robot host (``fdi.agents.hostcore``: the scalar cores' run to 1e-9, the
#: recovery's actions included), at a fraction of the cost per robot-step.
HOSTED_FROM = 10


def _simulate(scenario: Scenario, on_step: Online | None = None) -> Trace:
    """:func:`simulate`, in one host from :data:`HOSTED_FROM` robots on."""
    hosted = len(scenario.ids) if len(scenario.ids) >= HOSTED_FROM else None
    return simulate(scenario, on_step=on_step, robots_per_host=hosted)


def distances(scenario: Scenario, trace: Trace) -> tuple[np.ndarray, np.ndarray]:
    """Times ``(n,)`` and each robot's distance from its place on the path ``(n, robots)`` (m). A robot that stopped
    stepping (a crash, a hang) is where its body last was."""
    t = max((trace.robots[r].t() for r in scenario.ids), key=len)
    out = np.empty((len(t), len(scenario.ids)))
    for j, spec in enumerate(scenario.robots):
        own = trace.robots[spec.id]
        at = np.clip(np.searchsorted(own.t(), t + 1e-9, side="right") - 1, 0, None)
        x = own.x()[at]
        out[:, j] = np.hypot(*(x[:, :2] - nominal(scenario.path, spec.offset, t)[:, :2]).T)
    return t, out


def _figures(scenario: Scenario, trace: Trace, t_fault: float, band: np.ndarray) -> dict[str, Any]:
    t, d = distances(scenario, trace)
    after = t >= t_fault
    late = t >= t_fault + LATE_S
    faulty = {f.robot for f in scenario.faults}
    healthy = [j for j, r in enumerate(scenario.ids) if r not in faulty]
    worst_healthy = float(d[late][:, healthy].max()) if late.any() and healthy else None
    outside = np.nonzero(after & (d > band).any(axis=1))[0]
    back_at = float(t[outside[-1]] + scenario.te) if len(outside) else t_fault
    back = back_at - t_fault if back_at <= scenario.duration - HOLD_S else None
    return {"max_m": round(float(d[after].max()), 4), "late_m": round(float(d[late].max()), 4) if late.any() else None,
            "late_healthy_m": None if worst_healthy is None else round(worst_healthy, 4),
            "back_s": None if back is None else round(back, 3)}  # fmt: skip


def run_contained(args: tuple[Scenario, Thresholds, int, int]) -> dict[str, Any]:
    """One seed's run with the recovery off and on (and, ``f`` > 0, under W-MSR with that ``f``, without recovery):
    its figures and the recovery's actions (:func:`contained`)."""
    return contained(*args)


def contained(
    scenario: Scenario, thresholds: Thresholds, seed: int, f: int = 0, off: Trace | None = None
) -> dict[str, Any]:
    """:func:`run_contained`; ``off``: the run with the recovery off, when the caller has simulated it already."""
    sc = replace(scenario.with_seed(seed), recovery=False)
    on = replace(sc, recovery=True)
    online = Online(on, thresholds)
    trace_on = _simulate(on, online)
    online.diagnoser.finish()
    d = online.diagnoser
    summary = summarize(d.table, on.faults, d.events, d.alarm_onsets)
    faults = [f for f in on.faults if f.explains_alarms]
    t_fault = min((f.start for f in faults), default=math.inf)
    faulty = {f.robot: f"{f.kind}:{f.target}" for f in faults}
    actions = [a for a in summary["recovered"] if a["action"].startswith("accommodate ")]
    out: dict[str, Any] = {
        "seed": seed,
        "actions": [f"{a['robot']} {a['action']} at {a['t']:g} s" for a in summary["recovered"]],
        "wrong_robot": sum(a["robot"] not in faulty for a in actions),
        "wrong_kind": sum(a["robot"] in faulty and a["action"].split()[1] != faulty[a["robot"]] for a in actions),
        "false_alarms": len(summary["false_alarms"]),
    }
    if math.isfinite(t_fault):
        clean = sc.without_faults()
        t, free = distances(clean, _simulate(clean))
        band = free[t >= sc.diagnoser.warmup].max(axis=0)
        out["off"] = _figures(sc, _simulate(sc) if off is None else off, t_fault, band)
        out["on"] = _figures(on, trace_on, t_fault, band)
        if f:
            w = replace(sc, consensus=Consensus("wmsr", f))
            t, free = distances(w, _simulate(w.without_faults()))
            out["wmsr"] = _figures(w, _simulate(w), t_fault, free[t >= sc.diagnoser.warmup].max(axis=0))
    return out


def containment(
    scenario: Scenario, thresholds: Thresholds, seeds: list[int], workers: int | None = None, wmsr: int = 0
) -> dict[str, Any]:
    """``fdi mc --recover``: every seed's :func:`run_contained`, and the share contained with and without (and, with
    ``wmsr`` = f > 0, under W-MSR: ``fdi mc --recover --wmsr``)."""
    short = [r for r in scenario.ids if 0 < len(scenario.in_neighbours(r)) < 2 * wmsr + 1] if wmsr else []
    if short:
        raise UserError(
            f"--wmsr: W-MSR with f = {wmsr} needs every follower to receive from {2 * wmsr + 1} robots; "
            f"{short[0]} receives from {len(scenario.in_neighbours(short[0]))} (fdi generate robust N)"
        )
    workers = workers or min(len(seeds), os.cpu_count() or 1)
    jobs = [(scenario, thresholds, s, wmsr) for s in seeds]
    with Progress(len(seeds), "runs") as bar:
        if workers <= 1:
            runs = []
            for job in jobs:
                runs.append(run_contained(job))
                bar(len(runs), len(jobs), f"seed {job[2]}")
        else:
            with ProcessPoolExecutor(max_workers=workers, mp_context=_context()) as pool:
                runs = []
                for r in pool.map(run_contained, jobs):
                    runs.append(r)
                    bar(len(runs), len(jobs), f"seed {r['seed']}")
    faulty = [r for r in runs if "on" in r]
    out: dict[str, Any] = {
        "scenario": scenario.name,
        "runs": len(runs),
        "faults": [f.as_dict() for f in scenario.faults],
        "actions": sum(len(r["actions"]) for r in runs),
        "wrong_robot": sum(r["wrong_robot"] for r in runs),
        "wrong_kind": sum(r["wrong_kind"] for r in runs),
        "false_alarms": sum(r["false_alarms"] for r in runs),
    }
    for side in ("off", "on", "wmsr"):
        if not faulty or side not in faulty[0]:
            break
        backs = [r[side]["back_s"] for r in faulty]
        within = [b for b in backs if b is not None]
        out[side] = {
            "contained": round(len(within) / len(faulty), 4),
            "back_s_median": round(float(np.median(within)), 3) if within else None,
            "max_m_median": round(float(np.median([r[side]["max_m"] for r in faulty])), 4),
            "late_m_max": max((r[side]["late_m"] for r in faulty if r[side]["late_m"] is not None), default=None),
            "late_healthy_m_max": max(
                (r[side]["late_healthy_m"] for r in faulty if r[side]["late_healthy_m"] is not None), default=None
            ),
        }
    out["per_run"] = runs
    return out


def format_containment(out: dict[str, Any]) -> str:
    """What ``fdi mc --recover`` prints."""
    lines = [f"{out['runs']} runs of {out['scenario']}, recovery off and on (the scalar simulator, seed by seed)"]
    for side, name in (("off", "without recovery"), ("on", "with recovery"), ("wmsr", "W-MSR, no recovery")):
        if side in out:
            s = out[side]
            back = f"{s['back_s_median']:.2f} s" if s["back_s_median"] is not None else "-"
            lines.append(f"{name}: contained {s['contained']:.0%} (every body back within its fault-free error, "
                         f"and staying), back after {back} (median), largest distance {s['max_m_median']:.3f} m "
                         f"(median), {s['late_m_max']:.3f} m from {LATE_S:g} s after the fault (worst), "
                         f"{s['late_healthy_m_max'] or 0.0:.3f} m the robots without a fault")  # fmt: skip
    lines.append(f"actions: {out['actions']}, on a robot without a fault {out['wrong_robot']}, on the wrong kind "
                 f"{out['wrong_kind']}; false alarms {out['false_alarms']}")  # fmt: skip
    return "\n".join(lines)


def campaign_recovery(kinds: tuple[str, ...], runs: list[dict[str, Any]]) -> dict[str, Any]:
    """``fdi campaign --recover``: per fault kind, each run's :func:`run_contained` (in ``run["recovery"]``) summed
    with the recovery off and on: the share contained, the largest distance (median), the robots without a fault
    from :data:`LATE_S` after it (worst), and the actions (on a robot without a fault: ``wrong_robot``)."""
    table: dict[str, Any] = {}
    for kind in kinds:
        mine = [r["recovery"] for r in runs if r["kind"] == kind and "on" in r["recovery"]]
        if not mine:
            continue
        row: dict[str, Any] = {"runs": len(mine)}
        for side in ("off", "on"):
            healthy = [m[side]["late_healthy_m"] for m in mine if m[side]["late_healthy_m"] is not None]
            row[side] = {"contained": round(sum(m[side]["back_s"] is not None for m in mine) / len(mine), 3),
                         "max_m_median": round(float(np.median([m[side]["max_m"] for m in mine])), 3),
                         "late_healthy_m_max": round(max(healthy), 3) if healthy else None}  # fmt: skip
        row |= {k: sum(len(m["actions"]) if k == "actions" else m[k] for m in mine)
                for k in ("actions", "wrong_robot", "wrong_kind", "false_alarms")}  # fmt: skip
        table[kind] = row
    return {"recovery": table, "recovery_wrong_robot": sum(row["wrong_robot"] for row in table.values())}


def format_campaign_recovery(case: dict[str, Any]) -> list[str]:
    """The lines ``fdi campaign --recover`` adds to a case."""
    if "recovery" not in case:
        return []
    lines = [f"recovery, off -> on (contained; largest distance, median; robots without a fault from {LATE_S:g} s "
             "after it, worst; actions):"]  # fmt: skip
    for kind, row in case["recovery"].items():
        off, on = row["off"], row["on"]

        def m(v: float | None) -> str:
            return "-" if v is None else f"{v:.2f}"

        lines.append(f"  {kind:<14} {off['contained']:.0%} -> {on['contained']:.0%}; {m(off['max_m_median'])} -> "
                     f"{m(on['max_m_median'])} m; {m(off['late_healthy_m_max'])} -> {m(on['late_healthy_m_max'])} m; "
                     f"{row['actions']} actions, {row['wrong_robot']} on a robot without a fault")  # fmt: skip
    return lines


def plot_containment(scenario: Scenario, thresholds: Thresholds, out: Path) -> Path:
    """``containment.png``: each robot's distance from its place on the path over time, the recovery off (dashed)
    and on (solid), for ``scenario``'s own seed and faults."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    off = replace(scenario, recovery=False)
    on = replace(scenario, recovery=True)
    online = Online(on, thresholds)
    traces = {"off": simulate(off), "on": simulate(on, on_step=online)}
    fig, ax = plt.subplots(figsize=(9, 4.5))
    top = 0.0
    for j, robot in enumerate(scenario.ids):
        for side, style in (("off", "--"), ("on", "-")):
            t, d = distances(scenario, traces[side])
            ax.plot(t, d[:, j], style, color=f"C{j}", label=f"{robot}, recovery {side}")
            top = max(top, float(d[:, j].max()))
    for f in scenario.faults:
        ax.axvline(f.start, color="grey", lw=0.8)
    if top > 3.0:  # a stuck sensor or a crash takes a body metres away: the 0.1 m that matter stay readable
        ax.set_yscale("symlog", linthresh=1.0)
    ax.set(title=f"{scenario.name}: distance from the path, recovery off and on", xlabel="t (s)", ylabel="m")
    ax.set_ylim(bottom=0.0)
    ax.legend(ncol=2, fontsize=8)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "containment.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
