"""``fdi campaign``: a fault-injection campaign, the measured signature tables and the confusion matrices.

Every fault kind (:data:`FAULTS`) is injected into every robot of every topology
(the paper's chain of 3, a star of 4, a ring of 5, a binary tree of 4, generated
from the paper scenario by ``fdi generate``; or ``own``, the base scenario's own
fleet), under both couplings, for a few
seeds. Each run is the scalar simulator and the default diagnoser, with
thresholds calibrated once per topology and coupling. What is reported:

- the **measured signature table** of each topology, coupling and kind: for the
  fault on robot ``j``, the fraction of runs in which robot ``i``'s reference
  residual fired after the onset (or robot ``i`` was declared ``lost``), beside the structural table derived from the
  graph, and every entry where the two disagree (the majority of runs against
  the structure);
- the **confusion matrix** of each topology and coupling: the faulty robot against
  the diagnosis (the robot isolated first, ``ambiguous`` or ``none``);
- the **identification** of each (``fdi.diagnoser.identify``): the injected kind and target against
  the faulty robot's last identification (``unidentified``, or ``none`` if it was never named), the share
  right, the share that took a sensor fault for an actuator's or the other way, the median error of
  the magnitude, and the median time from the isolation to the first right identification.
"""

from __future__ import annotations

import json
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fdi.base.fault import Fault
from fdi.base.fleets import fleet_toml
from fdi.base.loader import from_dict, loads
from fdi.base.scenario import COUPLINGS, Scenario
from fdi.diagnoser.channels import family
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import UserError
from fdi.experiments.containment import campaign_recovery, contained, format_campaign_recovery

if TYPE_CHECKING:
    from fdi.experiments.cluster import Cluster

__all__ = ["FAULTS", "FLEETS", "OWN", "CampaignSpec", "format_campaign", "run_campaign", "topology_scenario"]

#: The injected faults: kind -> (target, magnitude, end); onset at ``ONSET_S``.
FAULTS: dict[str, tuple[str, float, float | None]] = {
    "offset": ("x", 0.5, None),
    "drift": ("x", 0.1, None),
    "stuck": ("x", 0.0, None),
    "noise": ("x", 0.2, 20.0),  # a noise burst: 5 s of 0.2 m extra noise
    "actuator_loss": ("a", 0.8, None),
    "actuator_bias": ("a", 0.3, None),
    "crash": ("", 0.0, None),
}
#: The fleets (topology -> robots); the chain of 3 is the paper scenario itself.
FLEETS: dict[str, int] = {"chain": 3, "star": 4, "ring": 5, "tree": 4}
ONSET_S = 15.0
#: The topology that is the base scenario's own fleet and graph (``fdi campaign --base FILE --topologies own``).
OWN = "own"


@dataclass(frozen=True, slots=True)
class CampaignSpec:
    """What ``fdi campaign`` runs, checked when made: the base scenario, fleets, couplings, fault kinds, seeds."""

    base: Scenario
    topologies: tuple[str, ...] = tuple(FLEETS)
    couplings: tuple[str, ...] = COUPLINGS
    kinds: tuple[str, ...] = tuple(FAULTS)
    seeds: tuple[int, ...] = (1, 2)
    workers: int = 2
    #: Each run also with the recovery on (``fdi campaign --recover``): containment per kind
    #: (``fdi.experiments.containment``).
    recover: bool = False

    def __post_init__(self) -> None:
        checks = (("topologies", self.topologies, (*FLEETS, OWN)), ("couplings", self.couplings, COUPLINGS),
                  ("kinds", self.kinds, FAULTS))  # fmt: skip
        for name, given, known in checks:
            for value in given:
                if value not in known:
                    raise UserError(f"{name}: {value!r} is not one of {', '.join(known)}")
            if not given:
                raise UserError(f"{name}: expected at least one of {', '.join(known)}")
        if not self.seeds:
            raise UserError("seeds: expected a count >= 1, got 0")
        if self.workers < 1:
            raise UserError(f"workers: expected a count >= 1, got {self.workers}")


