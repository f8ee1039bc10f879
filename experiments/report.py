"""``fdi report``: the standard experiments at a chosen size, written up as ``report/index.md``.

The set: a delay sweep on m->s1 (real deployments by default, the simulator with
``--quick``), the false alarms of the default detector over many robot-hours
(``fdi mc``), the detector comparison (``fdi compare``), the fault-injection
campaign (``fdi campaign``), the delay margin of consensus (``fdi margin``) and what the
recovery contains (``fdi mc --recover``, with a figure of the distance from the path).
Each section gives the command that reproduces it, its table and its figure; the
raw results sit beside ``index.md``. On a dask cluster (``--workers``, ``--scheduler``)
the sweep, the Monte-Carlo batches, the comparison and the campaign run their shards
there, to the same figures; the margin and the recovery run here.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fdi.base.loader import load
from fdi.errors import UserError

if TYPE_CHECKING:
    from fdi.base.scenario import Scenario
    from fdi.diagnoser.thresholds import Thresholds
    from fdi.experiments.cluster import Cluster

__all__ = ["ReportSpec", "write_report"]


@dataclass(frozen=True, slots=True)
class ReportSpec:
    """What and how big, and where.

    ``scenario`` is a file or a shipped scenario's name; ``size`` is ``thorough`` (the
    default), ``quick``, or ``tiny`` (the tests'). The figures and raw results go to
    ``out``; the page to ``page`` (default ``out/index.md``), its links relative to it.
    """

    scenario: str | Path
    out: Path
    size: str = "thorough"
    page: Path | None = None

    def __post_init__(self) -> None:
        if self.size not in ("thorough", "quick", "tiny"):
            raise UserError(f"size: expected thorough, quick or tiny, got {self.size!r}")

    @property
    def quick(self) -> bool:
        return self.size != "thorough"

    @property
    def sweep_backend(self) -> str:
        return "deploy" if self.size == "thorough" else "sim"

    @property
    def sweep_delays(self) -> tuple[float, ...]:
        return (0.0, 100.0) if self.size == "tiny" else (0.0, 50.0, 100.0, 200.0)

    @property
    def sweep_seeds(self) -> int:
        return {"thorough": 3, "quick": 2, "tiny": 1}[self.size]

    @property
    def mc_runs(self) -> int:
        return {"thorough": 1200, "quick": 200, "tiny": 16}[self.size]

    @property
    def compare_offsets(self) -> tuple[float, ...]:
        """The offsets (m) of the comparison's detection curve: two at the tests' size."""
        from fdi.experiments.detectors import OFFSETS

        return (0.1, 0.5) if self.size == "tiny" else OFFSETS

    @property
    def mc_faulty_runs(self) -> int:
        return {"thorough": 300, "quick": 100, "tiny": 8}[self.size]

    @property
    def compare_runs(self) -> tuple[int, int]:
        return {"thorough": (1200, 200), "quick": (200, 50), "tiny": (16, 8)}[self.size]

    @property
    def recovery_runs(self) -> int:
        """Seeds of the containment (each three scalar runs: fault-free, the recovery off, on)."""
        return {"thorough": 20, "quick": 6, "tiny": 2}[self.size]

    @property
    def campaign(self) -> tuple[tuple[str, ...], tuple[str, ...] | None, tuple[int, ...]]:
        """Topologies, kinds (None: all) and seeds of the campaign."""
        if self.size == "tiny":
            return ("chain",), ("offset", "crash"), (1,)
        if self.size == "quick":
            return ("chain", "star"), None, (1,)
        return ("chain", "star", "ring", "tree"), None, (1, 2)


def _bound_section(c: dict[str, Any]) -> list[str]:
    """Each fault size: every detector's delay beside Lorden's bound and the best any detector finds in time."""
    from fdi.experiments.detectors import bound_rows

    caption, header, rows = bound_rows(c)
    return [caption[0].upper() + caption[1:] + ".", "", _md_table(header, rows)]


def _recovery_section(
    scenario: Scenario, thresholds: Thresholds, runs: int, out: Path, link: Callable[[str], str]
) -> list[str]:
    """``fdi mc --recover``'s table on the report's scenario, and the distance from the path of its own seed."""
    from fdi.experiments.containment import LATE_S, containment, plot_containment

    c = containment(scenario, thresholds, list(range(10000, 10000 + runs)))
    figure = plot_containment(scenario, thresholds, out / "recovery")
    rows = [[side, _share(c[side]["contained"]), _seconds(c[side]["back_s_median"]),
             _fmt(c[side]["max_m_median"], ".3f", " m"), _fmt(c[side]["late_m_max"], ".3f", " m")]
            for side in ("off", "on") if side in c]  # fmt: skip
    return [
        "## Recovery: what the fleet's own diagnosis contains",
        "",
        f"`fdi mc {scenario.source or scenario.name} --recover --runs {runs}`: each run with the recovery off and on "
        f"(docs/recovery.md); {c['actions']} actions, {c['wrong_robot']} on a robot without a fault, "
        f"{c['false_alarms']} false alarms.",
        "",
        _md_table(
            [
                "recovery",
                "contained",
                "back (median)",
                "largest distance (median)",
                f"from {LATE_S:g} s after the fault (worst)",
            ],
            rows,
        ),
        "",
        f"![distance from the path, recovery off and on]({link('recovery/' + figure.name)})",
    ]


def _share(x: float | None) -> str:
    return f"{x:.0%}" if x is not None else "-"


def _seconds(x: float | None) -> str:
    return f"{x:.1f} s" if x is not None else "-"


def _md_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _fmt(v: float | None, spec: str = ".2f", unit: str = "") -> str:
    return "-" if v is None else f"{v:{spec}}{unit}"


def write_report(spec: ReportSpec, say: Callable[[str], None] = lambda s: None, cluster: Cluster | None = None) -> Path:
    """Run the standard set (its shards on ``cluster``, if given); return the path of the page written."""
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.campaign import CampaignSpec, run_campaign
    from fdi.experiments.campaign import save as save_campaign
    from fdi.experiments.detectors import compare, plot_comparison
    from fdi.experiments.mc import calibrate_batch, run_batch, scalar_speed
    from fdi.experiments.sweep import SweepSpec, median_of, plot_sweep, run_sweep

    out = spec.out
    out.mkdir(parents=True, exist_ok=True)
    index = spec.page or out / "index.md"
    index.parent.mkdir(parents=True, exist_ok=True)

    def link(path: str) -> str:  # a file under ``out``, as the page links it
        return os.path.relpath(out / path, index.parent)

    scenario = load(spec.scenario)
    name = str(spec.scenario)
    started = time.monotonic()
    sections = [
        f"# fdi report: {scenario.name}",
        "",
        f"{spec.size.capitalize()} run of the standard experiments on `{name}` "
        f"({len(scenario.ids)} robots, {scenario.duration:g} s at {1 / scenario.te:g} Hz), "
        f"{time.strftime('%Y-%m-%d %H:%M')}, Python {platform.python_version()} on {platform.machine()}"
        f"{'' if cluster is None else ', shards on ' + cluster.spec.where}. "
        f"Reproduce all of it with `fdi report{' --quick' if spec.quick else ''} {name}`.",
    ]

    # 1. Delay sweep
    say("1/6 delay sweep")
    edge = list(scenario.edges[:1])
    sweep_dir = out / "sweep"
    if sweep_dir.exists():
        shutil.rmtree(sweep_dir)
    sw = SweepSpec(
        Path(scenario.source).resolve(),
        spec.sweep_delays,
        tuple(scenario.seed + i for i in range(spec.sweep_seeds)),
        tuple(edge),
        sweep_dir,
        backend=spec.sweep_backend,
    )
    rows = run_sweep(sw, scenario, cluster=cluster)
    plot_sweep(rows, scenario.ids, sweep_dir)
    table_rows = []
    for d in sw.delays_ms:
        at = [r for r in rows if r["delay_ms"] == d]

        def med(robot: str, field: str, at: list[dict[str, Any]] = at) -> float | None:
            return median_of(r[field] for r in at if r["robot"] == robot)

        verdicts = {r["seed"]: r["correct"] for r in at}
        table_rows.append(
            [
                f"{d:g} ms",
                *(_fmt(med(r, "detection_delay_s"), ".2f", " s") for r in scenario.ids),
                f"{sum(verdicts.values())}/{len(verdicts)}",
                sum(r["false_alarms"] for r in at),
                _fmt(med(edge[0][1], "measured_latency_ms"), ".1f", " ms"),
            ]
        )
    src, dst = edge[0]
    delays = ",".join(f"{d:g}" for d in spec.sweep_delays)
    sections += [
        "",
        f"## Link delay on {src}->{dst} ({spec.sweep_backend} backend)",
        "",
        f"`fdi sweep {name} --delays {delays} --seeds {spec.sweep_seeds} --backend {spec.sweep_backend}`: "
        "medians over the seeds, thresholds calibrated under each delay.",
        "",
        _md_table(
            [
                "delay",
                *(f"detection {r}" for r in scenario.ids),
                "isolated",
                "false alarms",
                f"latency measured at {dst}",
            ],
            table_rows,
        ),
        "",
        f"![sweep]({link('sweep/sweep.png')})",
    ]

    # 2. False alarms over many robot-hours
    say("2/6 Monte-Carlo false alarms")
    thresholds = calibrate_batch(scenario, calibration_seeds(scenario), glr=True)  # the comparison has glr
    scalar = scalar_speed(scenario)
    clean = run_batch(scenario.without_faults(), thresholds, spec.mc_runs, scalar=scalar, cluster=cluster).as_dict()
    faulty_runs = spec.mc_faulty_runs
    faulty = None
    if scenario.faults:
        faulty = run_batch(scenario, thresholds, faulty_runs, scalar=scalar, cluster=cluster).as_dict()
    (out / "mc.json").write_text(json.dumps({"fault_free": clean, "faulty": faulty}, indent=1) + "\n")
    mc_rows = [
        [
            "fault-free",
            clean["runs"],
            clean["robot_hours"],
            clean["false_alarms"],
            clean["false_alarms_per_robot_hour"],
            "-",
            f"{clean['speedup']}x",
        ]
    ]
    if faulty is not None:
        mc_rows.append(
            [
                "the scenario's faults",
                faulty["runs"],
                faulty["robot_hours"],
                faulty["false_alarms"],
                faulty["false_alarms_per_robot_hour"],
                f"{faulty['isolated_fraction']:.1%}",
                f"{faulty['speedup']}x",
            ]
        )
    sections += [
        "",
        "## False alarms of the default detector (Monte-Carlo)",
        "",
        f"`fdi mc {name} --no-faults --runs {spec.mc_runs}` and `fdi mc {name} --runs {faulty_runs}`"
        " (seeds from 10000; thresholds from the batch calibration).",
        "",
        _md_table(
            ["runs", "count", "robot-hours", "false alarms", "per robot-hour", "isolated", "speed vs scalar"], mc_rows
        ),
    ]

    # 3. Detector comparison
    say("3/6 detector comparison")
    c_runs, f_runs = spec.compare_runs
    comparison = (
        compare(scenario, thresholds, c_runs, f_runs, offsets=spec.compare_offsets, cluster=cluster)
        if scenario.faults
        else None
    )
    if comparison is not None:
        plot_comparison(comparison, out)
        fault_robot = comparison["fault"]["robot"]
        det_rows = [
            [
                det,
                d["false_alarms_per_robot_hour"],
                _fmt(d["detection_delay_s_median"].get(fault_robot), ".2f", " s"),
                d["missed"].get(fault_robot, 0),
                _fmt(d["isolated_fraction"], ".1%"),
                _fmt(d["minimum_detectable_offset_m"], "g", " m"),
                *(" ".join(f"{p:.0%}" for p in found) for found in d["detected_within_s"].values()),
            ]
            for det, d in comparison["detectors"].items()
        ]
        sections += [
            "",
            "## Detectors compared on the same runs",
            "",
            f"`fdi compare {name}{' --quick' if spec.quick else ''}`: {c_runs} fault-free runs "
            f"({comparison['robot_hours']:.1f} robot-hours), {f_runs} runs per faulty case. Detection: an alarm at "
            f"{fault_robot} within 1, 3 or 10 s of the onset (for a noisy rule this includes chance alarms).",
            "",
            _md_table(
                [
                    "detector",
                    "false alarms per robot-hour",
                    "detection delay",
                    "missed",
                    "isolated",
                    "smallest offset found in 95 %",
                    *(
                        f"found within {h} s at " + ", ".join(f"{o:g}" for o in comparison["offsets"]) + " m"
                        for h in next(iter(comparison["detectors"].values()))["detected_within_s"]
                    ),
                ],
                det_rows,
            ),
            "",
            *_bound_section(comparison),
            "",
            f"![detectors]({link('compare.png')})",
        ]

    # 4. Delay margin (its section goes after the campaign's)
    say("4/6 delay margin")
    from fdi.experiments.margin import MarginSpec, measure_margin

    tiny = spec.size == "tiny"
    margin_delays = (0.0, 200.0, 400.0) if tiny else (0.0, 100.0, 200.0, 300.0, 400.0, 600.0, 800.0, 1000.0, 1500.0)
    deploy_at = () if spec.quick else (200.0, 600.0)
    fleets = ("chain",) if tiny else ("chain", "star")
    margin = measure_margin(scenario, MarginSpec(fleets, margin_delays, 0.5, deploy_at))
    (out / "margin.json").write_text(json.dumps(margin, indent=1) + "\n")
    margin_rows = []
    for topology, f in margin["fleets"].items():
        deepest = f["deepest"]
        for row in f["rows"]:
            real = row.get("deployed", {}).get(deepest)
            margin_rows.append(
                [
                    topology,
                    f"{row['delay_ms']:g} ms",
                    f"{row['simulated'][deepest]:.3f} m",
                    f"{row['predicted'][deepest]:.3f} m",
                    "-" if real is None else f"{real:.3f} m",
                ]
            )
    margins = "; ".join(
        f"{t}: {f['margin_ms_simulated']} ms simulated, {f['margin_ms_predicted_exact']} ms by the theory"
        for t, f in margin["fleets"].items()
    )
    margin_section = [
        "## Consensus under delay: the delay margin",
        "",
        f"`fdi margin{' --deploy-at 200,600' if deploy_at else ''}`: the same delay on every edge; the deepest "
        "follower's RMS distance from its place on the path after the warm-up, simulated, predicted (it runs its "
        "depth times a message's age late: ceil(delay / te) + 1 steps) and, where given, deployed. A follower stops "
        f"tracking beyond {margin['criterion_m']:g} m. Margins: {margins}.",
        "",
        _md_table(["fleet", "delay", "simulated", "theory", "real deployment"], margin_rows),
    ]

    # 5. Campaign
    say("5/6 fault-injection campaign")
    topologies, kinds, camp_seeds = spec.campaign
    camp = CampaignSpec(scenario, topologies=topologies, seeds=camp_seeds)
    campaign = run_campaign(camp if kinds is None else replace(camp, kinds=kinds), cluster=cluster)
    save_campaign(campaign, out)
    camp_rows = []
    for case in campaign["cases"]:
        correct = sum(case["confusion"][r][r] for r in case["robots"])
        camp_rows.append(
            [
                case["topology"],
                case["coupling"],
                case["runs"],
                f"{correct / case['runs']:.0%}",
                ", ".join(f"{k} {v:.0%}" for k, v in case["accuracy_by_kind"].items()),
                len(case["differences"]),
                case["false_alarms"],
                _share(case.get("identified_right")),
                _share(case.get("sensor_actuator_confused")),
                _share(case.get("magnitude_error_median")),
                f"{case['identified_after_s_median']:.1f} s"
                if case.get("identified_after_s_median") is not None
                else "-",
            ]
        )
    # 6. Recovery (its section goes after the campaign's)
    say("6/6 recovery: containment, off and on")
    recovery_section = _recovery_section(scenario, thresholds, spec.recovery_runs, out, link)

    sections += [
        "",
        "## Fault-injection campaign",
        "",
        f"`fdi campaign{' --quick' if spec.quick else ''} --base {name}`: every fault kind on every robot, "
        f"{len(camp_seeds)} seed(s); the confusion matrices and measured signature tables are in `campaign.json`.",
        "",
        _md_table(
            [
                "topology",
                "coupling",
                "runs",
                "isolated at the faulty robot",
                "by kind",
                "measured-vs-structural differences",
                "false alarms",
                "identified right",
                "sensor/actuator confused",
                "magnitude error (median)",
                "isolation to identification (median)",
            ],
            camp_rows,
        ),
        "",
        "",
        *margin_section,
        "",
        *recovery_section,
        "",
        f"Written in {time.monotonic() - started:.0f} s.",
    ]
    index.write_text("\n".join(sections) + "\n")
    return index
