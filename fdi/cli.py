"""The ``fdi`` command line: argument parsing and dispatch; each command calls the package that does the work.

Imports are made inside the commands, so ``fdi --help`` and the light services
(router, recorder) start without numpy-heavy modules they do not need.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fdi.base.scenario import CLOCKS, DECISIONS, DETECTORS
from fdi.errors import (
    EXIT_BROKEN_PIPE,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_USAGE,
    DeployError,
    FdiError,
    ScenarioError,
    UserError,
)
from fdi.protocol.messages import Clock

log = logging.getLogger("fdi")

#: The paper's scenario in this checkout (where ``fdi generate`` starts from).
PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"

EPILOG = """\
examples:
  fdi sim scenarios/paper.toml                 # the paper's run, diagnosis printed
  fdi sim scenarios/paper.toml --fault-on s1   # same fault, moved to the first slave
  fdi sim scenarios/paper.toml --json          # one JSON object (schema in README)
  fdi calibrate scenarios/paper.toml -o paper.thresholds.json
  fdi generate star 50 -o star50.toml          # a 50-robot star from the paper's settings
  fdi bench --quick                            # speed, cost and scale against same-run baselines
  fdi plot scenarios/paper.toml -o plots/      # the paper's figures as PNGs
  fdi up scenarios/paper.toml                  # distributed: router, 3 robot processes, diagnoser, recorder
  fdi up scenarios/paper.toml --clock lockstep # deterministic, equal to `fdi sim`
  fdi up -d scenarios/paper.toml --no-faults   # in the background; then:
  fdi ps; fdi inject s1 --kind offset --magnitude 0.5; fdi logs diagnoser; fdi down
  fdi diagnose runs/latest/recording.mcap --detector paper
  fdi sweep scenarios/paper.toml --delays 0,50,100,200 --seeds 3   # real deployments per delay
  fdi mc scenarios/paper.toml --no-faults --runs 1200  # false alarms over 25 robot-hours, in seconds
  fdi compare scenarios/paper.toml --quick     # the four detectors on the same runs
  fdi campaign --quick                         # fault kinds x robots x topologies: confusion matrices
  fdi margin --deploy-at 200                   # tracking error against delay, with the theory
  fdi report --quick                           # all of the above, written to report/index.md
