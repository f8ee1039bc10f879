"""The Python API: load, simulate, diagnose, calibrate, and run the experiments; the CLI calls the same functions.

Every function takes a :class:`~fdi.base.scenario.Scenario` (``load`` reads a file
or a shipped scenario's name) and returns a frozen value of ``fdi.results`` whose
``to_dict()`` is the JSON its command prints. Errors are :class:`~fdi.errors.FdiError`
subclasses whose messages name the parameter or key at fault.

Examples
--------
>>> import fdi
>>> run = fdi.simulate(fdi.load("paper"), seed=1)
>>> fdi.diagnose(run).isolated
['m']
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from fdi.base.scenario import Scenario
from fdi.base.trace import Trace
from fdi.diagnoser.isolability import Analysis
from fdi.diagnoser.thresholds import Thresholds
from fdi.experiments.cluster import Cluster, ClusterSpec
from fdi.recorder.reader import Recording
from fdi.results import Diagnosis, Result, Run

log = logging.getLogger("fdi")

__all__ = [
    "calibrate",
    "campaign",
    "compare",
    "diagnose",
    "generate",
    "isolability",
    "load",
    "margin",
    "mc",
    "read_recording",
    "recorded_run",
    "report",
    "scenarios",
    "simulate",
    "sweep",
    "thresholds_for",
]

#: ``on_progress(done, total, what)``: how far a long experiment is.
Progress = Callable[[int, int, str], None]


def scenarios() -> dict[str, str]:
    """The scenarios that ship with fdi: name (a valid :func:`load` argument) -> one line on what it is for."""
    from fdi.base.loader import load as load_file
    from fdi.base.loader import shipped

    return {name: load_file(path).description for name, path in shipped().items()}


def load(name_or_path: str | Path) -> Scenario:
    """Read and check a scenario.

    Parameters
    ----------
    name_or_path : a scenario file, or the name of a shipped one (:func:`scenarios`); a
        file of that name in the current folder wins.

    Returns
    -------
    Scenario
        Frozen; change keys with :meth:`~fdi.base.scenario.Scenario.replace`.

    Raises
    ------
    ScenarioError
        The file cannot be read, or a key or value is wrong: the message names the file and key.

    Examples
    --------
    >>> fdi.load("paper").replace({"faults[0].robot": "s1"}).faults[0].robot
    's1'
    """
    from fdi.base.loader import load as load_file

    return load_file(name_or_path)


def generate(topology: str, robots: int, base: str | Path = "paper", name: str | None = None) -> tuple[str, Scenario]:
    """A generated fleet with the settings of ``base`` (as ``fdi generate``).

    Parameters
    ----------
    topology : ``chain``, ``star``, ``tree``, ``ring`` or ``robust`` (W-MSR's, ``fdi.base.fleets``).
    robots : how many, the leader ``m`` included (the others are ``r1`` ... ``r<N-1>``).
    base : the scenario (file or shipped name) whose noise, tuning, faults and settings it takes.
    name : the new scenario's name (default ``<topology><robots>``).

    Returns the scenario file's text, and the scenario it loads to.
    """
    from fdi.base.fleets import fleet_toml
    from fdi.base.loader import loads
    from fdi.errors import ScenarioError

    try:
        text = fleet_toml(load(base).as_dict(), topology, robots, name)
    except ValueError as e:
        raise ScenarioError(str(e)) from e
    return text, loads(text, source=f"<{topology} {robots}>")


def calibrate(scenario: Scenario, runs: int | None = None, recordings: Sequence[str | Path] = ()) -> Thresholds:
    """Each residual channel's band from fault-free runs of ``scenario``: simulated, or recorded.

    Parameters
    ----------
    scenario : the scenario; its faults are left out, its links kept (they change the nominal residuals).
    runs : how many fault-free runs (default ``[diagnoser] calibration_runs``, seeds ``calibration_seed + i``).
    recordings : recordings of fault-free runs of the real fleet (``fdi up``'s ``recording.mcap``) to calibrate
        from instead of the simulator: what a robot fdi does not simulate (``plant = "ros2"``) really does.

    Returns
    -------
    Thresholds
        Mean and standard deviation per robot and channel; ``.save(path)`` writes ``fdi calibrate``'s file.

    Raises
    ------
    RecordingError
        A recording that cannot be read, of another fleet, with faults in it, or too short after the warm-up.
    """
    if recordings:
        return _calibrate_recordings(scenario, [Path(p) for p in recordings])
    from fdi.diagnoser.calibration import calibrate_scenario

    return calibrate_scenario(scenario, runs=runs)


def _calibrate_recordings(scenario: Scenario, paths: list[Path]) -> Thresholds:
    """Thresholds from recorded fault-free runs (:func:`calibrate`'s ``recordings``)."""
    from fdi.diagnoser.thresholds import calibrate as from_samples
    from fdi.diagnoser.thresholds import channel_samples, staleness
    from fdi.errors import RecordingError, ThresholdsError, listed
    from fdi.recorder.reader import read_recording

    d, ids, runs = scenario.diagnoser, scenario.ids, []
    for path in paths:
        rec = read_recording(path)
        if rec.scenario.ids != ids:
            raise RecordingError(f"{path}: a run of {listed(rec.scenario.ids)}, not of {scenario.name}'s fleet")
        if acting := [f for f in rec.faults if f.start < rec.scenario.duration]:
            raise RecordingError(
                f"{path}: not fault-free ({acting[0].kind} on {acting[0].edge} from t = {acting[0].start:g} s); "
                "calibrate on runs of fdi up --no-faults"
            )
        if rec.summary and rec.summary.get("overloads"):
            log.warning("%s: recorded in an overload (the fleet did not keep real time): its bands are wide", path)
        residuals = rec.trace.residuals_in_order()
        runs.append((channel_samples(residuals, ids, d.warmup, d.isum_window),
                     staleness(residuals, ids, d.warmup, d.late_window)))  # fmt: skip
    try:
        return from_samples(runs, ids, d.warmup, scenario.name, (), d.isum_window)
    except ThresholdsError as e:
        raise RecordingError(f"{', '.join(map(str, paths))}: {e}") from None


def thresholds_for(scenario: Scenario, thresholds: Thresholds | str | Path | None) -> Thresholds:
    """``thresholds`` as given (a file is read and checked against the fleet), or calibrated now."""
    from fdi.diagnoser.thresholds import load as load_thresholds

    if isinstance(thresholds, Thresholds):
        return thresholds
    if thresholds is not None:
        return load_thresholds(thresholds, scenario.ids)
    return calibrate(scenario)


def simulate(scenario: Scenario, seed: int | None = None, thresholds: Thresholds | str | Path | None = None) -> Run:
    """Simulate one run of ``scenario`` in this process (every robot's core in lockstep, as ``fdi sim``).

    Parameters
    ----------
    scenario : what to run.
    seed : override the scenario's seed.
    thresholds : the bands to judge the run by: loaded, a file, or None to calibrate first.

    Returns
    -------
    Run
        The trace with numpy arrays per robot (:meth:`Run.robot`), the thresholds and the faults.

    Examples
    --------
    >>> run = fdi.simulate(fdi.load("paper"), seed=1)
    >>> run.robot("s1").reference.shape
    (3000, 4)
    """
    from fdi.agents.sim import simulate as run_sim
    from fdi.diagnoser.calibration import calibrate_and_simulate

    sc = scenario if seed is None else scenario.with_seed(seed)
    started = time.perf_counter()
    trace: Trace | None
    if sc.recovery:  # the diagnoser acts during the run: it is stepped with the simulator
        from fdi.diagnoser.pipeline import Online

        online = Online(sc, thresholds_for(sc, thresholds))
        th, trace = online.thresholds, run_sim(sc, on_step=online)
    elif thresholds is None:
        th, trace = calibrate_and_simulate(sc)
        assert trace is not None
    else:
        th, trace = thresholds_for(sc, thresholds), run_sim(sc)
    return Run(sc, th, trace, sc.faults, time.perf_counter() - started)


def read_recording(path: str | Path) -> Recording:
    """Read a recording of ``fdi up`` back.

    Returns
    -------
    Recording
        Its scenario, seed, faults (run-time ones too), trace, events and summary.

    Raises
    ------
    RecordingError
        Not an MCAP file, or no run header in it.
    """
    from fdi.recorder.reader import read_recording as read

    return read(path)


def recorded_run(recording: Recording, thresholds: Thresholds | str | Path | None = None) -> Run:
    """The run a recording holds, judged against ``thresholds`` (default: calibrated on its scenario)."""
    return Run(recording.scenario, thresholds_for(recording.scenario, thresholds), recording.trace, recording.faults)


def diagnose(
    run: Run | Recording,
    thresholds: Thresholds | str | Path | None = None,
    detector: str | None = None,
    decision: str | None = None,
) -> Diagnosis:
    """Diagnose a run (or a recording) against its ground truth, as the diagnoser process does.

    Parameters
    ----------
    run : a :class:`Run` (from :func:`simulate`) or a :class:`Recording` (from :func:`read_recording`).
    thresholds : default the run's own; a recording's are calibrated on its scenario.
    detector, decision : override the scenario's ``[diagnoser]`` settings (``fdi diagnose --detector``).

    Returns
    -------
    Diagnosis
        ``.isolated``, ``.identified``, ``.events``, ``.detection_delay_s``, ``.false_alarms``; ``.to_dict()`` is
        ``fdi sim --json``.
    """
    from fdi.diagnoser.calibration import with_glr_if_needed
    from fdi.diagnoser.pipeline import diagnose as diagnose_stream

    if isinstance(run, Recording):
        run = recorded_run(run, thresholds)
    scenario = run.scenario if detector is None else run.scenario.with_detector(detector)
    scenario = scenario if decision is None else scenario.with_decision(decision)
    th = run.thresholds if thresholds is None else thresholds_for(scenario, thresholds)
    th = with_glr_if_needed(th, scenario)
    _, summary = diagnose_stream(scenario, run.trace.residuals_in_order(), th, run.faults)
    return Diagnosis(summary)


# --------------------------------------------------------------------------- experiments


@contextlib.contextmanager
def _cluster(spec: ClusterSpec | None, shards: Path | None = None) -> Iterator[Cluster | None]:
    """The dask cluster ``spec`` asks for, for the length of an experiment; None: in this process.

    Its finished shards are kept in ``shards`` until the experiment ends well, and
    read back from there when ``spec.resume``.
    """
    if spec is None:
        yield None
        return
    from fdi.errors import UserError
    from fdi.experiments.cluster import Cluster, ShardStore

    if spec.resume and shards is None:
        raise UserError("--resume: this experiment keeps no shards to resume from")
    store = ShardStore(shards, spec.resume) if shards is not None else None
    if store is not None and spec.resume and not store.folder.is_dir():
        import sys

        sys.stderr.write(f"fdi: --resume: no finished shards in {store.folder}: every shard runs\n")
    with Cluster(spec, store) as cluster:
        yield cluster
    if store is not None:
        store.clear()


def mc(
    scenario: Scenario,
    runs: int = 400,
    first_seed: int = 10_000,
    thresholds: Thresholds | str | Path | None = None,
    on_progress: Progress | None = None,
    cluster: ClusterSpec | None = None,
    shards: Path | None = None,
) -> Result:
    """Many runs at once (numpy over the runs), judged by the scenario's detector (``fdi mc``).

    Parameters
    ----------
    scenario : what the batch models: sensor offsets and actuator faults, no link impairments.
    runs : how many; their seeds are ``first_seed``, ``first_seed + 1``, ...
    thresholds : default a calibration on batch runs (the scalar calibration's seeds).
    on_progress : ``(done, total, what)`` after each chunk of runs.
    cluster : run the chunks on dask (``fdi.experiments.cluster``); the same figures, to the bit.
    shards : where a cluster run keeps its finished shards (``cluster.resume`` goes on from them).

    Returns
    -------
    Result
        ``fdi mc --json``'s object: false alarms per robot-hour, isolation, detection delays, identification
        (``identification``, ``identified_right``, ``false_identifications``), speed.
    """
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.mc import calibrate_batch, check_supported, mc_summary, run_batch

    check_supported(scenario)
    if thresholds is None:
        th = calibrate_batch(scenario, calibration_seeds(scenario))
    else:
        th = thresholds_for(scenario, thresholds)

    hours_per_run = len(scenario.ids) * (scenario.duration - scenario.diagnoser.warmup) / 3600.0

    def chunk(done: int, total: int, shards_done: int, shards: int) -> None:
        if on_progress is not None:
            on_progress(done, total, f"shard {shards_done} of {shards}: {done} of {total} runs simulated and judged "
                        f"({done * hours_per_run:.1f} robot-hours)")  # fmt: skip

    with _cluster(cluster, shards) as c:
        result = run_batch(scenario, th, runs, first_seed=first_seed, on_chunk=chunk, cluster=c)
    return Result("mc", mc_summary(scenario, result, first_seed))


def containment(
    scenario: Scenario,
    runs: int = 20,
    first_seed: int = 10_000,
    thresholds: Thresholds | str | Path | None = None,
    wmsr: bool = False,
) -> Result:
    """How far each run's fault takes the fleet off its path, recovery off and on (and under W-MSR), ``fdi mc
    --recover [--wmsr]``: ``off``, ``on``, ``wmsr`` (``contained``, ``back_s_median``, ``max_m_median``), actions."""
    from fdi.base.graph import Consensus
    from fdi.experiments.containment import containment as contain

    sc = replace(scenario, recovery=False, consensus=Consensus())  # the mean; W-MSR is the third arm
    th, f = thresholds_for(sc, thresholds), scenario.consensus.f if wmsr else 0
    return Result("containment", contain(sc, th, list(range(first_seed, first_seed + runs)), wmsr=f))


def compare(
    scenario: Scenario,
    runs: int = 1200,
    faulty_runs: int = 200,
    out: Path | None = None,
    on_progress: Progress | None = None,
    cluster: ClusterSpec | None = None,
    offsets: tuple[float, ...] | None = None,
) -> Result:
    """The detectors on the same batch runs: false alarms, delay, ROC, smallest offset found (``fdi compare``).

    ``cluster``: the batches' shards on dask (``fdi.experiments.cluster``), the same figures to the bit,
    kept in ``out/shards`` until done (``cluster.resume`` goes on from them). ``offsets``: the sizes (m)
    of the detection curve (default ``fdi.experiments.detectors.OFFSETS``; the ROC's 0.1 m is always
    one), each a batch of ``faulty_runs``.
    """
    from fdi.diagnoser.calibration import calibration_seeds
    from fdi.experiments.detectors import OFFSETS, plot_comparison
    from fdi.experiments.detectors import compare as run_compare
    from fdi.experiments.mc import calibrate_batch, check_supported

    check_supported(scenario)
    th = calibrate_batch(scenario, calibration_seeds(scenario), glr=True)  # every detector is compared, glr too
    with _cluster(cluster, out / "shards" if out is not None else None) as c:
        data = run_compare(scenario, th, runs, faulty_runs, on_progress, offsets or OFFSETS, cluster=c)
    files = (plot_comparison(data, out),) if out is not None else ()
    return Result("compare", data, files)


def sweep(
    scenario: Scenario,
    out: Path,
    delays: str = "0,50,100,200",
    seeds: int = 3,
    edge: str | None = None,
    all_edges: bool = False,
    resume: bool = False,
    on_point: Callable[[dict[str, Any], int, int], None] | None = None,
    cluster: ClusterSpec | None = None,
    **options: Any,
) -> Result:
    """Link delay against detection, isolation, false alarms and tracking, one row per (delay, seed, robot).

    ``options`` are :class:`~fdi.experiments.sweep.SweepSpec`'s: ``jitter_ms``, ``loss``,
    ``backend`` (``deploy``: real deployments, or ``sim``), ``speed``, ``workers`` (local
    processes of the sim backend; ``cluster``: its points on dask instead).
    """
    from fdi.experiments.sweep import SweepSpec, plot_sweep, run_sweep

    spec = SweepSpec.of(scenario, out, delays, seeds, edge, all_edges, **options)
    with _cluster(cluster) as c:  # its points.jsonl is what --resume goes on from
        rows = run_sweep(spec, scenario, resume=resume, on_point=on_point, cluster=c)
    figure = plot_sweep(rows, scenario.ids, out)
    return Result("sweep", {"rows": rows}, (out / "rows.csv", out / "rows.json", figure))


def campaign(
    base: Scenario,
    out: Path | None = None,
    on_progress: Progress | None = None,
    cluster: ClusterSpec | None = None,
    **options: Any,
) -> Result:
    """Every fault kind on every robot of several fleets and couplings: signature tables, confusion matrices.

    ``options`` are :class:`~fdi.experiments.campaign.CampaignSpec`'s: ``topologies``,
    ``couplings``, ``kinds``, ``seeds``, ``workers`` (local processes; ``cluster``: on dask instead, its
    finished runs kept in ``out/shards`` until done, for ``cluster.resume``).
    """
    from fdi.experiments.campaign import CampaignSpec, run_campaign, save

    spec = CampaignSpec(base, **options)
    with _cluster(cluster, out / "shards" if out is not None else None) as c:
        data = run_campaign(spec, on_case=on_progress, cluster=c)
    return Result("campaign", data, (save(data, out),) if out is not None else ())


def isolability(scenario: Scenario) -> tuple[Analysis, Scenario]:
    """Which single faults of the fleet cannot be told apart (``fdi isolability``), and the scenario that fixes it.

    Returns
    -------
    (Analysis, Scenario)
        The analysis (:mod:`fdi.diagnoser.isolability`), and ``scenario`` without the
        edges it says to remove (``scenario`` itself when nothing needs to go).

    Raises
    ------
    ScenarioError
        A fleet of more than :data:`~fdi.diagnoser.isolability.ANALYSED_UP_TO` robots: the patterns of
        every fault are quadratic in the fleet (a ring's every robot reaches all the others).
    """
    from fdi.diagnoser.isolability import ANALYSED_UP_TO, analyse, isolable_scenario
    from fdi.errors import ScenarioError

    if len(scenario.ids) > ANALYSED_UP_TO:
        raise ScenarioError(
            f"{scenario.source}: robots: the isolability analysis compares every fault's pattern, N^2 residuals "
            f"for N robots; it takes fleets of up to {ANALYSED_UP_TO} robots, this one has {len(scenario.ids)}"
        )
    analysis = analyse(scenario.ids, scenario.adjacency, scenario.coupling)
    return analysis, isolable_scenario(scenario, analysis)


def margin(base: Scenario, on_point: Callable[[str, float], None] | None = None, **options: Any) -> Result:
    """Consensus under delay: each follower's tracking error, simulated, predicted and deployed; the margin.

    ``options`` are :class:`~fdi.experiments.margin.MarginSpec`'s: ``topologies``,
    ``delays_ms``, ``criterion``, ``deploy_at``, ``speed``.
    """
    from fdi.experiments.margin import MarginSpec, measure_margin

    return Result("margin", measure_margin(base, MarginSpec(**options), on_point))


def report(
    scenario: str | Path = "paper", out: Path = Path("report"), size: str = "thorough", page: Path | None = None,
    say: Callable[[str], None] = lambda s: None, cluster: ClusterSpec | None = None,
) -> Path:  # fmt: skip
    """The standard experiments written up as markdown (``OUT/index.md``, or ``page``); the page's path.

    ``cluster``: the experiments' shards on dask, the same figures (the margin runs here).
    """
    from fdi.experiments.report import ReportSpec, write_report

    spec = ReportSpec(scenario, out, size, page)  # checked before a cluster starts
    with _cluster(cluster) as c:
        return write_report(spec, say, c)
