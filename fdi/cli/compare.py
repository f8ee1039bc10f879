"""``fdi compare``: the detectors judged on the same Monte-Carlo runs."""

from __future__ import annotations

import argparse

HELP = "compare the detectors on the same Monte-Carlo runs: false alarms, delay, ROC, smallest offset"
DESCRIPTION = (
    "With the Monte-Carlo batch (fdi mc), judge the same runs with the paper's per-sample rule, persistence, CUSUM, "
    "the default isum (CUSUM plus window sums of the innovations) and glr (isum plus a likelihood-ratio test "
    "matched to an offset), under the scenario's decision rule: false alarms per robot-hour (fault-free runs), "
    "detection delay, misses and isolation (the scenario's sensor offset), detection probability within 1, 3 and "
    "10 s against the offset's size (0.02-0.5 m), the smallest offset detected in 95 % of runs within 1 s, ROC "
    "curves traced by each detector's threshold, and beside every delay the bound no detector can beat at its "
    "false-alarm rate. Writes OUT/compare.json and OUT/compare.png."
)
EPILOG = "example: fdi compare paper --quick   (about a minute)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from fdi.cli.options import SCENARIO_HELP, add_detector

    p.add_argument("scenario", help=SCENARIO_HELP + ", with a sensor offset fault")
    p.add_argument("--runs", type=int, default=1200, help="fault-free runs (default 1200: 25 robot-hours)")
    p.add_argument("--faulty-runs", type=int, default=200, help="runs per faulty case (default 200)")
    p.add_argument("--quick", action="store_true", help="200 fault-free and 50 faulty runs per case")
    p.add_argument("--offsets", metavar="M,M,...", help="the detection curve's offsets in m (default "
                   "0.02,0.05,0.07,0.1,0.15,0.2,0.3,0.5; 0.1, the ROC's, is always one): a batch each")  # fmt: skip
    p.add_argument("--fault-on", metavar="ROBOT", help="move the scenario's fault to ROBOT")
    add_detector(p, detector=False)
    p.add_argument("-o", "--output", metavar="DIR", help="default: RUNS_DIR/compare-<scenario>")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object")
    from fdi.cli.options import add_cluster, add_resume

    add_cluster(p)
    add_resume(p, "OUT/shards")


def main(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from fdi.api import compare
    from fdi.cli.options import cluster_of, out, scenario_of
    from fdi.experiments.detectors import OFFSETS, ROC_OFFSET, format_comparison, parse_offsets
    from fdi.experiments.progress import Progress

    scenario = scenario_of(args)
    clean, faulty = (200, 50) if args.quick else (args.runs, args.faulty_runs)
    offsets = parse_offsets(args.offsets) if args.offsets is not None else OFFSETS
    folder = Path(args.output) if args.output else Path(args.runs_dir) / f"compare-{scenario.name}"
    folder.mkdir(parents=True, exist_ok=True)
    with Progress(3 + len({*offsets, ROC_OFFSET}), "batches") as bar:
        result = compare(scenario, clean, faulty, folder, bar, cluster_of(args, args.resume), offsets)
    (folder / "compare.json").write_text(json.dumps(result.to_dict(), indent=1) + "\n")
    if args.json:
        out(json.dumps(result.to_dict()))
    else:
        out(format_comparison(result.to_dict()))
        out(f"results: {folder / 'compare.json'}; figure: {result.files[0]}")
    return 0