"""


def _out(text: str = "") -> None:
    sys.stdout.write(text + "\n")


def _scenario(args: argparse.Namespace) -> Any:
    from fdi.base.loader import load

    s = load(args.scenario)
    if getattr(args, "seed", None) is not None:
        s = s.with_seed(args.seed)
    if getattr(args, "no_faults", False):
        s = s.without_faults()
    elif getattr(args, "fault_on", None):
        s = s.with_faults_on(args.fault_on)
    if getattr(args, "detector", None):
        s = s.with_detector(args.detector)
    if getattr(args, "decision", None):
        s = s.with_decision(args.decision)
    return s


def _thresholds(scenario: Any, path: str | None) -> Any:
    from fdi.diagnoser import thresholds as th
    from fdi.diagnoser.calibration import calibrate_scenario

    if path:
        return th.load(path, scenario.ids)
    _announce_calibration(scenario)
    return calibrate_scenario(scenario)


def _announce_calibration(scenario: Any) -> None:
    from fdi.diagnoser.calibration import calibration_seeds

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
    from fdi.agents.sim import simulate
    from fdi.diagnoser.pipeline import diagnose
    from fdi.diagnoser.summary import format_summary

    scenario = _scenario(args)
    started = time.perf_counter()
    if args.thresholds:
        thresholds = _thresholds(scenario, args.thresholds)
        trace = simulate(scenario)
    else:
        from fdi.diagnoser.calibration import calibrate_and_simulate

        _announce_calibration(scenario)
        thresholds, own = calibrate_and_simulate(scenario)
        assert own is not None
        trace = own
    _, summary = diagnose(scenario, trace.residuals_in_order(), thresholds)
    summary.update(messages=trace.counts(), wall_s=round(time.perf_counter() - started, 3))
    if args.plots:
        from fdi.plots import plot_all

        files = plot_all(
            trace, scenario.path, scenario.faults, args.plots, thresholds, scenario.diagnoser.sigma, scenario.name
        )
        summary["plots"] = [str(f) for f in files]
    _out(json.dumps(summary) if args.json else format_summary(summary, scenario))
    return EXIT_OK


def cmd_generate(args: argparse.Namespace) -> int:
    import tomllib

    from fdi.base.fleets import fleet_toml
    from fdi.base.loader import loads

    base = Path(args.base)
    try:
        parsed = tomllib.loads(base.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ScenarioError(f"{base}: cannot read the base scenario: {e}") from e
    try:
        text = fleet_toml(parsed, args.topology, args.robots, args.name)
    except ValueError as e:
        raise ScenarioError(str(e)) from e
    scenario = loads(text, source=args.output or "<generated>")  # what we write must load
    if args.output:
        Path(args.output).write_text(text)
        _out(f"wrote {args.output}: {scenario.name}, {len(scenario.ids)} robots ({args.topology})")
    else:
        sys.stdout.write(text)
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    import subprocess

    script = PAPER.parent.parent / "benchmarks" / "bench.py"
    if not script.is_file():
        raise DeployError(f"fdi bench runs {script}, which is not there: it needs a checkout of the repository")
    argv = [sys.executable, str(script), *(["--quick"] if args.quick else []), *(["--json"] if args.json else [])]
    if args.only:
        argv += ["--only", args.only]
    if args.output:
        argv += ["--output", str(Path(args.output).resolve())]
    return subprocess.call(argv, cwd=script.parent.parent)


def cmd_sweep(args: argparse.Namespace) -> int:
    from fdi.base.loader import load
    from fdi.experiments.progress import Progress
    from fdi.experiments.sweep import SweepSpec, graph_edges, parse_delays, parse_edge, plot_sweep, run_sweep, table

    base = load(args.scenario)
    if args.all_edges:
        edges = tuple(graph_edges(base))
    else:
        edges = (parse_edge(args.edge, base),) if args.edge else tuple(graph_edges(base)[:1])
    if not edges:
        raise ScenarioError(f"{args.scenario}: the graph has no edge to sweep")
    if args.seeds < 1:
        raise ScenarioError(f"--seeds: expected a count >= 1, got {args.seeds}")
    if not 0.0 <= args.loss <= 1.0 or not args.jitter >= 0.0:
        raise ScenarioError("--jitter: expected ms >= 0; --loss: expected a probability 0-1")
    if args.speed <= 0:
        raise ScenarioError(f"--speed: expected a number > 0, got {args.speed:g}")
    out = Path(args.output) if args.output else Path(args.runs_dir) / f"sweep-{base.name}-{args.backend}"
    spec = SweepSpec(
        scenario_path=Path(args.scenario).resolve(),
        delays_ms=parse_delays(args.delays),
        seeds=tuple(base.seed + i for i in range(args.seeds)),
        edges=edges,
        out=out,
        jitter_ms=args.jitter,
        loss=args.loss,
        backend=args.backend,
        speed=args.speed,
    )
    total = len(spec.delays_ms) * len(spec.seeds)
    shown = ", ".join(f"{a}->{b}" for a, b in edges)
    sys.stderr.write(f"fdi sweep: {total} points ({args.backend} backend), delay on {shown}, into {out}\n")
    with Progress(total, "points") as bar:

        def on_point(point: dict[str, Any], done: int, total: int) -> None:
            verdict = "+".join(point["rows"][0]["isolated"]) or "nothing"
            bar.advance(done, f"delay {point['delay_ms']:g} ms, seed {point['seed']}: isolated {verdict}")

        rows = run_sweep(spec, base, resume=args.resume, on_point=on_point)
    figure = plot_sweep(rows, base.ids, out)
    if args.json:
        _out(json.dumps({"rows": rows}))
    else:
        _out(table(rows, base.ids))
        _out(f"tables: {out / 'rows.csv'}, {out / 'rows.json'}; figure: {figure}")
    return EXIT_OK


def cmd_mc(args: argparse.Namespace) -> int:
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.mc import calibrate_batch, check_supported, run_batch
    from fdi.experiments.progress import Progress

    scenario = _scenario(args)
    check_supported(scenario)
    if args.runs < 1:
        raise ScenarioError(f"--runs: expected a count >= 1, got {args.runs}")
    if args.thresholds:
        thresholds = _thresholds(scenario, args.thresholds)
    else:
        seeds = calibration_seeds(scenario)
        sys.stderr.write(f"fdi mc: calibrating on {len(seeds)} fault-free batch runs (seeds {seeds[0]}-{seeds[-1]})\n")
        thresholds = calibrate_batch(scenario, seeds)
    with Progress(args.runs, "runs") as bar:
        result = run_batch(
            scenario,
            thresholds,
            args.runs,
            first_seed=args.first_seed,
            on_chunk=lambda done, total: bar.advance(done, f"{done} of {total} runs simulated and judged"),
        )
    out = result.as_dict() | {
        "scenario": scenario.name,
        "detector": scenario.diagnoser.detector,
        "faults": [f.as_dict() for f in scenario.faults],
        "first_seed": args.first_seed,
    }
    if args.json:
        _out(json.dumps(out))
        return EXIT_OK
    last = args.first_seed + args.runs - 1
    _out(f"{out['runs']} runs of {scenario.name} ({scenario.duration:g} s, {len(scenario.ids)} robots), "
         f"seeds {args.first_seed}-{last}: {out['robot_hours']:.2f} robot-hours judged")  # fmt: skip
    _out(f"false alarms: {out['false_alarms']} ({out['false_alarms_per_robot_hour']:g} per robot-hour)")
    if scenario.faults:
        _out(f"isolated at the faulty robot: {out['isolated_fraction']:.1%} of runs (first episode)")
        delays = ", ".join(
            f"{r} {d:.2f} s" if d is not None else f"{r} -" for r, d in out["detection_delay_s_median"].items()
        )
        _out(f"detection delay (median): {delays}; missed: {out['missed']}")
    _out(f"speed: {out['robot_steps_per_s']:,} robot-steps/s, {out['speedup']}x the scalar simulator "
         f"({out['scalar_robot_steps_per_s']:,}/s, measured now); {out['wall_s']:.1f} s")  # fmt: skip
    return EXIT_OK


def cmd_compare(args: argparse.Namespace) -> int:
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.detectors import compare, format_comparison, plot_comparison
    from fdi.experiments.mc import calibrate_batch, check_supported
    from fdi.experiments.progress import Progress

    scenario = _scenario(args)
    check_supported(scenario)
    clean, faulty = (200, 50) if args.quick else (args.runs, args.faulty_runs)
    if clean < 1 or faulty < 1:
        raise ScenarioError("--runs and --faulty-runs: expected counts >= 1")
    thresholds = calibrate_batch(scenario, calibration_seeds(scenario))
    out = Path(args.output) if args.output else Path(args.runs_dir) / f"compare-{scenario.name}"
    out.mkdir(parents=True, exist_ok=True)
    with Progress(2 + 7, "batches") as bar:
        result = compare(scenario, thresholds, clean, faulty, on_step=lambda done, total, what: bar.advance(done, what))
    figure = plot_comparison(result, out)
    if args.json:
        _out(json.dumps(result))
    else:
        _out(format_comparison(result))
        _out(f"results: {out / 'compare.json'}; figure: {figure}")
    return EXIT_OK


def cmd_campaign(args: argparse.Namespace) -> int:
    from fdi.experiments.campaign import KINDS, TOPOLOGIES, CampaignSpec, format_campaign, run_campaign, save
    from fdi.experiments.progress import Progress

    topologies = (
        tuple(args.topologies.split(","))
        if args.topologies
        else (("chain", "star") if args.quick else tuple(TOPOLOGIES))
    )
    kinds = tuple(args.kinds.split(",")) if args.kinds else tuple(KINDS)
    for t in topologies:
        if t not in TOPOLOGIES:
            raise ScenarioError(f"--topologies: {t!r} is not one of {', '.join(TOPOLOGIES)}")
    for k in kinds:
        if k not in KINDS:
            raise ScenarioError(f"--kinds: {k!r} is not one of {', '.join(KINDS)}")
    seeds = tuple(range(1, (1 if args.quick else args.seeds) + 1))
    spec = CampaignSpec(Path(args.base), topologies=topologies, kinds=kinds, seeds=seeds)
    cases = len(topologies) * len(spec.couplings)
    with Progress(cases, "cases") as bar:
        result = run_campaign(spec, on_case=lambda done, total, what: bar.advance(done, what))
    out = Path(args.output) if args.output else Path(args.runs_dir) / "campaign"
    path = save(result, out)
    if args.json:
        _out(json.dumps(result))
    else:
        _out(format_campaign(result))
        _out(f"results: {path}")
    return EXIT_OK


def cmd_margin(args: argparse.Namespace) -> int:
    from fdi.experiments.margin import DELAYS_MS, FLEETS, format_margin, measure_margin
    from fdi.experiments.sweep import parse_delays

    topologies = tuple(args.topologies.split(",")) if args.topologies else tuple(FLEETS)
    for t in topologies:
        if t not in FLEETS:
            raise ScenarioError(f"--topologies: {t!r} is not one of {', '.join(FLEETS)} (graphs without cycles)")
    delays = parse_delays(args.delays) if args.delays else DELAYS_MS
    deploy_at = parse_delays(args.deploy_at) if args.deploy_at else ()
    if not set(deploy_at) <= set(delays):
        raise ScenarioError("--deploy-at: every delay must also be in --delays")
    if not args.criterion > 0:
        raise ScenarioError(f"--criterion: expected metres > 0, got {args.criterion:g}")

    def on_point(topology: str, delay: float) -> None:
        real = " (and a real deployment)" if delay in deploy_at else ""
        sys.stderr.write(f"fdi margin: {topology}, {delay:g} ms on every edge{real}\n")

    m = measure_margin(Path(args.base), topologies, delays, args.criterion, deploy_at, args.speed, on_point)
    if args.output:
        Path(args.output).write_text(json.dumps(m, indent=1) + "\n")
    _out(json.dumps(m) if args.json else format_margin(m))
    return EXIT_OK


def cmd_report(args: argparse.Namespace) -> int:
    from fdi.experiments.report import ReportSpec, write_report

    def say(what: str) -> None:
        sys.stderr.write(f"fdi report: {what}\n")

    index = write_report(ReportSpec(Path(args.scenario), Path(args.output), "quick" if args.quick else "thorough"), say)
    _out(f"wrote {index}")
    return EXIT_OK


def cmd_calibrate(args: argparse.Namespace) -> int:
    from fdi.diagnoser.calibration import calibrate_scenario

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
        from fdi.recorder.reader import read_recording

        rec = read_recording(src)
        scenario = rec.scenario
        trace = rec.trace
        faults = rec.faults
    else:
        from fdi.agents.sim import simulate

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


def _clock_speed(args: argparse.Namespace, scenario: Any) -> tuple[Clock, float]:
    clock = args.clock or scenario.deploy.clock
    speed = args.speed if args.speed is not None else scenario.deploy.speed
    if speed <= 0:
        raise ScenarioError(f"--speed: expected a number > 0, got {speed:g}")
    return clock, speed


def cmd_agent(args: argparse.Namespace) -> int:
    from fdi.agents.process import main as agent_main

    scenario = _scenario(args)
    clock, speed = _clock_speed(args, scenario)
    scenario.check_clock(clock)
    if args.t0 is not None and clock != "realtime":
        raise ScenarioError("--t0: a robot can join a running clock only with --clock realtime")
    return agent_main(scenario, args.robot, args.router, args.fleet, clock, speed, t0=args.t0)


def cmd_diagnoser(args: argparse.Namespace) -> int:
    from fdi.diagnoser.process import main as diagnoser_main

    scenario = _scenario(args)
    clock, speed = _clock_speed(args, scenario)
    thresholds = _thresholds(scenario, args.thresholds)
    if args.t0 is not None and clock != "realtime":
        raise ScenarioError("--t0: the diagnoser can join a running clock only with --clock realtime")
    output = Path(args.output) if args.output else None
    return diagnoser_main(scenario, thresholds, args.router, args.fleet, clock, speed, output, t0=args.t0)


def cmd_recorder(args: argparse.Namespace) -> int:
    from fdi.recorder.process import main as recorder_main

    scenario = _scenario(args)
    text = Path(args.scenario).read_text()
    return recorder_main(
        args.router, args.fleet, Path(args.output), text, scenario.seed, scenario.faults, resume=args.t0 is not None
    )


def cmd_foxglove(args: argparse.Namespace) -> int:
    from fdi.foxglove_bridge.channels import bands_of
    from fdi.foxglove_bridge.live import main as foxglove_main

    scenario = _scenario(args)
    sigma = scenario.diagnoser.sigma
    bands = bands_of(_thresholds(scenario, args.thresholds), sigma) if args.thresholds else None
    return foxglove_main(args.router, args.fleet, scenario.ids, args.host, args.port, bands, sigma)


def cmd_router(args: argparse.Namespace) -> int:
    from fdi.deploy.router import main as router_main

    return router_main(args.listen, args.fleet, Path(args.secure) if args.secure else None)


def _service_list(text: str | None) -> tuple[str, ...] | None:
    """``--only``/``--except``: comma-separated service names (None when the option was not given)."""
    return None if text is None else tuple(n.strip() for n in text.split(",") if n.strip())


def _check_fleet_options(scenario: Any, options: Any, detach: bool) -> None:
    """``fdi up``'s router, fleet and Zenoh options, checked before anything starts; each error names its option."""
    from fdi.deploy.plan import started_here
    from fdi.protocol.transport import client_config, endpoint_address, router_config

    for flag, endpoint in (("--connect", options.connect), ("--listen", options.listen)):
        if endpoint is not None:
            try:
                endpoint_address(endpoint)
            except ValueError as e:
                raise UserError(f"{flag}: {e}") from None
    started_here(scenario, options)
    if options.zenoh_config is not None:  # Zenoh's own check of the file, then of fdi's settings over it
        endpoint = options.connect or options.listen or "tcp/127.0.0.1:7447"
        router_config(endpoint, base=options.zenoh_config)
        client_config(endpoint, "user", "password", base=options.zenoh_config)
    fleet_opts = {
        "--only": options.only,
        "--except": options.except_ or None,
        "--fleet": options.fleet,
        "--connect": options.connect,
        "--listen": options.listen,
        "--secrets": options.secrets,
    }
    given = [flag for flag, value in fleet_opts.items() if value is not None]
    if detach and given:
        raise UserError(
            f"{given[0]}: not with -d yet (a part of a split fleet waits in front for the others); run it in front"
        )