def topology_scenario(base: Scenario, topology: str, coupling: str) -> Scenario:
    """The base scenario on ``topology`` (its robots from :data:`FLEETS`; :data:`OWN`: its own) under ``coupling``,
    without faults."""
    doc = base.without_faults().as_dict() | {"coupling": coupling}
    if topology == OWN:
        return from_dict(doc, source=f"<{base.name} {coupling}>")
    text = fleet_toml(doc, topology, FLEETS[topology], f"{topology}{FLEETS[topology]}-{coupling}")
    return loads(text, source=f"<{topology} {coupling}>")


def _fault(robot: str, kind: str) -> Fault:
    target, magnitude, end = FAULTS[kind]
    return Fault(robot, kind, target, magnitude, ONSET_S, end if end is not None else float("inf"))


def _run(args: tuple[Scenario, Thresholds, str, str, int, bool]) -> dict[str, Any]:
    from fdi.agents.sim import simulate
    from fdi.diagnoser.pipeline import diagnose

    clean, thresholds, robot, kind, seed, recover = args
    scenario = replace(clean, faults=(_fault(robot, kind),)).with_seed(seed)
    trace = simulate(scenario)
    # With --recover, the same run is the recovery's "off" arm (contained simulates it once more otherwise).
    recovery = {"recovery": contained(scenario, thresholds, seed, off=trace)} if recover else {}
    _, summary = diagnose(scenario, trace.residuals_in_order(), thresholds)
    reference = {r: False for r in scenario.ids}
    innovation = {r: False for r in scenario.ids}
    for a in summary["alarms"]:
        if a["t"] >= ONSET_S and a.get("robot") in reference:
            (reference if family(a.get("channel", "")) == "reference" else innovation)[a["robot"]] = True
    for e in summary["events"]:  # a robot declared lost shows itself so, not by its residuals
        if e["kind"] == "lost" and e.get("robot") in reference:
            reference[e["robot"]] = True
    decided = [e for e in summary["events"] if e["kind"] in ("isolated", "ambiguous") and e["t"] >= ONSET_S]
    diagnosis = "none"  # the first decision after the onset, if any
    if decided:
        diagnosis = decided[0]["robot"] if decided[0]["kind"] == "isolated" else "ambiguous"
    return {"robot": robot, "kind": kind, "seed": seed, "reference": reference, "innovation": innovation,
            "diagnosis": diagnosis, "false_alarms": len(summary["false_alarms"])} | _identification(
        summary, robot, kind, decided) | recovery  # fmt: skip


def _identification(summary: dict[str, Any], robot: str, kind: str, decided: list[dict[str, Any]]) -> dict[str, Any]:
    """What the faulty robot was identified as: its last answer, the magnitude, and how long after its
    isolation the first right answer came (None: never)."""
    said = [e for e in summary["events"] if e["kind"] in ("identified", "unidentified") and e.get("robot") == robot]
    last = said[-1] if said else None
    label = "none" if last is None else last["channel"] if last["kind"] == "identified" else "unidentified"
    want = _label(kind)
    isolated = next((e["t"] for e in decided if e["kind"] == "isolated" and e.get("robot") == robot), None)
    right = next((e["t"] for e in said if e["kind"] == "identified" and e["channel"] == want), None)
    after = round(right - isolated, 3) if right is not None and isolated is not None else None
    size = last.get("size") if last is not None else None
    return {"identified": label, "magnitude": size[0] if size else None, "identified_after_s": after}


def _label(kind: str) -> str:
    """The identification a fault of campaign ``kind`` should get: ``kind:target`` (``crash``: none, it is told
    by its silence)."""
    target = FAULTS[kind][0]
    return "none" if kind in ("crash", "hang") else f"{kind}:{target}" if target else kind


