"""``fdi compare``: the detectors on the same residual streams, with the Monte-Carlo batch.

For each detector (the paper's per-sample 3-sigma rule, persistence, CUSUM with
chi-square, and the default ``isum``, CUSUM with chi-square and window sums of the
innovations), under the scenario's decision rule: false alarms per robot-hour on fault-free runs, detection
delay, missed detections and isolation with the scenario's fault, the detection
probability against the offset's size, the minimum detectable offset (the smallest
offset detected at the faulty robot in 95 % of runs within 1 s), and an ROC curve
(false alarms per robot-hour against that detection probability at 0.1 m) traced by
each detector's own threshold parameter. Every detector judges the same batch
runs (:func:`fdi.experiments.mc.run_variants`): the comparison is paired.

Beside each detector's measured delays (median and worst, per offset) stands the
bound no detector can beat at its measured false-alarm rate: Lorden's, from the
residuals' own statistics (:mod:`fdi.experiments.bound`).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fdi.base.fault import Fault
from fdi.base.scenario import DETECTORS, DiagnoserSettings, Scenario
from fdi.diagnoser.thresholds import Thresholds
from fdi.errors import ScenarioError, UserError
from fdi.experiments.bound import arl_samples, bounds
from fdi.experiments.mc import BatchResult, run_batches, scalar_speed

if TYPE_CHECKING:
    from fdi.experiments.cluster import Cluster

__all__ = ["OFFSETS", "ROC", "compare", "format_comparison", "parse_offsets", "plot_comparison"]

#: Offsets (m) of the detection-probability curve.
OFFSETS = (0.02, 0.05, 0.07, 0.1, 0.15, 0.2, 0.3, 0.5)
#: Each detector's threshold parameter and the values its ROC curve goes through.
ROC: dict[str, tuple[str, tuple[float, ...]]] = {
    "paper": ("sigma", (3.0, 3.5, 4.0, 4.5, 5.0, 6.0)),
    "persistence": ("persistence", (1, 2, 3, 5, 8, 13, 21)),
    "cusum": ("cusum_h", (5.0, 10.0, 20.0, 40.0, 80.0, 160.0)),
    "isum": ("isum_h", (5.0, 10.0, 15.0, 20.0, 30.0, 40.0)),
    "glr": ("glr_h", (12.0, 14.0, 16.0, 17.0, 18.0, 19.0, 24.0)),
}
#: Detected "in time": at the faulty robot within this many seconds of the onset.
IN_TIME_S = 1.0
#: Horizons (s) of the detection fractions per offset (``detected_within_s``), and of the bound's.
HORIZONS_S = (IN_TIME_S, 3.0, 10.0)
#: The offset (m) the ROC curves are traced at.
ROC_OFFSET = 0.1


def parse_offsets(text: str) -> tuple[float, ...]:
    """``"0.05,0.1"`` -> ``(0.05, 0.1)``: the detection curve's offsets in metres, each finite and > 0."""
    from fdi.experiments.sweep import parse_numbers  # here: the sweep module imports the deployments

    return parse_numbers(text, "offsets", "metres", positive=True)


def _variants(base: DiagnoserSettings) -> list[tuple[str, float | None, DiagnoserSettings]]:
    """(detector, ROC value or None for its default, settings) for every detector and ROC point."""
    out: list[tuple[str, float | None, DiagnoserSettings]] = []
    for det in DETECTORS:
        out.append((det, None, replace(base, detector=det)))
        param, values = ROC[det]
        for v in values:
            value = int(v) if param == "persistence" else float(v)
            out.append((det, float(v), replace(base, detector=det, **{param: value})))  # type: ignore[arg-type]
    return out


def _in_time(result: BatchResult, robot: str, horizon: float = IN_TIME_S) -> float:
    return sum(1 for d in result.detection_delays[robot] if d <= horizon) / result.runs


def _within(results: list[BatchResult], robot: str) -> dict[str, list[float]]:
    """Per horizon of :data:`HORIZONS_S`, the fraction of runs found at ``robot`` within it, per offset."""
    return {f"{h:g}": [_in_time(r, robot, h) for r in results] for h in HORIZONS_S}