def cmd_up(args: argparse.Namespace) -> int:
    from fdi.deploy.plan import UpOptions

    scenario = _scenario(args)
    clock, speed = _clock_speed(args, scenario)
    scenario.check_clock(clock)
    options = UpOptions(
        scenario_path=Path(args.scenario),
        seed=args.seed,
        fault_on=args.fault_on,
        no_faults=args.no_faults,
        clock=clock,
        speed=speed,
        thresholds=Path(args.thresholds) if args.thresholds else None,
        runs_dir=Path(args.runs_dir),
        run_dir=Path(args.run_dir) if args.run_dir else None,
        progress=not args.json,
        plots=args.plots,
        secure=args.secure,
        foxglove=args.foxglove,
        plain=args.plain,
        only=_service_list(args.only),
        except_=_service_list(args.except_) or (),
        fleet=args.fleet,
        connect=args.connect,
        listen=args.listen,
        zenoh_config=Path(args.zenoh_config) if args.zenoh_config else None,
        secrets=Path(args.secrets) if args.secrets else None,
    )
    _check_fleet_options(scenario, options, args.detach)
    if args.foxglove is not None and not 0 < args.foxglove < 65536:
        raise UserError(f"--foxglove: expected a TCP port 1-65535, got {args.foxglove}")
    if options.thresholds is not None:
        from fdi.diagnoser.thresholds import load as load_thresholds

        load_thresholds(options.thresholds, robots=scenario.ids)  # a bad file is named here, not in a log
    if args.detach:
        from fdi.deploy.detach import up_detached

        run_dir, pid = up_detached(scenario, options)
        _out(f"started {scenario.name} in the background (supervisor pid {pid})")
        _out(f"run folder: {run_dir}")
        _out("see it with `fdi ps`, `fdi logs [SERVICE]`; stop it with `fdi down`")
        return EXIT_OK
    from fdi.deploy.supervisor import up
    from fdi.diagnoser.summary import format_summary

    code, dep = up(scenario, options)
    summary = dep.final_summary()
    recorded = (dep.run_dir / "recording.mcap").exists()  # not in a part of a split fleet without the recorder
    if summary is not None:
        if args.plots and recorded:
            from fdi.plots import plot_run

            plot_run(dep.run_dir)
        if args.json:
            _out(json.dumps(summary))
        else:
            _out(format_summary(summary, scenario))
            _out(f"run folder: {dep.run_dir} ({'recording.mcap, ' if recorded else ''}summary.json, logs/)")
    return code


