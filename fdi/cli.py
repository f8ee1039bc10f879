"""The ``fdi`` command line: argument parsing only; every command calls a ``main``-style function."""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fdi.errors import ScenarioError, ThresholdsError

log = logging.getLogger("fdi")

EPILOG = """\
examples:
  fdi sim scenarios/paper.toml                 # the paper's run, diagnosis printed
  fdi sim scenarios/paper.toml --fault-on s1   # same fault, moved to the first slave
  fdi sim scenarios/paper.toml --json          # one JSON object (schema in README)
  fdi calibrate scenarios/paper.toml -o paper.thresholds.json
  fdi plot scenarios/paper.toml -o plots/      # the paper's figures as PNGs
"""


def _out(text: str = "") -> None:
    sys.stdout.write(text + "\n")


def _scenario(args: argparse.Namespace) -> Any:
    from fdi import scenario as sc

    s = sc.load(args.scenario)
    if getattr(args, "seed", None) is not None:
        s = s.with_seed(args.seed)
    if getattr(args, "no_faults", False):
        s = s.without_faults()
    elif getattr(args, "fault_on", None):
        s = s.with_faults_on(args.fault_on)
    if getattr(args, "detector", None):
        from dataclasses import replace

        s = replace(s, diagnoser=replace(s.diagnoser, detector=args.detector))
    return s


def _thresholds(scenario: Any, path: str | None) -> Any:
    from diagnoser import thresholds as th
    from fdi.calibration import calibrate_scenario

    if path:
        return th.load(path, scenario.ids)
    _announce_calibration(scenario)
    return calibrate_scenario(scenario)


def _announce_calibration(scenario: Any) -> None:
    from fdi.calibration import calibration_seeds

    seeds = calibration_seeds(scenario)
    log.warning(
        "no --thresholds given: calibrating on %d fault-free runs of %s (seeds %d-%d); "
        "`fdi calibrate` saves them for reuse",
        len(seeds),
        scenario.name,
        seeds[0],
        seeds[-1],
    )


def cmd_sim(args: argparse.Namespace) -> int:
    from diagnoser.decision import diagnose_stream
    from diagnoser.signatures import SignatureTable
    from fdi.report import summarize
    from fdi.sim import simulate

    scenario = _scenario(args)
    started = time.perf_counter()
    if args.thresholds:
        thresholds = _thresholds(scenario, args.thresholds)
        trace = simulate(scenario)
    else:
        from fdi.calibration import calibrate_and_simulate

        _announce_calibration(scenario)
        thresholds, own = calibrate_and_simulate(scenario)
        assert own is not None
        trace = own
    table = SignatureTable.from_adjacency(scenario.ids, scenario.adjacency)
    diag = diagnose_stream(trace.residuals_in_order(), table, thresholds, scenario.diagnoser)
    summary = summarize(table, scenario.faults, diag.events, diag.alarm_onsets)
    summary.update(
        scenario=scenario.name,
        seed=scenario.seed,
        detector=scenario.diagnoser.detector,
        coupling=scenario.coupling,
        messages=trace.counts(),
        wall_s=round(time.perf_counter() - started, 3),
    )
    if args.plots:
        from fdi.plots import plot_all

        files = plot_all(
            trace, scenario.path, scenario.faults, args.plots, thresholds, scenario.diagnoser.sigma, scenario.name
        )
        summary["plots"] = [str(f) for f in files]
    if args.json:
        _out(json.dumps(summary))
    else:
        _out(format_summary(summary, scenario))
    return 0