def _delays(result: BatchResult, robot: str) -> dict[str, float | int | None]:
    """The median and worst delay of the runs that found the fault at ``robot``, and how many did not."""
    found = sorted(result.detection_delays[robot])
    median = round(found[len(found) // 2], 4) if found else None
    return {"median": median, "worst": round(found[-1], 4) if found else None, "missed": result.runs - len(found)}


def compare(
    scenario: Scenario,
    thresholds: Thresholds,
    clean_runs: int = 1200,
    faulty_runs: int = 200,
    on_step: Any = None,
    offsets: tuple[float, ...] = OFFSETS,
    cluster: Cluster | None = None,
    bound_runs: int = 16,
) -> dict[str, Any]:
    """Run the comparison; return ``{"detectors": {name: {...}}, "roc": {...}, "offsets": [...], "bound": ...}``.

    ``offsets`` are the sizes of the detection-probability curve; the ROC curves are
    traced at :data:`ROC_OFFSET`, which is always among them. With ``cluster``, each
    batch's shards run on it (the same figures, to the bit). ``bound_runs``: the
    fault-free batch runs the bound's noise statistics are measured on.
    """
    offsets = tuple(sorted({*offsets, ROC_OFFSET}))
    if clean_runs < 1 or faulty_runs < 1:
        raise UserError(f"runs, faulty_runs: expected counts >= 1, got {clean_runs} and {faulty_runs}")
    if not scenario.faults:
        raise ScenarioError("fdi compare: the scenario needs a fault (a sensor offset) to measure detection with")
    fault = scenario.faults[0]
    if fault.kind != "offset" or fault.target not in ("x", "y"):
        raise ScenarioError(f"fdi compare: the scenario's fault must be a sensor offset, not {fault.kind}")
    variants = _variants(scenario.diagnoser)
    settings = [v[2] for v in variants]
    steps = 3 + len(offsets)
    done = 0

    def step(what: str) -> None:
        nonlocal done
        done += 1
        if on_step is not None:
            on_step(done, steps, what)

    # Detection is compared, not identification: naming every variant's isolated robot of every faulty batch
    # would take most of the time (measured: 2.6 times the whole of --quick). fdi mc and campaign identify.
    thresholds = replace(thresholds, signatures={})
    scalar = scalar_speed(scenario)  # once: every batch below is compared with the same scalar run
    sized = [replace(scenario, faults=(Fault(fault.robot, "offset", fault.target, o, fault.start),)) for o in offsets]
    batches = [(scenario.without_faults(), clean_runs, 20_000), (scenario, faulty_runs, 30_000)]
    batches += [(s, faulty_runs, 40_000) for s in sized]
    said = [f"{clean_runs} fault-free runs", f"{faulty_runs} runs with {fault.kind} {fault.magnitude:g} on "
            f"{fault.robot}.{fault.target}", *(f"offset {o:g} m: {faulty_runs} runs" for o in offsets)]  # fmt: skip
    results = run_batches(batches, thresholds, settings, scalar, cluster, on_batch=lambda i: step(said[i]))
    clean, faulty = results[0], results[1]
    by_offset: dict[float, list[BatchResult]] = dict(zip(offsets, results[2:], strict=True))
    out: dict[str, Any] = {
        "scenario": scenario.name,
        "fault": fault.as_dict(),
        "clean_runs": clean_runs,
        "faulty_runs": faulty_runs,
        "robot_hours": round(clean[0].robot_hours, 3),
        "detector": scenario.diagnoser.detector,
        "te": scenario.te,
        "robots": len(scenario.ids),
        "in_time_s": IN_TIME_S,
        "offsets": list(offsets),
        "detectors": {},
        "roc": {},
    }
    for i, (det, roc_value, _) in enumerate(variants):
        fa = clean[i].false_alarms / clean[i].robot_hours
        p_roc = _in_time(by_offset[ROC_OFFSET][i], fault.robot)
        sized_i = [by_offset[o][i] for o in offsets]
        if roc_value is not None:
            point = {"value": roc_value, "false_alarms": clean[i].false_alarms,
                     "false_alarms_per_robot_hour": round(fa, 4), "detected_in_time": p_roc,
                     "detected_within_s": _within(sized_i, fault.robot)}  # fmt: skip
            out["roc"].setdefault(det, {"parameter": ROC[det][0], "points": []})["points"].append(point)
            continue
        curve = [_in_time(by_offset[o][i], fault.robot) for o in offsets]
        mdo = next((o for o, p in zip(offsets, curve, strict=True) if p >= 0.95), None)
        d = faulty[i].as_dict()
        out["detectors"][det] = {
            "false_alarms": clean[i].false_alarms,
            "false_alarms_per_robot_hour": round(fa, 4),
            "detection_delay_s_median": d["detection_delay_s_median"],
            "missed": d["missed"],
            "isolated_fraction": d["isolated_fraction"],
            "detected_in_time_by_offset": curve,
            "detected_within_s": _within(sized_i, fault.robot),
            "delay_s_by_offset": [_delays(by_offset[o][i], fault.robot) for o in offsets],
            "minimum_detectable_offset_m": mdo,
        }
    n = len(scenario.ids)
    gammas = {d: arl_samples(out["detectors"][d]["false_alarms"], clean[0].robot_hours, n, scenario.te)
              for d in out["detectors"]}  # fmt: skip
    out["bound"] = bounds(scenario, fault, offsets, gammas, HORIZONS_S, bound_runs)
    step(f"the bound, on {bound_runs} fault-free runs' residual statistics")
    return out


def format_comparison(c: dict[str, Any]) -> str:
    f = c["fault"]
    lines = [
        f"{c['scenario']}: {c['clean_runs']} fault-free runs ({c['robot_hours']:.1f} robot-hours), "
        f"{c['faulty_runs']} runs per faulty case; fault {f['kind']} {f.get('magnitude', '')} on {f['robot']}."
        f"{f.get('target', '')} at t = {f['start']:g} s",
        f"{'detector':<12}{'false al./rh':>13}{'delay at ' + f['robot']:>12}{'missed':>8}{'isolated':>10}"
        f"{'MDO (95 %, 1 s)':>17}",
    ]
    for det, d in c["detectors"].items():
        delay = d["detection_delay_s_median"].get(f["robot"])
        mdo = d["minimum_detectable_offset_m"]
        iso = d["isolated_fraction"]
        lines.append(
            f"{det:<12}{d['false_alarms_per_robot_hour']:>13.3f}"
            + (f"{delay:>11.2f}s" if delay is not None else f"{'-':>12}")
            + f"{d['missed'].get(f['robot'], 0):>8}"
            + (f"{iso:>10.1%}" if iso is not None else f"{'-':>10}")
            + (f"{mdo:>15g} m" if mdo is not None else f"{'> ' + str(max(c['offsets'])) + ' m':>17}")
        )
    for horizon in next(iter(c["detectors"].values()))["detected_within_s"]:
        lines.append("detected at " + f["robot"] + f" within {horizon} s, by offset (m): "
                     + "  ".join(f"{o:g}" for o in c["offsets"]))  # fmt: skip
        for det, d in c["detectors"].items():
            lines.append(f"  {det:<12}" + "  ".join(f"{p:.0%}" for p in d["detected_within_s"][horizon]))
    if "bound" in c:
        lines += _bound_lines(c)
    return "\n".join(lines)


def bound_rows(c: dict[str, Any]) -> tuple[str, list[str], list[list[str]]]:
    """The measured delays beside the bound, per offset: a caption, the header and the rows (text and report)."""
    b, robot, rate = c["bound"], c["fault"]["robot"], c["detector"]

    def cell(x: float | None) -> str:
        return f"{x:.2f}" if x is not None else "-"

    horizons = " / ".join(f"{h:g}" for h in b["horizons_s"])
    caption = (
        f"delay at {robot} (s) after the onset: median / worst of the runs that found it there (missed), each "
        f"detector with its false alarms in {c['robot_hours']:g} fault-free robot-hours; "
        f"Lorden's delay at {rate}'s false-alarm rate (log ARL {b['log_arl'][rate]:g} nats) on {robot}'s "
        f"innovation / with its followers' reference residuals; and the most often any detector can find the "
        f"offset within {horizons} s on all of them (Neyman-Pearson; fdi.experiments.bound)"
    )
    named = [f"{det} ({d['false_alarms']} false alarms)" for det, d in c["detectors"].items()]
    header = ["offset", *named, "Lorden's delay", f"best within {horizons} s"]
    rows = []
    for j, o in enumerate(c["offsets"]):
        measured = [d["delay_s_by_offset"][j] for d in c["detectors"].values()]
        delays = [f"{cell(m['median'])} / {cell(m['worst'])} ({m['missed']})" for m in measured]
        lorden = f"{cell(b['robot']['delay_s'][rate][j])} / {cell(b['fleet']['delay_s'][rate][j])}"
        best = " / ".join(f"{b['fleet']['detected_within'][f'{h:g}'][rate][j]:.0%}" for h in b["horizons_s"])
        rows.append([f"{o:g} m", *delays, lorden, best])
    return caption, header, rows


def _bound_lines(c: dict[str, Any]) -> list[str]:
    """:func:`bound_rows` as fixed-width text."""
    caption, header, rows = bound_rows(c)
    widths = [max(len(r[i]) for r in [header, *rows]) + 2 for i in range(len(header))]
    return [caption] + ["  " + "".join(x.ljust(w) for x, w in zip(r, widths, strict=True)).rstrip()
                        for r in [header, *rows]]  # fmt: skip


def plot_comparison(c: dict[str, Any], out: Path) -> Path:
    """``compare.png``: ROC curves and detection probability against the offset."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (roc, size, delay) = plt.subplots(1, 3, figsize=(17, 4.8))
    for det, curve in c["roc"].items():
        pts = sorted(curve["points"], key=lambda p: p["false_alarms_per_robot_hour"])
        xs = [max(p["false_alarms_per_robot_hour"], 1e-3) for p in pts]
        ys = [p["detected_in_time"] for p in pts]
        roc.plot(xs, ys, marker="o", label=f"{det} ({curve['parameter']})")
        for p, x, y in zip(pts, xs, ys, strict=True):
            roc.annotate(f"{p['value']:g}", (x, y), textcoords="offset points", xytext=(3, 3), fontsize=7)
    if "bound" in c:  # the best any detector finds within in_time at each rate: Lorden's, on the robot's innovation
        import numpy as np

        from fdi.experiments.bound import best_probability, window_alpha

        k = c["bound"]["robot"]["kl_per_m2"][f"{c['in_time_s']:g}"] * ROC_OFFSET**2
        rates = np.logspace(-3, 2, 60)
        gamma = 3600.0 / (c["te"] * rates * c["robots"])
        best = [best_probability(k, window_alpha(c["in_time_s"], g, c["te"])) for g in gamma]
        roc.plot(rates, best, "k--", lw=1, label="bound (its innovation)")
    roc.set_xscale("log")
    roc.set(title=f"ROC at a {ROC_OFFSET:g} m offset (0 false alarms drawn at 1e-3)",
            xlabel="false alarms per robot-hour", ylabel=f"detected within {c['in_time_s']:g} s")  # fmt: skip
    roc.legend()
    for det, d in c["detectors"].items():
        size.plot(c["offsets"], d["detected_in_time_by_offset"], marker="o", label=det)
    size.axhline(0.95, color="k", ls="--", lw=1)
    size.set_xscale("log")
    size.set_xticks(c["offsets"], [f"{o:g}" for o in c["offsets"]])
    size.minorticks_off()
    size.set(title="detection probability against offset (defaults)", xlabel="offset (m)",
             ylabel=f"detected at the faulty robot within {c['in_time_s']:g} s")  # fmt: skip
    size.legend()
    robot = c["fault"]["robot"]
    for det, d in c["detectors"].items():
        pts = [(o, m["median"]) for o, m in zip(c["offsets"], d["delay_s_by_offset"], strict=True) if m["median"]]
        if pts:
            delay.plot(*zip(*pts, strict=True), marker="o", label=f"{det} (median)")
    if "bound" in c:
        rate = c["detector"]
        for family, style in (("robot", "k--"), ("fleet", "k:")):
            pts = [(o, max(s, c["te"])) for o, s in zip(c["offsets"], c["bound"][family]["delay_s"][rate],
                                                        strict=True) if s is not None]  # fmt: skip
            if pts:
                delay.plot(*zip(*pts, strict=True), style, label=f"bound, {family} ({rate}'s rate)")
    delay.set_xscale("log")
    delay.set_yscale("log")
    delay.set_xticks(c["offsets"], [f"{o:g}" for o in c["offsets"]])
    delay.minorticks_off()
    delay.set(title=f"delay at {robot} against the bound", xlabel="offset (m)", ylabel="seconds after the onset")
    if delay.get_legend_handles_labels()[0]:  # nothing found, nor any bound, in a run too short for its fault
        delay.legend(fontsize=7)
    fig.tight_layout()
    path = out / "compare.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    (out / "compare.json").write_text(json.dumps(c, indent=1) + "\n")
    return path