def cmd_ps(args: argparse.Namespace) -> int:
    from fdi.deploy.control import find_run, ps

    _out(ps(find_run(args.run, Path(args.runs_dir))))
    return 0


def cmd_logs(args: argparse.Namespace) -> int:
    from fdi.deploy.control import find_run, follow, logs

    run_dir = find_run(args.run, Path(args.runs_dir))
    if not args.follow:
        _out(logs(run_dir, args.service, args.tail))
        return 0
    try:
        for line in follow(run_dir, args.service, 10 if args.tail is None else args.tail):
            _out(line)
            sys.stdout.flush()
    except KeyboardInterrupt:
        pass  # Ctrl-C ends following, as with tail -f; the run goes on
    return 0


def cmd_down(args: argparse.Namespace) -> int:
    from fdi.deploy.control import down, find_run

    _out(down(find_run(args.run, Path(args.runs_dir))))
    return 0


def cmd_inject(args: argparse.Namespace) -> int:
    from fdi.deploy.control import find_run, inject

    fault: dict[str, object] = {"kind": args.kind}
    for key in ("target", "magnitude", "start", "end", "period", "duty"):
        value = getattr(args, key)
        if value is not None:
            fault[key] = value
    _out(inject(find_run(args.run, Path(args.runs_dir)), args.robot, fault, "clear" if args.clear else "inject"))
    return 0


