"""Every shell command of the README and of ``docs/`` works as written: run here at a small size, or named.

A *command* is a line of a ``sh`` block, or an inline code span that starts with
``make``, ``time``, ``CI=``, ``pytest``, ``.venv/bin/`` or ``fdi <subcommand>`` with a
positional argument (``fdi sim`` alone names a command, it does not run one). Each
must be classified below: run (in a sandbox with a shortened paper scenario and
smaller sizes), covered by a named test of this suite (it runs the same command, at
a size or with probes this file cannot), a Makefile target (checked to exist and to
run what the README says), or a benchmark script (its ``--help`` must work: its
numbers take minutes and are reproduced by hand). A README command that is none of
these fails the test, so a new command cannot go in untried. ``docs/results.md`` is left
out: ``fdi report`` writes it, and the report's test checks the commands it names.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .helpers import ROOT, scenario_file

README = ROOT / "README.md"
#: The pages whose commands are checked: the README, then every page of docs/ but the generated one.
PAGES = (README, *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "results.md"))
BIN = Path(sys.executable).parent

MULTIHOST = "tests/test_multihost.py::"
SPLIT = MULTIHOST + "test_the_paper_fleet_split_over_three_network_namespaces"
CLOCK = MULTIHOST + "test_followers_on_a_host_whose_clock_is_ahead_wait_and_say_so"
ZENOH_CLI = MULTIHOST + "test_two_fdi_ups_on_loopback_over_tls_seen_by_zenoh_cli"
SHARDED_SPLIT = MULTIHOST + "test_a_sharded_fleet_split_over_two_parts_each_with_its_own_shard"
CAMPAIGN_RECOVER = (
    "tests/test_experiments.py::test_the_campaign_with_recovery_contains_offsets_and_reroutes_around_crashes"
    " (the sensed chain's offsets and crashes)"
)
CLUSTER = "tests/test_cluster.py::test_mc_on_a_scheduler_and_two_workers_prints_the_same_json_with_one_killed"
RECORDED_ROS2 = (
    "tests/test_ros2.py::test_a_ros2_robot_is_isolated_for_its_own_fault_with_thresholds_from_its_recordings"
    " (two fault-free runs recorded, calibrated from, then the faulty run)"
)
#: Commands another test runs, with that test (file::function), and why not here.
COVERED = {
    "make test": "the CI itself (.ci/run runs it on a fresh clone)",
    "make results": "tests/test_experiments.py::test_report_writes_every_section_with_its_command_and_figures",
    "fdi report --page docs/results.md -o docs/results":
        "tests/test_experiments.py::test_report_writes_every_section_with_its_command_and_figures",
    "fdi up scenarios/paper.toml --foxglove 8765": "tests/test_foxglove.py (a free port instead of 8765)",
    "fdi sweep scenarios/paper.toml --delays 0,50,100,200 --seeds 3":
        "tests/test_experiments.py::test_deploy_sweep_measures_the_delay_on_real_processes",
    "fdi margin --deploy-at 200,600":
        "tests/test_experiments.py::test_the_delay_margin_matches_the_theory_of_a_late_message",
    "fdi campaign": "tests/test_experiments.py::test_the_campaign_confusion_of_the_paper_offsets_is_diagonal",
    "fdi campaign --quick": "tests/test_experiments.py::test_the_campaign_confusion_of_the_paper_offsets_is_diagonal",
    "fdi campaign --topologies ring":
        "tests/test_experiments.py::test_the_campaign_confusion_of_the_paper_offsets_is_diagonal",
    "fdi campaign --base ring5-isolable.toml --topologies own":
        "tests/test_isolability.py::test_the_campaign_of_the_advised_scenario_is_diagonal_where_the_ring_s_was_not"
        " (one coupling, one kind, one seed)",
    "fdi compare scenarios/paper.toml --fault-on s1 --runs 4800":
        "tests/test_experiments.py::test_compare_ranks_the_detectors_on_the_same_runs (24 runs, 9 s long)",
    "fdi bench": "tests/test_bench.py::test_bench_prints_figures_with_same_run_baselines",
    "fdi isolability paper --model":
        "tests/test_structural.py::test_on_the_paper_chain_only_the_model_separates_the_faults_of_one_robot"
        " (in-process; it needs the analysis extra, which the tour does not assume)",
    "fdi generate star 100 -o s100.toml": "tests/test_host_deploy.py (a generated 6-chain in hosts of 3)",
    "fdi generate ring 100000 -o big.toml":
        "tests/test_inputs.py::test_a_ring_of_100000_generates_and_loads_within_2_gb",
    "fdi up s100.toml --robots-per-process 100 --no-faults":
        "tests/test_host_deploy.py::test_lockstep_hosts_give_the_simulator (a 6-chain in hosts of 3)",
    "fdi generate star 500 -o s.toml": "tests/test_host_deploy.py (a generated 6-chain in hosts of 3)",
    "fdi up s.toml --robots-per-process 250 --no-faults":
        "tests/test_host_deploy.py::test_lockstep_hosts_give_the_simulator (docs/scale.md measures the 500-star)",
    "fdi margin": "tests/test_experiments.py::test_the_delay_margin_matches_the_theory_of_a_late_message",
    "fdi chaos scenarios/paper.toml --plan examples/chaos.toml --speed 2":
        "tests/test_chaos.py::test_a_sixty_second_plan_of_a_router_a_diagnoser_a_link_and_a_sensor_matches_row_for_row"
        " (at speed 3)",
    "fdi inject s1 --kind link_down --from m --duration 5":
        "tests/test_link_faults.py::test_a_link_fault_injected_at_run_time_is_a_link (with --start 15)",
    "fdi report": "tests/test_experiments.py::test_report_writes_every_section_with_its_command_and_figures",
    "fdi campaign --recover": CAMPAIGN_RECOVER,
    "fdi campaign --quick --recover": CAMPAIGN_RECOVER,
    "fdi up paper --recover":
        "tests/test_recovery.py::test_up_recovers_the_paper_fault_and_routes_around_a_crash_over_zenoh",
    "fdi mc robust6.toml --recover --wmsr --runs 10":
        "tests/test_wmsr.py::test_fdi_mc_recover_wmsr_runs_the_three_arms_on_the_same_seeds (one seed)",
    "fdi mc robust6.toml --fault-on r3 --recover --wmsr --runs 10":
        "tests/test_wmsr.py::test_fdi_mc_recover_wmsr_runs_the_three_arms_on_the_same_seeds (one seed, on m)",
    "fdi mc paper --recover --no-faults --runs 480": "tests/test_recovery.py::test_no_action_without_a_fault (one run)",
    "fdi mc paper --recover --runs 20":
        "tests/test_recovery.py::test_fdi_mc_recover_measures_containment_off_and_on (2 runs, each three scalar ones)",
    # Fleets across machines: the namespace test, two hosts, a clock shifted on one of them, zenoh-cli watching.
    ".venv/bin/pytest tests/test_multihost.py -k namespaces": SPLIT,
    ".venv/bin/fdi up scenarios/paper.toml --fleet paper-1 --only m,diagnoser,recorder --listen tcp/0.0.0.0:7447"
    " --secrets fleet-secrets": SPLIT,
    ".venv/bin/fdi up scenarios/paper.toml --fleet paper-1 --only s1,s2 --connect tcp/10.0.0.1:7447"
    " --secrets fleet-secrets": SPLIT,
    ".venv/bin/fdi up tree10.toml --diagnoser-shards 2 --fleet t10 --only router,diagnoser,recorder,m,r1,r3,r7,r8"
    " --listen tcp/0.0.0.0:7447 --secrets fleet-secrets": SHARDED_SPLIT,
    ".venv/bin/fdi up tree10.toml --diagnoser-shards 2 --fleet t10 --only diagnoser-s2,r2,r4,r5,r6,r9 --connect"
    " tcp/10.0.0.1:7447 --secrets fleet-secrets": SHARDED_SPLIT,
    "mkdir -p /tmp/skew && printf 'import os, time\\n_t = time.time\\ntime.time = lambda: _t() + "
    "float(os.environ[\"FDI_CLOCK_OFFSET\"])\\n' > /tmp/skew/sitecustomize.py":
        CLOCK,
    ".venv/bin/fdi up scenarios/paper.toml --no-secure --fleet skew --except s1,s2 --listen tcp/127.0.0.1:7447 &":
        CLOCK,
    "PYTHONPATH=/tmp/skew FDI_CLOCK_OFFSET=0.03 .venv/bin/fdi up scenarios/paper.toml --no-secure --fleet skew"
    " --only s1,s2 --connect tcp/127.0.0.1:7447": CLOCK,
    ".venv/bin/zenoh --mode client --connect tcp/127.0.0.1:7447 --cfg scouting/multicast/enabled:false liveliness get"
    " -k 'fdi/skew/alive/*'": ZENOH_CLI,
    ".venv/bin/zenoh --mode client --connect tcp/127.0.0.1:7447 --cfg scouting/multicast/enabled:false subscribe"
    " -k 'fdi/skew/diagnosis' --line '{key} {value}'": ZENOH_CLI,
    # ROS 2 (docs/ros2.md): the tests use ROS 2's own code where the page uses the ros2 command line,
    # which the package index does not have.
    "pip install 'fdi-fleet[ros2]'": "the Makefile's install (.[test,ros2]), which every test runs in",
    "export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST": "tests/test_ros2.py::ros_env (every ROS 2 process of the tests)",
    "ros2 topic echo /diagnostics":
        "tests/test_ros2.py::test_a_ros2_node_hears_the_isolation_on_diagnostics_within_a_second_and_every_pose"
        " (a plain rclpy subscriber)",
    "ros2 bag info paper_bag/":
        "tests/test_ros2.py::test_fdi_export_rosbag2_of_a_live_run_has_every_topic_at_its_times (read by rosbags)",
    "python examples/ros2_unicycle.py --robot s1 --initial -0.3 0 0 0.5 --fault-at 15 --offset 0.5 &":
        "tests/test_ros2.py::test_a_ros2_robot_is_isolated_for_its_own_fault_with_thresholds_from_its_recordings"
        " (fault at 6 s of 10)",
    "fdi up scenarios/paper_ros2.toml":
        "tests/test_ros2.py::test_a_ros2_robot_is_isolated_for_its_own_fault_with_thresholds_from_its_recordings"
        " (at speed 1)",
    "kill %1": "tests/test_ros2.py::robot_run (the robot's process group is ended)",
    "fdi up scenarios/paper_ros2.toml --no-faults --runs-dir runs/clean": RECORDED_ROS2,
    "fdi calibrate scenarios/paper_ros2.toml --recordings runs/clean/*/recording.mcap -o ros2.json": RECORDED_ROS2,
    "fdi up scenarios/paper_ros2.toml --thresholds ros2.json": RECORDED_ROS2,
    # dask (docs/cluster.md): the two machines are played on loopback by the test.
    "pip install 'fdi-fleet[cluster]'": "the Makefile's install (.[test,ros2,cluster]), which every test runs in",
    "dask scheduler --host 10.0.0.1 --port 8786": CLUSTER,
    "dask worker tcp://10.0.0.1:8786 --nthreads 1 --nworkers 2": CLUSTER,
    "fdi mc scenarios/paper.toml --no-faults --runs 48000 --scheduler tcp://10.0.0.1:8786": CLUSTER,
    "dask worker tcp://10.0.0.1:8786 --nthreads 1 --nworkers 1 --resources fdi-deploy=1": CLUSTER
    + " (the deploy resource: a refusal without it, one per machine)",
    "fdi sweep scenarios/paper.toml --delays 0,50,100,200 --seeds 4 --scheduler tcp://10.0.0.1:8786":
        "tests/test_cluster.py::test_a_deploy_sweep_on_two_local_workers_gives_the_same_rows_one_deployment_at_a_time",
}  # fmt: skip
#: Makefile targets the README names, and the recipe line each must contain.
MAKE = {
    "make run": "fdi up scenarios/paper.toml",
    "make soak": "pytest -q -ra -m soak",
    "make test-fast": "pytest -q -ra -n 2 -m 'not multiprocess and not slow and not soak'",
}
#: Smaller sizes: (pattern, replacement) applied to a command before it runs.
SHRINK = (
    (r"--runs \d+", "--runs 12"),
    (r"--faulty-runs \d+", "--faulty-runs 6"),
    (r"--seeds \d+", "--seeds 1"),
    (r"--delays [\d,]+", "--delays 0,100"),
    (r"--repeat \d+", "--repeat 1"),
    (r"^(fdi compare \S+) --quick", r"\1"),  # the small --runs below, not --quick's 200
)
#: Options added where a command relies on a long default: subcommand -> (option, value) pairs.
SMALL_DEFAULTS = {
    "compare": (("--runs", "12"), ("--faulty-runs", "6"), ("--offsets", "0.1,0.5")),  # a batch per offset
    "sweep": (("--delays", "0,100"), ("--seeds", "1")),
    "up": (("--speed", "4"), ("--no-plots", None)),
}
#: ``fdi bench`` figures that take many minutes of real fleets: a command that asks only for them is a
#: benchmark (checked to name real figures; its numbers are reproduced by hand).
LONG_BENCHES = (
    "diagnoser_judge_per_s", "isolation_latency", "scale_star", "scale_chain", "scale_star_hosts",
    "scale_chain_hosts", "robot_cpu_pct_hosts", "start_s", "diagnoser_identify_per_s",
)  # fmt: skip
#: Subcommands that take no positional argument: their spans with options are commands too.
NO_POSITIONAL = ("bench", "campaign", "margin", "report", "ps", "down", "logs", "scenarios")


def readme_commands() -> list[str]:
    """Every command of the README and of docs/, in order, each once."""
    return list(dict.fromkeys(c for page in PAGES for c in page_commands(page.read_text())))


def page_commands(text: str) -> list[str]:
    """The commands of one page, in order."""
    found: list[str] = []
    for lang, body in re.findall(r"```(\w*)\n(.*?)```", text, re.S):
        if lang == "sh":
            lines = (re.split(r"\s#\s", line)[0].strip() for line in body.splitlines())
            found += [line for line in lines if line]
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    for span in re.findall(r"`([^`\n]+)`", prose):
        span = re.sub(r"\s*\[[^\]]*\]", "", span)  # optional parts: `fdi compare X [--fault-on R]`
        for part in (p.strip() for p in span.split(";")):
            words = part.split()
            shell = re.match(r"(make |time |CI=|pytest |\.venv/bin/)", part) is not None
            if shell or (words[:1] == ["fdi"] and len(words) > 1 and _runs_something(words)):
                found.append(part)
    return list(dict.fromkeys(found))


def _runs_something(words: list[str]) -> bool:
    """``fdi SUB`` with a positional argument, or a subcommand that needs none (``fdi sim`` alone only names one)."""
    if words[1] in NO_POSITIONAL:
        return len(words) == 2 or not words[2].startswith(("[", "<"))
    return len(words) > 2 and not words[2].startswith(("-", "[", "<"))


def kind(command: str) -> str:
    plain = command.removeprefix("time ").strip()
    if command in COVERED:
        return "covered"
    if command in MAKE:
        return "make"
    if re.match(r"(\.venv/bin/)?python (benchmarks/|-m fdi\.bench\.)", plain):
        return "benchmark"
    if (only := re.match(r"(\.venv/bin/)?fdi bench .*--only (\S+)", plain)) and set(only.group(2).split(",")) <= set(
        LONG_BENCHES
    ):
        return "benchmark"
    if re.match(r"(\.venv/bin/)?fdi ", plain):
        return "run"
    return "unknown"


def test_every_readme_command_is_classified() -> None:
    commands = readme_commands()
    assert len(commands) > 25  # the extraction still finds the README's commands
    unknown = [c for c in commands if kind(c) == "unknown"]
    assert not unknown, f"README commands no test runs: {unknown}"
    for command, test in COVERED.items():
        assert command in commands, f"{command!r} is no longer in the README: drop it from COVERED"
        path, _, function = test.split(" ")[0].partition("::")
        if path.startswith("tests/"):
            assert (ROOT / path).exists(), test
            assert not function or f"def {function}(" in (ROOT / path).read_text(), test
    makefile = (ROOT / "Makefile").read_text()
    for command, recipe in MAKE.items():
        target = command.split()[1]
        body = re.search(rf"^{target}:.*\n((?:\t.*\n)+)", makefile, re.M)
        assert body and recipe in body.group(1), f"Makefile target {target!r} does not run {recipe!r}"


def test_the_benchmarks_the_docs_name_exist_and_explain_themselves() -> None:
    from fdi.bench import BENCHES

    benches = [c for c in readme_commands() if kind(c) == "benchmark"]
    for command in (c for c in benches if " bench " in f" {c} "):
        only = re.search(r"--only (\S+)", command).group(1)  # type: ignore[union-attr]
        assert set(only.split(",")) <= set(BENCHES), command
    scripts = sorted({re.search(r"(benchmarks/\S+\.py|-m fdi\.bench\.\w+)", c).group(0)  # type: ignore[union-attr]
                      for c in benches if " bench " not in f" {c} "})  # fmt: skip
    assert "benchmarks/innovation_sums.py" in scripts and "-m fdi.bench.skeleton" in scripts
    for script in scripts:
        argv = [sys.executable, *script.split(), "--help"]
        proc = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 0 and "usage" in proc.stdout, (script, proc.stderr[-1000:])


def sandbox(tmp_path: Path) -> Path:
    """A working directory like the checkout's, with a 9 s paper scenario (fault at t = 6 s)."""
    box = tmp_path / "box"
    (box / "scenarios").mkdir(parents=True)
    for path in (ROOT / "scenarios").glob("*.toml"):
        shutil.copy(path, box / "scenarios" / path.name)
    scenario_file(box / "scenarios" / "paper.toml", {"faults[0].start": 6.0}, duration=9.0)
    return box