def _class(label: str) -> str:
    kind = label.partition(":")[0]
    return "actuator" if kind.startswith("actuator") else "other" if kind in ("none", "unidentified") else "sensor"


def _identification_table(kinds: tuple[str, ...], runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The identification confusion matrix (injected label -> identified label -> runs) and its figures."""
    confusion: dict[str, dict[str, int]] = {}
    errors, delays, right, crossed, judged = [], [], 0, 0, 0
    for run in runs:
        want, got = _label(run["kind"]), run["identified"]
        row = confusion.setdefault(want, {})
        row[got] = row.get(got, 0) + 1
        if want == "none":
            continue
        judged += 1
        right += got == want
        crossed += {_class(want), _class(got)} == {"sensor", "actuator"}
        magnitude = FAULTS[run["kind"]][1]
        if got == want and run["magnitude"] is not None and magnitude:
            errors.append(abs(run["magnitude"] - magnitude) / magnitude)
        if run["identified_after_s"] is not None:
            delays.append(run["identified_after_s"])
    return {
        "identification": confusion,
        "identified_right": round(right / judged, 3) if judged else None,
        "sensor_actuator_confused": round(crossed / judged, 3) if judged else None,
        "magnitude_error_median": round(float(np.median(errors)), 3) if errors else None,
        "identified_after_s_median": round(float(np.median(delays)), 3) if delays else None,
    }


def _run_on(clean: Scenario, thresholds: Thresholds, recover: bool, job: tuple[str, str, int]) -> dict[str, Any]:
    """:func:`_run` as a cluster's shard: the scenario and thresholds sent once, the (robot, kind, seed) each."""
    return _run((clean, thresholds, *job, recover))


def run_campaign(spec: CampaignSpec, on_case: Any = None, cluster: Cluster | None = None) -> dict[str, Any]:
    """Every topology and coupling: calibrate, run every (robot, kind, seed), tabulate.

    The runs go to ``spec.workers`` forked processes, or to ``cluster``; they come back
    in job order either way, so the tables are the same.
    """
    from fdi.diagnoser.calibration import calibrate_scenario

    cases = [(t, c) for t in spec.topologies for c in spec.couplings]
    out: dict[str, Any] = {"kinds": {k: list(FAULTS[k][:2]) for k in spec.kinds}, "onset_s": ONSET_S,
                           "seeds": list(spec.seeds), "cases": []}  # fmt: skip
    for i, (topology, coupling) in enumerate(cases):
        clean = topology_scenario(spec.base, topology, coupling)
        thresholds = calibrate_scenario(clean, fork=True)
        jobs = [(r, k, s) for r in clean.ids for k in spec.kinds for s in spec.seeds]
        if cluster is not None:
            runs = cluster.map(_run_on, jobs, (clean, thresholds, spec.recover), name=f"campaign-{topology}-{coupling}")
        else:
            with ProcessPoolExecutor(max_workers=spec.workers, mp_context=get_context("fork")) as pool:
                runs = list(pool.map(_run, [(clean, thresholds, *job, spec.recover) for job in jobs]))
        out["cases"].append(_tabulate(clean, topology, coupling, spec.kinds, runs))
        if on_case is not None:
            on_case(i + 1, len(cases), f"{topology} {coupling}: {len(runs)} runs")
    return out


def _tabulate(
    clean: Scenario, topology: str, coupling: str, kinds: tuple[str, ...], runs: list[dict[str, Any]]
) -> dict[str, Any]:
    ids = clean.ids
    table = SignatureTable.from_inputs(ids, clean.inputs)
    reference = table.reference
    structural = {r: list(reference[j]) for j, r in enumerate(ids)}
    measured: dict[str, dict[str, list[float]]] = {}
    differences = []
    for kind in kinds:
        measured[kind] = {}
        for j, r in enumerate(ids):
            mine = [run for run in runs if run["robot"] == r and run["kind"] == kind]
            row = [round(sum(run["reference"][i] for run in mine) / len(mine), 3) for i in ids]
            measured[kind][r] = row
            for i, frac in enumerate(row):
                if (frac >= 0.5) != bool(reference[j][i]):
                    differences.append({"kind": kind, "fault_on": r, "robot": ids[i], "fired": frac,
                                        "structural": reference[j][i]})  # fmt: skip
    columns = [*ids, "ambiguous", "none"]
    confusion = {r: dict.fromkeys(columns, 0) for r in ids}
    by_kind: dict[str, dict[str, int]] = {k: {"correct": 0, "runs": 0} for k in kinds}
    for run in runs:
        confusion[run["robot"]][run["diagnosis"]] += 1
        by_kind[run["kind"]]["runs"] += 1
        by_kind[run["kind"]]["correct"] += run["diagnosis"] == run["robot"]
    return (
        {
            "topology": topology,
            "coupling": coupling,
            "robots": list(ids),
            "structural": structural,
            "measured": measured,
            "differences": differences,
            "confusion": confusion,
            "accuracy_by_kind": {k: round(v["correct"] / v["runs"], 3) for k, v in by_kind.items()},
            "false_alarms": sum(run["false_alarms"] for run in runs),
            "runs": len(runs),
        }
        | _identification_table(kinds, runs)
        | (campaign_recovery(kinds, runs) if "recovery" in runs[0] else {})
    )


def format_campaign(c: dict[str, Any]) -> str:
    lines = []
    for case in c["cases"]:
        ids = case["robots"]
        lines.append(f"== {case['topology']} of {len(ids)}, {case['coupling']} coupling: {case['runs']} runs, "
                     f"{case['false_alarms']} false alarms")  # fmt: skip
        lines.append("confusion (rows: the faulty robot; columns: the diagnosis):")
        cols = [*ids, "ambiguous", "none"]
        lines.append("  " + "fault on".ljust(10) + "".join(col.rjust(10) for col in cols))
        for r in ids:
            lines.append("  " + r.ljust(10) + "".join(str(case["confusion"][r][col]).rjust(10) for col in cols))
        acc = ", ".join(f"{k} {v:.0%}" for k, v in case["accuracy_by_kind"].items())
        lines.append(f"isolated at the faulty robot, by kind: {acc}")
        if case["differences"]:
            shown = "; ".join(
                f"{d['kind']} on {d['fault_on']}: {d['robot']} fired in {d['fired']:.0%} (structure {d['structural']})"
                for d in case["differences"][:12]
            )
            more = len(case["differences"]) - 12
            lines.append(f"measured vs structural signature: {len(case['differences'])} differences: {shown}"
                         + (f"; and {more} more" if more > 0 else ""))  # fmt: skip
        else:
            lines.append("measured signature = the structural table for every kind")
        lines += _format_identification(case) + format_campaign_recovery(case)
    return "\n".join(lines)


def _format_identification(case: dict[str, Any]) -> list[str]:
    if case.get("identified_right") is None:
        return []
    lines = ["identification (rows: the injected fault; the faulty robot's last identification, runs):"]
    for want, row in case["identification"].items():
        lines.append(f"  {want:<20} " + ", ".join(f"{got} {n}" for got, n in sorted(row.items(), key=lambda x: -x[1])))
    err, after = case["magnitude_error_median"], case["identified_after_s_median"]
    lines.append(
        f"identified right: {case['identified_right']:.0%}; sensor and actuator confused: "
        f"{case['sensor_actuator_confused']:.0%}; magnitude error (median, when right): "
        + (f"{err:.0%}" if err is not None else "-")
        + "; from isolation to the right answer (median): "
        + (f"{after:.1f} s" if after is not None else "-")
    )
    return lines


def save(c: dict[str, Any], out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "campaign.json"
    path.write_text(json.dumps(c, indent=1) + "\n")
    return path