def cmd_diagnose(args: argparse.Namespace) -> int:
    from fdi.diagnoser.pipeline import diagnose
    from fdi.diagnoser.summary import format_summary
    from fdi.recorder.reader import read_recording

    rec = read_recording(args.recording)
    scenario = rec.scenario.with_detector(args.detector) if args.detector else rec.scenario
    scenario = scenario.with_decision(args.decision) if args.decision else scenario
    thresholds = _thresholds(scenario, args.thresholds)
    _, summary = diagnose(scenario, rec.trace.residuals_in_order(), thresholds, rec.faults)
    summary.update(recording=str(args.recording), messages=rec.trace.counts())
    _out(json.dumps(summary) if args.json else format_summary(summary, scenario))
    return EXIT_OK


def cmd_export(args: argparse.Namespace) -> int:
    from fdi.foxglove_bridge.export import default_output, export

    src = Path(args.recording)
    dst = Path(args.output) if args.output else default_output(src)
    result = export(src, dst, args.thresholds)
    bands = f"bands from {result.thresholds}" if result.thresholds else "no thresholds given or beside it: no bands"
    _out(
        f"wrote {dst}: {result.messages} messages on {len(result.topics)} Foxglove channels from "
        f"{sum(result.source.values())} recorded payloads ({result.rejected} that did not decode left out; {bands}) "
        f"in {result.seconds:.2f} s"
    )
    return EXIT_OK