def runnable(command: str) -> list[str]:
    """The command as it runs here: smaller sizes, realtime runs at 4x, this interpreter's ``fdi``."""
    for pattern, small in SHRINK:
        command = re.sub(pattern, small, command)
    words = shlex.split(command.removeprefix("time ").removeprefix(".venv/bin/"))
    if words[2:3] == ["paper"]:  # the shipped scenario by name (`fdi compare paper`): the sandbox's short paper
        words[2] = "scenarios/paper.toml"
    sub = words[1]
    for option, value in SMALL_DEFAULTS.get(sub, ()):
        if option not in words:
            words += [option] if value is None else [option, value]
    return [sys.executable, "-m", "fdi.cli", *words[1:]]


@pytest.mark.multiprocess
def test_the_readme_commands_run_as_written(tmp_path: Path) -> None:
    box = sandbox(tmp_path)
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ['PATH']}", PYTHONPATH=str(ROOT))
    env |= {"ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_DOMAIN_ID": "100"}  # test_ros2.py: 10-99
    has_ros2 = importlib.util.find_spec("rclpy") is not None and importlib.util.find_spec("rosbags") is not None
    has_dask = importlib.util.find_spec("distributed") is not None
    ran: list[str] = []
    done: set[tuple[str, ...]] = set()
    try:
        for command in readme_commands():
            if kind(command) != "run":
                continue
            argv = runnable(command)
            if not has_ros2 and ({"--ros2", "--rosbag2"} & set(argv)):
                print(f"skipped: {command} (the ros2 extra is not installed)")
                continue
            if not has_dask and ({"--workers", "--scheduler"} & set(argv)):
                print(f"skipped: {command} (the cluster extra is not installed)")
                continue
            if tuple(argv) in done:  # the same command once shrunk (`--runs 400` and `--runs 1200`): run once
                ran.append(command)
                continue
            done.add(tuple(argv))
            t0 = time.monotonic()
            proc = subprocess.run(argv, cwd=box, env=env, capture_output=True, text=True, timeout=240)
            print(f"{time.monotonic() - t0:5.1f} s  {command}")
            assert proc.returncode == 0, f"{command}\n{proc.stdout[-2000:]}\n{proc.stderr[-3000:]}"
            ran.append(command)
            if command == "fdi sim scenarios/paper.toml":
                assert "result: isolated m (injected on m)" in proc.stdout
    finally:
        # Whatever failed, nothing the tour started in the background is left running.
        subprocess.run([sys.executable, "-m", "fdi.cli", "down"], cwd=box, env=env, capture_output=True, timeout=60)
    assert "fdi inject s1 --kind offset --target x --magnitude 0.3" in ran and "fdi down" in ran
    assert (box / "run.foxglove.mcap").stat().st_size > 10_000