def format_summary(summary: dict[str, Any], scenario: Any) -> str:
    """The human-readable run summary (what ``fdi sim`` and ``fdi up`` print)."""
    ids = summary["robots"]
    lines = [
        f"scenario {summary.get('scenario', scenario.name)}: {len(ids)} robots ({', '.join(ids)}), "
        f"{scenario.duration:g} s at {1 / scenario.te:g} Hz, seed {summary.get('seed', scenario.seed)}, "
        f"coupling {scenario.coupling}, detector {summary.get('detector', scenario.diagnoser.detector)}",
    ]
    if summary["faults"]:
        for f in summary["faults"]:
            what = f"{f['kind']} {f.get('magnitude', '')} on {f['robot']}" + (
                f".{f['target']}" if "target" in f else ""
            )
            span = f"from t = {f['start']:g} s" + (f" to {f['end']:g} s" if "end" in f else "")
            lines.append(f"injected: {what} {span}")
    else:
        lines.append("injected: no faults")
    lines.append("signature table (reference residuals a fault fires):")
    width = max(len(r) for r in ids) + 2
    lines.append("  " + "fault on".ljust(10) + "".join(r.rjust(width) for r in ids))
    for r, row in summary["signature_table"].items():
        lines.append("  " + r.ljust(10) + "".join(str(v).rjust(width) for v in row))
    if not summary["events"]:
        lines.append("events: none")
    else:
        lines.append("events:")
        for e in summary["events"]:
            who = e.get("robot") or ("{" + ", ".join(e.get("candidates", [])) + "}" if e.get("candidates") else "")
            extra = f"  channel {e['channel']}" if "channel" in e else ""
            if "signature" in e:
                n = len(ids)
                sig = e["signature"]
                extra += f"  reference {sig[:n]} innovation {sig[n:]}"
            lines.append(f"  t = {e['t']:7.3f} s  {e['kind']:<9} {who}{extra}")
    delays = ", ".join(f"{r} {d:.2f} s" if d is not None else f"{r} -" for r, d in summary["detection_delay_s"].items())
    lines.append(f"detection delay: {delays}")
    lines.append(f"false alarms: {len(summary['false_alarms'])}")
    truth = sorted({f["robot"] for f in summary["faults"]})
    lines.append(
        f"result: isolated {', '.join(summary['isolated']) or 'nothing'}"
        + (f" (injected on {', '.join(truth)})" if truth else "")
    )
    for key, label in (("latency_ms", "edge latency"),):
        if key in summary:
            for edge, st in summary[key].items():
                lines.append(f"{label} {edge}: p50 {st['p50']:.2f} ms, p99 {st['p99']:.2f} ms, n {st['n']}")
    if "plots" in summary:
        lines.append("plots: " + ", ".join(summary["plots"]))
    return "\n".join(lines)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from fdi.calibration import calibrate_scenario

    scenario = _scenario(args)
    th = calibrate_scenario(scenario, runs=args.runs)
    th.save(args.output)
    _out(f"wrote {args.output}: {len(th.robots)} robots, {th.runs} fault-free runs, warmup {th.warmup:g} s")
    for r in th.robots:
        bands = ", ".join(f"{c} {3 * b.std:.4f}" for c, b in th.bands[r].items() if c != "nis")
        _out(f"  {r}: 3 sigma = {bands}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from fdi.plots import plot_all

    src = Path(args.source)
    if src.suffix == ".mcap":
        from recorder.reader import read_recording

        rec = read_recording(src)
        scenario = rec.scenario
        trace = rec.trace
        faults = rec.faults
    else:
        from fdi.sim import simulate

        scenario = _scenario(
            argparse.Namespace(scenario=args.source, seed=args.seed, fault_on=args.fault_on, no_faults=args.no_faults)
        )
        trace = simulate(scenario)
        faults = scenario.faults
    thresholds = _thresholds(scenario, args.thresholds)
    files = plot_all(trace, scenario.path, faults, args.output, thresholds, scenario.diagnoser.sigma, scenario.name)
    for f in files:
        _out(str(f))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fdi",
        description="Fault detection and isolation for a master-slave fleet of unicycle robots: "
        "in one process (sim) or as one OS process per robot over Zenoh (up).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def scenario_opts(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("scenario", help="scenario TOML file (see docs/scenario.md)")
        sp.add_argument("--seed", type=int, help="override the scenario's seed")
        g = sp.add_mutually_exclusive_group()
        g.add_argument("--fault-on", metavar="ROBOT", help="move the scenario's faults to ROBOT")
        g.add_argument("--no-faults", action="store_true", help="remove every fault")

    sp = sub.add_parser(
        "sim",
        help="run the whole fleet and the diagnoser in one process",
        description="Run every robot and the diagnoser in one process (lockstep) and print "
        "the diagnosis. Without --thresholds it first calibrates on fault-free runs.",
    )
    scenario_opts(sp)
    sp.add_argument("--thresholds", metavar="FILE", help="thresholds from `fdi calibrate`")
    sp.add_argument("--detector", choices=("paper", "persistence", "cusum"), help="override [diagnoser] detector")
    sp.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    sp.add_argument("--plots", metavar="DIR", help="also write the figures to DIR")
    sp.set_defaults(func=cmd_sim)

    sp = sub.add_parser(
        "calibrate",
        help="compute 3-sigma thresholds from fault-free runs",
        description="Run the scenario without faults (seeds calibration_seed + i), skip the "
        "warmup and write each residual's mean and sigma to a JSON file.",
    )
    sp.add_argument("scenario", help="scenario TOML file")
    sp.add_argument("-o", "--output", required=True, metavar="FILE", help="thresholds file to write")
    sp.add_argument("--runs", type=int, help="number of fault-free runs (default: [diagnoser] calibration_runs)")
    sp.set_defaults(func=cmd_calibrate, seed=None, no_faults=True, fault_on=None)

    sp = sub.add_parser(
        "plot",
        help="draw the paper's figures from a scenario or a recording",
        description="Write trajectories.png, positions.png, controls.png and residuals.png. "
        "SOURCE is a scenario (simulated first) or an .mcap recording.",
    )
    sp.add_argument("source", help="scenario TOML or recording .mcap")
    sp.add_argument("-o", "--output", default="plots", metavar="DIR", help="output folder (default: plots)")
    sp.add_argument("--thresholds", metavar="FILE", help="thresholds for the bands")
    sp.add_argument("--seed", type=int)
    g = sp.add_mutually_exclusive_group()
    g.add_argument("--fault-on", metavar="ROBOT")
    g.add_argument("--no-faults", action="store_true")
    sp.set_defaults(func=cmd_plot)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args))
    except (ScenarioError, ThresholdsError) as e:
        sys.stderr.write(f"fdi: error: {e}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("fdi: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