def cmd_recover(args: argparse.Namespace) -> int:
    from fdi.recorder.recover import recover

    dst = Path(args.output) if args.output else Path(args.recording).with_suffix(".recovered.mcap")
    rep = recover(args.recording, dst)
    _out(
        f"wrote {dst}: {rep.messages} messages on {rep.channels} channels from {rep.chunks_ok} complete chunks "
        f"({rep.truncated_bytes} bytes of an unfinished record dropped)"
    )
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

    def scenario_opts(sp: argparse.ArgumentParser, seed: bool = True) -> None:
        sp.add_argument("scenario", help="scenario TOML file (see docs/scenario.md)")
        if seed:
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
    sp.add_argument("--detector", choices=DETECTORS, help="override [diagnoser] detector")
    sp.add_argument("--decision", choices=DECISIONS, help="override [diagnoser] decision (local or table)")
    sp.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    sp.add_argument("--plots", metavar="DIR", help="also write the figures to DIR")
    sp.set_defaults(func=cmd_sim)

    sp = sub.add_parser(
        "generate",
        help="write a scenario with a generated fleet: chain, star, tree or ring of N robots",
        description="Take a base scenario (noise, tuning, faults, diagnoser and deploy settings) and "
        "replace its robots and graph with N robots on a chain, a star, a binary tree or a ring. "
        "Robot m leads, r1 ... r<N-1> follow. Example: `fdi generate star 50 -o star50.toml`.",
    )
    sp.add_argument("topology", choices=("chain", "star", "tree", "ring"))
    sp.add_argument("robots", type=int, help="number of robots, the leader included")
    sp.add_argument(
        "--from", dest="base", default=str(PAPER), help="base scenario (default: this checkout's scenarios/paper.toml)"
    )
    sp.add_argument("--name", help="scenario name (default: <topology><N>)")
    sp.add_argument("-o", "--output", metavar="FILE", help="write here (default: stdout)")
    sp.set_defaults(func=cmd_generate)

    sp = sub.add_parser(
        "bench",
        help="measure speed, cost and scale, each against a baseline measured in the same run",
        description="Run benchmarks/bench.py: the core step against a bare filterpy EKF, robot -> diagnoser "
        "latency against a raw zenoh pair, the largest real-time star and chain, per-process CPU and RSS "
        "against a zenoh skeleton, diagnoser and recorder throughput, the simulator's speed. Prints a table "
        "and writes benchmarks/results.json. Progress goes to stderr.",
    )
    sp.add_argument("--quick", action="store_true", help="shorter runs: under 5 minutes on a 2-core machine")
    sp.add_argument("--json", action="store_true", help="print the results as one JSON object")
    sp.add_argument("--only", metavar="NAMES", help="comma-separated subset (see benchmarks/bench.py --help)")
    sp.add_argument("-o", "--output", metavar="FILE", help="write the results here (default: benchmarks/results.json)")
    sp.set_defaults(func=cmd_bench)

    sp = sub.add_parser(
        "sweep",
        help="link delay against detection, isolation, false alarms and tracking (real processes or simulator)",
        description="Run the scenario for every combination of a link delay and a seed, with thresholds "
        "calibrated under each delay, and write one row per (delay, seed, robot): detection delay, isolation, "
        "false alarms, measured edge latency, tracking error. The deploy backend (default) runs real "
        "deployments (fdi up), the sim backend the in-process simulator. Finished points are kept in "
        "OUT/points.jsonl: --resume goes on after an interrupt. Writes OUT/rows.csv, OUT/rows.json, "
        "OUT/sweep.png.",
        epilog="example: fdi sweep scenarios/paper.toml --delays 0,50,100,200 --seeds 3",
    )
    sp.add_argument("scenario", help="scenario TOML file")
    sp.add_argument("--delays", default="0,50,100,200", metavar="MS,MS,...", help="link delays in ms")
    sp.add_argument(
        "--seeds", type=int, default=3, metavar="N", help="seeds per delay: the scenario's seed and the N-1 next"
    )
    which = sp.add_mutually_exclusive_group()
    which.add_argument("--edge", metavar="SRC->DST", help="the edge to delay (default: the graph's first, m->s1)")
    which.add_argument("--all-edges", action="store_true", help="delay every edge of the graph")
    sp.add_argument("--jitter", type=float, default=0.0, metavar="MS", help="std of an extra half-normal delay")
    sp.add_argument("--loss", type=float, default=0.0, metavar="P", help="probability a message is dropped")
    sp.add_argument("--backend", choices=("deploy", "sim"), default="deploy")
    sp.add_argument("--speed", type=float, default=1.0, help="realtime speed of the deploy backend")
    sp.add_argument("-o", "--output", metavar="DIR", help="default: RUNS_DIR/sweep-<scenario>-<backend>")
    sp.add_argument("--runs-dir", default="runs")
    sp.add_argument("--resume", action="store_true", help="go on with the finished points in the output folder")
    sp.add_argument("--json", action="store_true", help='print {"rows": [...]}, one row per (delay, seed, robot)')
    sp.set_defaults(func=cmd_sweep)

    sp = sub.add_parser(
        "mc",
        help="Monte-Carlo: many runs at once, vectorised over runs; false alarms per robot-hour, isolation",
        description="Simulate RUNS runs of the scenario at once (numpy over the runs; each run follows the "
        "scalar simulator with its seed), judge them with the default detector, and report false alarms per "
        "robot-hour, isolation and detection delays, and the speed against the scalar simulator measured in "
        "the same run. Thresholds: calibrated on batch runs (the scalar calibration's seeds) unless given.",
        epilog="example: fdi mc scenarios/paper.toml --no-faults --runs 1200   (10 robot-hours and more)",
    )
    scenario_opts(sp, seed=False)
    sp.add_argument("--runs", type=int, default=400, help="runs to simulate (default 400)")
    sp.add_argument("--detector", choices=DETECTORS, help="override [diagnoser] detector")
    sp.add_argument("--decision", choices=DECISIONS, help="override [diagnoser] decision (local or table)")
    sp.add_argument("--first-seed", type=int, default=10_000, help="seed of the first run (default 10000)")
    sp.add_argument("--thresholds", metavar="FILE", help="thresholds (default: calibrate on batch runs)")
    sp.add_argument("--json", action="store_true", help="print the result as one JSON object")
    sp.set_defaults(func=cmd_mc)

    sp = sub.add_parser(
        "compare",
        help="compare the detectors on the same Monte-Carlo runs: false alarms, delay, ROC, smallest offset",
        description="With the Monte-Carlo batch (fdi mc), judge the same runs with the paper's per-sample rule, "
        "persistence, CUSUM and the default isum (CUSUM plus window sums of the innovations), under the "
        "scenario's decision rule: false alarms per robot-hour (fault-free runs), detection delay, "
        "misses and isolation (the scenario's sensor offset), detection probability within 1 s against the "
        "offset's size (0.02-0.5 m) and the smallest offset detected in 95 % of runs, and ROC curves traced by "
        "each detector's threshold. Writes OUT/compare.json and OUT/compare.png.",
        epilog="example: fdi compare scenarios/paper.toml --quick   (about a minute)",
    )
    sp.add_argument("scenario", help="scenario TOML file with a sensor offset fault")
    sp.add_argument("--runs", type=int, default=1200, help="fault-free runs (default 1200: 25 robot-hours)")
    sp.add_argument("--faulty-runs", type=int, default=200, help="runs per faulty case (default 200)")
    sp.add_argument("--quick", action="store_true", help="200 fault-free and 50 faulty runs per case")
    sp.add_argument("--fault-on", metavar="ROBOT", help="move the scenario's fault to ROBOT")
    sp.add_argument("--decision", choices=DECISIONS, help="override [diagnoser] decision (local or table)")
    sp.add_argument("-o", "--output", metavar="DIR", help="default: RUNS_DIR/compare-<scenario>")
    sp.add_argument("--runs-dir", default="runs")
    sp.add_argument("--json", action="store_true", help="print the results as one JSON object")
    sp.set_defaults(func=cmd_compare)

    sp = sub.add_parser(
        "campaign",
        help="fault-injection campaign: measured signature tables and confusion matrices",
        description="Inject every fault kind (offset, drift, stuck, noise burst, actuator loss and bias, crash) "
        "into every robot of a chain of 3, a star of 4, a ring of 5 and a tree of 4 (generated from the base "
        "scenario), under sensed and communicated coupling; simulate and diagnose each. Prints the confusion "
        "matrix of each topology and coupling and where the measured signature table differs from the "
        "structural one; writes OUT/campaign.json.",
        epilog="example: fdi campaign --quick   (chain and star, one seed: a few minutes)",
    )
    sp.add_argument("--base", default=str(PAPER), help="the scenario the fleets are generated from")
    sp.add_argument("--topologies", metavar="T,T", help="a subset of chain,star,ring,tree")
    sp.add_argument("--kinds", metavar="K,K", help="a subset of the fault kinds")
    sp.add_argument("--seeds", type=int, default=2, help="seeds per fault (default 2)")
    sp.add_argument("--quick", action="store_true", help="chain and star only, one seed")
    sp.add_argument("-o", "--output", metavar="DIR", help="default: RUNS_DIR/campaign")
    sp.add_argument("--runs-dir", default="runs")
    sp.add_argument("--json", action="store_true", help="print the results as one JSON object")
    sp.set_defaults(func=cmd_campaign)

    sp = sub.add_parser(
        "margin",
        help="consensus under delay: tracking error against delay, simulated, predicted and real; the delay margin",
        description="Put the same delay on every edge of a chain of 3 and a star of 4 (generated from the base "
        "scenario, fault-free) and measure each follower's RMS distance from its place on the path, in the "
        "simulator and, at --deploy-at, in real deployments, beside the theory for this controller (the follower "
        "runs its depth times a message's age late). The delay margin is the delay at which the deepest follower "
        "exceeds --criterion.",
        epilog="example: fdi margin --deploy-at 200,600",
    )
    sp.add_argument("--base", default=str(PAPER), help="the scenario the fleets are generated from")
    sp.add_argument("--topologies", metavar="T,T", help="a subset of chain,star")
    sp.add_argument("--delays", metavar="MS,MS,...", help="default 0,100,200,300,400,600,800,1000,1500")
    sp.add_argument("--deploy-at", metavar="MS,MS", help="also run real deployments at these delays")
    sp.add_argument("--criterion", type=float, default=0.5, metavar="M", help="tracking RMS that means lost (m)")
    sp.add_argument("--speed", type=float, default=1.0, help="realtime speed of the deployments")
    sp.add_argument("-o", "--output", metavar="FILE", help="write the results as JSON here")
    sp.add_argument("--json", action="store_true", help="print the results as one JSON object")
    sp.set_defaults(func=cmd_margin)

    sp = sub.add_parser(
        "report",
        help="run the standard experiments and write report/index.md with their tables and figures",
        description="Run the delay sweep (real deployments; the simulator with --quick), the Monte-Carlo false "
        "alarms, the detector comparison and the fault-injection campaign, and write OUT/index.md: each "
        "number beside the command that produced it, the figures and raw results beside it.",
        epilog="example: fdi report --quick   (a few minutes; the default takes about half an hour)",
    )
    sp.add_argument("scenario", nargs="?", default=str(PAPER), help="scenario TOML (default: the paper's)")
    sp.add_argument("--quick", action="store_true", help="smaller sizes and the simulator for the sweep")
    sp.add_argument("-o", "--output", default="report", metavar="DIR", help="default: report")
    sp.set_defaults(func=cmd_report)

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

    def clock_opts(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--clock", choices=CLOCKS, help="override [deploy] clock")
        sp.add_argument("--speed", type=float, help="realtime speed factor (override [deploy] speed)")

    sp = sub.add_parser(
        "up",
        help="deploy the scenario: router, one process per robot, diagnoser, recorder",
        description="Start a Zenoh router, the recorder, the diagnoser and one OS process per "
        "robot; wait until all are ready, run to the scenario's end, print the diagnosis, write "
        "runs/<name>-<timestamp>/ (recording.mcap, summary.json, logs/, plots/) and shut "
        "everything down. Ctrl-C at any time shuts down cleanly. Exit 0 on a completed run.",
    )
    scenario_opts(sp)
    clock_opts(sp)
    sp.add_argument("--thresholds", metavar="FILE", help="thresholds (default: calibrate first)")
    sp.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    sp.add_argument(
        "--plain",
        action="store_true",
        help="plain progress lines instead of the live dashboard (the default off a terminal)",
    )
    sp.add_argument("-d", "--detach", action="store_true", help="run in the background (see ps, logs, down)")
    sp.add_argument("--no-plots", dest="plots", action="store_false", help="do not draw plots from the recording")
    sp.add_argument(
        "--secure",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="a Zenoh user and password per process, and a router that lets each publish only its own keys "
        "(default; --no-secure: plain TCP, any local process may publish, messages are still checked by meaning)",
    )
    sp.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=8765,
        metavar="PORT",
        help="also serve the fleet live to the Foxglove app on ws://127.0.0.1:PORT (default port 8765): "
        "poses, residuals, bands, diagnosis (see README, Foxglove)",
    )
    part = sp.add_mutually_exclusive_group()
    part.add_argument(
        "--only",
        metavar="SERVICES",
        help="start only these (comma-separated: router, recorder, diagnoser, foxglove, robot ids); the rest of "
        "the fleet is started by other fdi up's joined to the same router and --fleet (see README, Fleets across "
        "machines)",
    )
    part.add_argument("--except", dest="except_", metavar="SERVICES", help="start all but these (as --only)")
    sp.add_argument(
        "--fleet",
        metavar="NAME",
        help="the fleet's name in every key expression (default: one per run); a split fleet needs the same on "
        "every fdi up",
    )
    router = sp.add_mutually_exclusive_group()
    router.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="join the router at tcp/HOST:PORT (a zenohd, or another fdi up's) instead of starting one",
    )
    router.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="the router started here listens on tcp/HOST:PORT (default: a free port on 127.0.0.1; "
        "tcp/0.0.0.0:PORT for every interface)",
    )
    sp.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a Zenoh JSON5 config every session starts from (TLS, timeouts); fdi sets the mode, endpoints, "
        "scouting and credentials over it",
    )
    sp.add_argument(
        "--secrets",
        metavar="DIR",
        help="secure mode of a split fleet: the users and passwords, one folder for every fdi up of the fleet "
        "(the first makes it; copy it to the other hosts)",
    )
    sp.add_argument("--runs-dir", default="runs", help="where run folders go (default: runs)")
    sp.add_argument("--run-dir", help=argparse.SUPPRESS)
    sp.set_defaults(func=cmd_up)

    for name, func, text in (
        ("ps", cmd_ps, "list the services of a deployment"),
        ("down", cmd_down, "stop a detached deployment cleanly"),
    ):
        sp = sub.add_parser(name, help=text, description=text + " (default: runs/latest)")
        sp.add_argument("run", nargs="?", help="run folder or name (default: the latest)")
        sp.add_argument("--runs-dir", default="runs")
        sp.set_defaults(func=func)

    sp = sub.add_parser(
        "logs",
        help="print a deployment's logs",
        description="Print one service's log, or every log prefixed by its service name; -f follows them "
        "(as tail -f) until the run stops or Ctrl-C.",
    )
    sp.add_argument("service", nargs="?", help="router, recorder, diagnoser, a robot id or deploy")
    sp.add_argument("--run", help="run folder or name (default: the latest)")
    sp.add_argument("--runs-dir", default="runs")
    sp.add_argument("-n", "--tail", type=int, help="only the last N lines (with -f: 10 unless given)")
    sp.add_argument("-f", "--follow", action="store_true", help="keep printing new lines until the run stops")
    sp.set_defaults(func=cmd_logs)

    sp = sub.add_parser(
        "inject",
        help="inject a fault into a running deployment",
        description="Send a fault to ROBOT over its command key, e.g. "
        "`fdi inject s1 --kind offset --target x --magnitude 0.5`. Without --start the fault "
        "starts at the robot's current time.",
    )
    sp.add_argument("robot")
    sp.add_argument("--kind", default="offset", help="fault kind (see docs/scenario.md), default offset")
    sp.add_argument("--target", help="x/y (sensor) or omega/a (actuator)")
    sp.add_argument("--magnitude", type=float)
    sp.add_argument("--start", type=float, help="simulation time (s); default: now")
    sp.add_argument("--end", type=float)
    sp.add_argument("--period", type=float)
    sp.add_argument("--duty", type=float)
    sp.add_argument("--clear", action="store_true", help="clear the robot's faults instead")
    sp.add_argument("--run", help="run folder or name (default: the latest)")
    sp.add_argument("--runs-dir", default="runs")
    sp.set_defaults(func=cmd_inject)

    sp = sub.add_parser(
        "diagnose",
        help="re-run the diagnoser on a recording",
        description="Read RECORDING.mcap (scenario, faults and residuals are in it) and "
        "diagnose it again, possibly with other thresholds or another detector.",
    )
    sp.add_argument("recording")
    sp.add_argument("--thresholds", metavar="FILE")
    sp.add_argument("--detector", choices=DETECTORS)
    sp.add_argument("--decision", choices=DECISIONS, help="override [diagnoser] decision (local or table)")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_diagnose)

    sp = sub.add_parser(
        "export",
        help="rewrite a recording for the Foxglove app: poses, residuals, bands, diagnosis",
        description="Read RECORDING.mcap (msgpack, which Foxglove does not decode) and write OUT.mcap with "
        "Foxglove's own schemas for the poses (FrameTransform and PoseInFrame per robot, true and estimated) "
        "and JSON channels with JSON schemas for the residuals, the calibrated bands, the diagnosis events "
        "(also as Log messages) and every other message, at the recording's log times.",
        epilog="example: fdi export runs/latest/recording.mcap -o paper.foxglove.mcap   (then open it in Foxglove)",
    )
    sp.add_argument("recording")
    sp.add_argument("-o", "--output", metavar="OUT", help="default: RECORDING.foxglove.mcap beside it")
    sp.add_argument(
        "--thresholds", metavar="FILE", help="thresholds for the bands (default: thresholds.json beside the recording)"
    )
    sp.set_defaults(func=cmd_export)

    sp = sub.add_parser("recover", help="rebuild a valid MCAP file from a killed recorder's file")
    sp.add_argument("recording")
    sp.add_argument("-o", "--output", help="default: RECORDING.recovered.mcap")
    sp.set_defaults(func=cmd_recover)

    # Services started by `fdi up`; runnable by hand for debugging.
    def service_opts(sp: argparse.ArgumentParser) -> None:
        scenario_opts(sp)
        sp.add_argument("--router", required=True, metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
        sp.add_argument("--fleet", required=True, help="fleet name of the key expressions")

    sp = sub.add_parser("agent", help="(service) one robot process")
    service_opts(sp)
    clock_opts(sp)
    sp.add_argument("--robot", required=True)
    sp.add_argument("--t0", type=float, help="wall-clock start (restart of a realtime robot)")
    sp.set_defaults(func=cmd_agent)

    sp = sub.add_parser("diagnoser", help="(service) the central diagnoser process")
    service_opts(sp)
    clock_opts(sp)
    sp.add_argument("--thresholds", metavar="FILE")
    sp.add_argument("-o", "--output", help="write the summary JSON here")
    sp.add_argument("--t0", type=float, help="wall-clock start of a running run: a restart, which asks the recorder")
    sp.set_defaults(func=cmd_diagnoser)

    sp = sub.add_parser("recorder", help="(service) the MCAP recorder process")
    service_opts(sp)
    sp.add_argument("-o", "--output", required=True)
    sp.add_argument("--t0", type=float, help="wall-clock start of a running run: a restart, which takes over -o first")
    sp.set_defaults(func=cmd_recorder)

    sp = sub.add_parser("foxglove", help="(service) the Foxglove bridge: the fleet live on a WebSocket")
    service_opts(sp)
    sp.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0: any free port)")
    sp.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: loopback only)")
    sp.add_argument("--thresholds", metavar="FILE", help="thresholds for the bands (default: no bands)")
    sp.add_argument("--t0", type=float, help="wall-clock start of a running run (a restart; not needed here)")
    sp.set_defaults(func=cmd_foxglove)

    sp = sub.add_parser("router", help="(service) the Zenoh router")
    sp.add_argument("--listen", required=True, metavar="ENDPOINT")
    sp.add_argument("--fleet", required=True)
    sp.add_argument("--secure", metavar="DIR", help="users.txt and acl.json: only those users, each with its rights")
    sp.set_defaults(func=cmd_router)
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
    except FdiError as e:
        sys.stderr.write(f"fdi: error: {e}\n")
        return EXIT_FAILED if isinstance(e, DeployError) else EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("fdi: interrupted\n")
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away (`fdi calibrate ... | head`): stop quietly, as a Unix tool does.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
