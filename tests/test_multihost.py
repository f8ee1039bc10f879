"""Fleets across machines: one fleet split over several ``fdi up``s, joined to one router.

- Checks before anything starts: unknown service names, splits that cannot work, and
  Zenoh configuration files, each refused with the option or file named (in process).
- Two ``fdi up``s on loopback (``--except s2 --listen`` and ``--only s2 --connect``), over
  TLS set up by ``--zenoh-config``, in lockstep, watched by zenoh-cli (the ``zenoh``
  command): it lists the fleet's liveliness tokens and receives the diagnosis; the split
  run is the simulator's, event for event.
- The same split on loopback with the second part's wall clock 20 ms ahead (the README's
  shift of ``time.time``): its follower waits for each input and says so in its timing.
- A split on two routers (``[deploy] routers = 2``; the second part connects to the list):
  the first router is killed mid-run, and the run completes with the same diagnosis.
- A 10-tree on two diagnoser shards split over two parts, each shard beside its robots: one
  diagnosis, the same as one diagnoser's over the recording.
- The paper fleet over three Linux network namespaces joined by two veth pairs: the
  router alone in one, ``m``, the diagnoser and the recorder in the second, ``s1`` and
  ``s2`` in the third, in secure mode with one shared ``--secrets`` folder. It needs
  ``ip netns`` (root or CAP_NET_ADMIN) and is skipped, with the reason, without it.

Readiness is what the processes say (an ``fdi up``'s "waiting ... to join" line, the
recorder's first report), never a sleep; every process started here is stopped in a
``finally`` by its process group, and every namespace deleted.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import pytest

from fdi.api import generate
from fdi.base.fault import Fault
from fdi.cli import main
from fdi.deploy.plan import UpOptions, started_here
from fdi.diagnoser import thresholds as th
from fdi.diagnoser.calibration import calibrate_scenario
from fdi.diagnoser.pipeline import diagnose
from fdi.errors import UserError
from fdi.protocol.transport import free_endpoint
from fdi.recorder.reader import read_recording

from .helpers import (
    PAPER,
    ROOT,
    assert_all_gone,
    assert_realtime_equals_the_simulator,
    kill_as_it_runs,
    offline,
    run_dirs,
    scenario_file,
    sim_summary,
)

FDI = [sys.executable, "-m", "fdi.cli"]
ZENOH_CLI = Path(sys.executable).parent / "zenoh"  # zenoh-cli's command (the test extras install it)


# ---------------------------------------------------------------------------- checks before anything starts


def up_error(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    """``fdi up PAPER ARGS`` in process: it must refuse with exit 2 before starting anything; its message."""
    assert main(["up", str(PAPER), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("fdi: error: ")
    return err.removeprefix("fdi: error: ")


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--only", "m,s9"], "--only: unknown service 's9'; the services are router, recorder, diagnoser, foxglove, "
                             "ros2, m, s1, s2"),
        (["--except", "diagnoserr"], "--except: unknown service 'diagnoserr'"),
        (["--only", "m", "--no-secure"], "needs --fleet NAME, the same on each of them"),
        (["--only", "m", "--fleet", "a/b", "--no-secure"], "--fleet: expected letters, digits"),
        (["--only", "m", "--fleet", "f"], "must share one --secrets DIR"),
        (["--except", "router", "--fleet", "f", "--no-secure"], "--except router: a fleet part without a router"),
        (["--only", "router", "--connect", "tcp/127.0.0.1:7447", "--fleet", "f", "--no-secure"],
         "--only router: with --connect"),
        (["--connect", "tcp/127.0.0.1", "--no-secure"], "--connect: expected tcp/HOST:PORT or tls/HOST:PORT"),
        (["--listen", "udp/127.0.0.1:7447"], "--listen: expected tcp/HOST:PORT"),
        (["--only", "foxglove", "--fleet", "f", "--no-secure"], "--only foxglove: the Foxglove bridge runs only with"),
        (["--secrets", "x", "--no-secure"], "--secrets: only in secure mode"),
        (["-d", "--only", "m", "--fleet", "f", "--no-secure"], "--only: not with -d yet"),
    ],
)  # fmt: skip
def test_a_split_that_cannot_work_is_refused_before_anything_starts(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, args: list[str], says: str
) -> None:
    assert says in up_error(capsys, *args, "--runs-dir", str(tmp_path))
    assert not (tmp_path / "latest").exists()


def test_a_zenoh_config_file_is_checked_by_zenoh_and_named(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    cases = {
        "unknown.json5": ("{ transport: { link: { tx: { lease: 1000 } } }, bogus: 1 }", "line 1, column "),
        "syntax.json5": ("{ mode: 'client', ", "line 1, column 19: expected identifier or string"),
        "type.json5": ('{ transport: { link: { tx: { lease: "soon" } } } }', "error parsing number"),
        "config.txt": ("{}", "Unsupported file type '.txt'"),
    }
    for name, (text, says) in cases.items():
        (tmp_path / name).write_text(text)
        err = up_error(capsys, "--no-secure", "--zenoh-config", str(tmp_path / name))
        assert err.startswith(f"{tmp_path / name}: not a Zenoh configuration: ") and says in err, err
    assert "unknown field `bogus`" in up_error(capsys, "--zenoh-config", str(tmp_path / "unknown.json5"))
    missing = tmp_path / "missing.json5"
    assert up_error(capsys, "--zenoh-config", str(missing)).startswith(f"{missing}: not a Zenoh configuration: No such")


def test_fdi_writes_its_settings_over_a_zenoh_config_and_keeps_the_rest(tmp_path: Path) -> None:
    from fdi.protocol.transport import client_config, router_config

    base = tmp_path / "z.json5"
    base.write_text('{ mode: "peer", metadata: { name: "host-a" }, transport: { link: { tx: { lease: 3000 } } } }')
    conf = client_config("tcp/10.0.0.1:7447", "m", "pw", base=base)
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.0.0.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "m"
    assert json.loads(conf.get_json("metadata")) == {"name": "host-a"}
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 3000
    router = router_config("tcp/0.0.0.0:7447", base=base)
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(router.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(router.get_json("transport/link/tx/lease")) == 3000


def test_which_services_a_part_starts(paper: Any) -> None:
    def here(**kw: Any) -> set[str]:
        return set(started_here(paper, UpOptions(PAPER, secure=False, fleet="f", **kw)))

    assert here() == {"router", "recorder", "diagnoser", "m", "s1", "s2"}
    # The router runs wherever --connect is not given; the bridge only with --foxglove.
    assert here(only=("m", "diagnoser", "recorder")) == {"router", "m", "diagnoser", "recorder"}
    assert here(only=("s1", "s2"), connect="tcp/h:1") == {"s1", "s2"}
    assert here(only=("router",)) == {"router"}
    assert here(except_=("s2", "foxglove"), foxglove=8765) == {"router", "recorder", "diagnoser", "m", "s1"}
    assert "foxglove" in here(only=("foxglove", "m"), foxglove=8765)
    # A whole fleet on a router it joins needs no --fleet; in secure mode it needs the router's --secrets.
    assert started_here(paper, UpOptions(PAPER, secure=False, connect="tcp/h:1")) == {
        "recorder", "diagnoser", "m", "s1", "s2",
    }  # fmt: skip
    with pytest.raises(UserError, match="--secrets"):
        started_here(paper, UpOptions(PAPER, connect="tcp/h:1"))
    with pytest.raises(UserError, match="nothing left to start"):
        here(only=(), connect="tcp/h:1")


def test_which_routers_a_part_starts_where(paper: Any) -> None:
    two = replace(paper, deploy=replace(paper.deploy, routers=2))

    def here(**kw: Any) -> set[str]:
        return set(started_here(two, UpOptions(PAPER, secure=False, fleet="f", **kw)))

    both = "tcp/10.0.0.1:7447,tcp/10.0.0.2:7448"
    assert {"router", "router-2"} <= here()  # on loopback, both here
    assert {"router", "router-2"} <= here(only=("m", "diagnoser", "recorder"), listen="tcp/0.0.0.0:1,tcp/0.0.0.0:2")
    # One router per host: each part starts the one it names, and every part lists both, in order.
    assert here(only=("router", "m", "diagnoser", "recorder"), listen=both) == {"router", "m", "diagnoser", "recorder"}
    assert here(only=("router-2", "s1", "s2"), listen=both) == {"router-2", "s1", "s2"}
    with pytest.raises(UserError, match=r"--listen: \[deploy\] routers = 2 listen on two endpoints.*got 1"):
        here(only=("router-2", "s1", "s2"), listen="tcp/10.0.0.2:7448")
    with pytest.raises(UserError, match="got 0"):
        here(only=("router-2", "s1", "s2"))
    with pytest.raises(UserError, match=r"tcp/0\.0\.0\.0:7447 is router.s, which another host runs: give its address"):
        here(only=("router-2", "s1", "s2"), listen="tcp/0.0.0.0:7447,tcp/0.0.0.0:7448")
    with pytest.raises(UserError, match="--listen: 2 endpoints for 1 router"):
        started_here(paper, UpOptions(PAPER, secure=False, listen=both))


# ---------------------------------------------------------------------------- processes


@dataclass
class Proc:
    """A started command in its own process group; its stderr lines are collected as they come."""

    name: str
    popen: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def _read(self) -> None:
        assert self.popen.stderr is not None
        for line in self.popen.stderr:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()

    def wait_line(self, text: str, timeout: float) -> str:
        """The first stderr line that holds ``text`` (waits for it; fails if the process ends first)."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                found = next((line for line in self.lines if text in line), None)
                if found is not None:
                    return found
                assert self.popen.poll() is None, f"{self.name} exited {self.popen.poll()}:\n" + self.tail()
                left = deadline - time.monotonic()
                assert left > 0, f"{self.name}: no line with {text!r} in {timeout:g} s:\n" + self.tail()
                self.cond.wait(min(left, 0.5))

    def finish(self, timeout: float) -> tuple[int, str]:
        """Wait for the exit; its code and stdout (one summary: it fits in the pipe meanwhile)."""
        code = self.popen.wait(timeout)
        assert self.popen.stdout is not None
        return code, self.popen.stdout.read()

    def tail(self) -> str:
        return "\n".join(self.lines[-30:])


@contextlib.contextmanager
def processes() -> Iterator[list[Proc]]:
    """Start commands with ``start(name, argv)``; each is stopped afterwards, whatever happened.

    SIGINT to its group first (an ``fdi up`` then stops its services in order), SIGKILL
    after 30 s.
    """
    started: list[Proc] = []
    try:
        yield started
    finally:
        for p in started:
            with contextlib.suppress(ProcessLookupError):
                if p.popen.poll() is None:
                    os.killpg(p.popen.pid, signal.SIGINT)
        for p in started:
            try:
                p.popen.wait(30)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.popen.pid, signal.SIGKILL)
                p.popen.wait(5)


def start(started: list[Proc], name: str, argv: list[str], env: dict[str, str] | None = None) -> Proc:
    popen = subprocess.Popen(
        argv, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True, env=env,
    )  # fmt: skip
    proc = Proc(name, popen)
    started.append(proc)
    threading.Thread(target=proc._read, daemon=True).start()
    return proc


def summary_of(proc: Proc, timeout: float) -> dict[str, Any]:
    code, out = proc.finish(timeout)
    assert code == 0, f"{proc.name} exited {code}:\n{proc.tail()}"
    data: dict[str, Any] = json.loads(out)
    return data


# ---------------------------------------------------------------------------- loopback, TLS, zenoh-cli


def make_certificates(folder: Path, *ips: str) -> None:
    """A test CA and a router certificate for ``ips`` it signed (openssl)."""

    def openssl(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=30)

    openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=fdi test CA",
            "-keyout", "ca.key", "-out", "ca.pem")  # fmt: skip
    openssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=fdi router", "-keyout", "router.key",
            "-out", "router.csr")  # fmt: skip
    (folder / "san.cnf").write_text("subjectAltName=" + ",".join(f"IP:{ip}" for ip in ips) + "\n")
    openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-days", "1", "-extfile", "san.cnf", "-out", "router.pem")  # fmt: skip


def tls_config(folder: Path) -> Path:
    """One Zenoh config for every process: the router's certificate and key, and the CA the clients trust."""
    conf = folder / "tls.json5"
    conf.write_text(
        "{ transport: { link: { tls: {\n"
        f'  root_ca_certificate: "{folder / "ca.pem"}",\n'
        f'  listen_certificate: "{folder / "router.pem"}",\n'
        f'  listen_private_key: "{folder / "router.key"}",\n'
        "} } } }\n"
    )
    return conf


def zenoh_cli(endpoint: str, config: Path, *args: str) -> list[str]:
    """zenoh-cli as a client of ``endpoint`` only (no scouting), with the run's Zenoh config."""
    return [str(ZENOH_CLI), "--config", str(config), "--mode", "client", "--connect", endpoint,
            "--cfg", "scouting/multicast/enabled:false", *args]  # fmt: skip


@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_two_fdi_ups_on_loopback_over_tls_seen_by_zenoh_cli(
    tmp_path: Path, paper: Any, paper_thresholds: Any, paper_thresholds_file: Path
) -> None:
    if not ZENOH_CLI.exists():
        pytest.skip(f"zenoh-cli is not installed ({ZENOH_CLI}): pip install -e '.[test]'")
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: it makes the test's TLS certificates")
    from fdi.protocol.codec import decode
    from fdi.protocol.messages import Event
    from fdi.protocol.transport import endpoint_address, free_endpoint

    make_certificates(tmp_path, "127.0.0.1")
    config = tls_config(tmp_path)
    endpoint = f"tls/127.0.0.1:{endpoint_address(free_endpoint())[1]}"
    fleet = f"loop-{os.getpid()}"
    common = [*FDI, "up", str(PAPER), "--clock", "lockstep", "--no-secure", "--json", "--no-plots", "--fleet", fleet,
              "--zenoh-config", str(config)]  # fmt: skip
    with processes() as started:
        part_a = ["--except", "s2", "--listen", endpoint, "--thresholds", str(paper_thresholds_file)]
        a = start(started, "a", [*common, *part_a, "--runs-dir", str(tmp_path / "a")])
        a.wait_line("waiting up to", 60)  # everything of A is up, and it waits for s2
        tokens = subprocess.run(
            zenoh_cli(endpoint, config, "liveliness", "get", "-k", f"fdi/{fleet}/alive/*", "-t", "5"),
            capture_output=True, text=True, timeout=30, check=True,
        ).stdout  # fmt: skip
        alive = {json.loads(line)["key"].rsplit("/", 1)[-1] for line in tokens.splitlines()}
        assert alive == {"router", "recorder", "diagnoser", "m", "s1"}, tokens
        watch = start(started, "zenoh-cli", zenoh_cli(endpoint, config, "subscribe", "--line", "{key} {value}",
                                                      "-k", f"fdi/{fleet}/report/recorder",
                                                      "-k", f"fdi/{fleet}/diagnosis"))  # fmt: skip
        assert watch.popen.stdout is not None
        first = watch.popen.stdout.readline()  # the recorder reports every 0.5 s: zenoh-cli is subscribed
        assert first.startswith(f"fdi/{fleet}/report/recorder "), first
        b = start(started, "b", [*common, "--only", "s2", "--connect", endpoint, "--runs-dir", str(tmp_path / "b")])
        out_b, out_a = summary_of(b, 120), summary_of(a, 60)
        events = []
        while not any(e.kind == "isolated" for e in events):
            line = watch.popen.stdout.readline()
            assert line, f"zenoh-cli ended: {watch.tail()}"
            key, _, value = line.strip().partition(" ")
            if key.endswith("/diagnosis"):
                events.append(decode(base64.b64decode(value)).msg)
    assert all(isinstance(e, Event) for e in events)
    assert (events[-1].kind, events[-1].robot) == ("isolated", "m")
    # Split over two fdi up's and TLS, lockstep is still the simulator, event for event.
    expected = sim_summary((paper, paper_thresholds, paper.seed))
    assert offline(out_a["events"]) == expected["events"] and out_a["isolated"] == ["m"]
    assert offline(out_b["events"]) == expected["events"] and out_a["complete"] and out_b["complete"]
    assert set(out_a["services"]) == {"router", "recorder", "diagnoser", "m", "s1"} and set(out_b["services"]) == {"s2"}
    assert out_a["latency_ms"]["s1->s2"]["received"] >= 2999  # s1 (A) -> s2 (B), across the two parts
    for part in ("a", "b"):
        (run_dir,) = run_dirs(tmp_path / part)
        assert_all_gone(run_dir)
        assert json.loads((run_dir / "state.json").read_text())["fleet"] == fleet


#: The README's clock shift (Fleets across machines): every process of a part whose PYTHONPATH holds it reads
#: its wall clock FDI_CLOCK_OFFSET seconds ahead, as on a host whose clock is off by that much.
SKEW = 'import os, time\n_t = time.time\ntime.time = lambda: _t() + float(os.environ["FDI_CLOCK_OFFSET"])\n'


@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_followers_on_a_host_whose_clock_is_ahead_wait_and_say_so(tmp_path: Path, paper_thresholds_file: Path) -> None:
    from fdi.protocol.transport import endpoint_address, free_endpoint

    site = tmp_path / "skew"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SKEW)
    endpoint = f"tcp/127.0.0.1:{endpoint_address(free_endpoint())[1]}"
    common = [*FDI, "up", str(PAPER), "--speed", "3", "--no-secure", "--json", "--no-plots", "--fleet",
              f"skew-{os.getpid()}"]  # fmt: skip
    part_a = ["--except", "s1,s2", "--listen", endpoint, "--thresholds", str(paper_thresholds_file)]
    ahead = dict(os.environ, PYTHONPATH=str(site), FDI_CLOCK_OFFSET="0.02")  # 20 ms: 6 tick periods at speed 3
    with processes() as started:
        a = start(started, "a", [*common, *part_a, "--runs-dir", str(tmp_path / "a")])
        a.wait_line("waiting up to", 60)
        b = start(started, "b", [*common, "--only", "s1,s2", "--connect", endpoint, "--runs-dir", str(tmp_path / "b")],
                  env=ahead)  # fmt: skip
        out_b, out = summary_of(b, 120), summary_of(a, 60)
    (run_a,) = run_dirs(tmp_path / "a")
    # s1 waits for each of m's poses: fresh inputs, so still the simulator, but its ticks start late.
    assert_realtime_equals_the_simulator(out, run_a, paper_thresholds_file)
    assert out["isolated"] == ["m"] == out_b["isolated"] and out["false_alarms"] == []
    s1 = out["timing"]["s1"]
    assert s1["late_ticks"] > 0.9 * s1["ticks"] and s1["lag_ms_p50"] > 8, s1
    assert s1["stale_ticks"] < 0.01 * s1["ticks"], s1  # none, unless the machine itself stalled past the input wait
    # The edges between the "hosts" carry the offset: + 20 ms one way, - 20 ms the other.
    latency = out["latency_ms"]
    assert 20 < latency["m->s1"]["transport_p50_ms"] < 30 and latency["s1->diagnoser"]["transport_p50_ms"] < -15
    print(f"\nclock 20 ms ahead: s1 {s1['late_ticks']} late ticks of {s1['ticks']}, lag p50 {s1['lag_ms_p50']} ms")


def assert_outlived_the_first_router(out: dict[str, Any], out_b: dict[str, Any]) -> None:
    """Part a's summary (``out``) and part b's of a paper run whose first router was killed mid-run."""
    assert out["complete"], out.get("incomplete_reason")
    assert out["isolated"] == ["m"] == out_b["isolated"] and out["false_alarms"] == []
    assert [f["service"] for f in out["failovers"]] == ["router"]
    assert all(out["diagnoser_received"][r] > 1900 for r in ("m", "s1", "s2")), out["diagnoser_received"]


@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_a_split_fleet_on_two_routers_outlives_the_first(tmp_path: Path, paper_thresholds_file: Path) -> None:
    # The part with the routers starts both; the other joins with --connect listing both, and its robots are
    # clients of the first until it is killed mid-run.
    scenario = scenario_file(tmp_path / "two.toml", {"deploy.routers": 2}, duration=20.0)
    common = [*FDI, "up", str(scenario), "--speed", "3", "--no-secure", "--json", "--no-plots", "--fleet",
              f"two-{os.getpid()}"]  # fmt: skip
    with processes() as started:
        a = start(started, "a", [*common, "--except", "s1,s2", "--thresholds", str(paper_thresholds_file),
                                 "--runs-dir", str(tmp_path / "a")])  # fmt: skip
        a.wait_line("waiting up to", 60)
        (run_a,) = run_dirs(tmp_path / "a")
        routers = json.loads((run_a / "state.json").read_text())["router"]
        assert len(routers.split(",")) == 2, routers
        b = start(started, "b", [*common, "--only", "s1,s2", "--connect", routers, "--runs-dir", str(tmp_path / "b")])
        kill_as_it_runs(run_a, "m", [(8.0, "router")])
        out_b, out = summary_of(b, 120), summary_of(a, 60)
    assert_outlived_the_first_router(out, out_b)


@pytest.mark.multiprocess
def test_two_parts_with_a_router_each_outlive_either_host_s_router(tmp_path: Path, paper_thresholds_file: Path) -> None:
    # Part a runs router, m, the diagnoser and the recorder; part b runs router-2, s1 and s2, as two hosts
    # would (on two loopback ports here). a's router is killed mid-run: a's clients move to b's router-2.
    scenario = scenario_file(tmp_path / "two.toml", {"deploy.routers": 2}, duration=20.0)
    listen = f"{free_endpoint()},{free_endpoint()}"
    common = [*FDI, "up", str(scenario), "--speed", "3", "--json", "--no-plots", "--fleet", f"hosts-{os.getpid()}",
              "--listen", listen, "--secrets", str(tmp_path / "secrets")]  # fmt: skip
    with processes() as started:
        a = start(started, "a", [*common, "--only", "router,m,diagnoser,recorder", "--thresholds",
                                 str(paper_thresholds_file), "--runs-dir", str(tmp_path / "a")])  # fmt: skip
        a.wait_line("waiting up to", 60)
        b = start(started, "b", [*common, "--only", "router-2,s1,s2", "--runs-dir", str(tmp_path / "b")])
        (run_a,) = run_dirs(tmp_path / "a")
        kill_as_it_runs(run_a, "m", [(8.0, "router")])
        out, out_b = summary_of(a, 120), summary_of(b, 60)
    assert_outlived_the_first_router(out, out_b)
    for part, names in (("a", {"router", "m", "diagnoser", "recorder"}), ("b", {"router-2", "s1", "s2"})):
        (run_dir,) = run_dirs(tmp_path / part)
        assert_all_gone(run_dir)
        state = json.loads((run_dir / "state.json").read_text())
        assert state["router"] == listen and {s["name"] for s in state["services"]} == names


@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_a_sharded_fleet_split_over_two_parts_each_with_its_own_shard(tmp_path: Path) -> None:
    # A 10-tree on two diagnoser shards, each beside its robots in a part of its own, as two machines would run
    # it (secure, one --secrets folder, lockstep): m's fault reaches the second shard over the cut m -> r2, and
    # r4's is below the cut r1 -> r4. Both parts end with one diagnosis, the same as one diagnoser's.
    _, sc = generate("tree", 10)
    sc = replace(sc, faults=(Fault("m", "offset", "x", 0.5, 6.0), Fault("r4", "offset", "y", 0.5, 9.0)),
                 duration=12.0)  # fmt: skip
    first, second = sc.with_diagnoser_shards(2).shards()
    assert "m" in first and {"r2", "r4"} <= set(second)
    path, thresholds = tmp_path / "tree10.toml", tmp_path / "tree10.thresholds.json"
    path.write_text(sc.to_toml())
    calibrate_scenario(sc).save(thresholds)
    endpoint = free_endpoint()
    common = [*FDI, "up", str(path), "--clock", "lockstep", "--diagnoser-shards", "2", "--json", "--no-plots",
              "--fleet", f"shards-{os.getpid()}", "--thresholds", str(thresholds), "--secrets",
              str(tmp_path / "secrets")]  # fmt: skip
    with processes() as started:
        a = start(started, "a", [*common, "--only", ",".join(("router", "diagnoser", "recorder", *first)),
                                 "--listen", endpoint, "--runs-dir", str(tmp_path / "a")])  # fmt: skip
        a.wait_line("waiting up to", 60)
        b = start(started, "b", [*common, "--only", ",".join(("diagnoser-s2", *second)), "--connect", endpoint,
                                 "--runs-dir", str(tmp_path / "b")])  # fmt: skip
        out, out_b = summary_of(a, 120), summary_of(b, 60)
    assert out["complete"] and out["isolated"] == ["m", "r4"], out["events"]
    assert offline(out_b["events"]) == offline(out["events"])
    (run_a,) = run_dirs(tmp_path / "a")
    rec = read_recording(run_a / "recording.mcap")
    _, one = diagnose(rec.scenario, rec.trace.residuals_in_order(), th.load(thresholds))
    assert offline(out["events"]) == one["events"]
    assert [e["robot"] for e in out["shards"]["diagnoser-s2"]["explained"]] == ["m"], out["shards"]
    assert sum(out["diagnoser_received"].values()) == 10 * sc.steps  # every residual, each judged by one shard
    (run_b,) = run_dirs(tmp_path / "b")
    assert "rejected payload" not in (run_b / "logs" / "diagnoser-s2.log").read_text()


# ---------------------------------------------------------------------------- network namespaces


def ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@dataclass(frozen=True)
class Hosts:
    """Three namespaces: ``router`` joined to ``a`` and to ``b`` by one veth pair each (a and b never meet)."""

    router: str
    a: str
    b: str
    #: The router's address on each link, as ``a`` and ``b`` reach it.
    router_from_a: str = "10.203.1.1"
    router_from_b: str = "10.203.2.1"


def ip_exec(ns: str) -> list[str]:
    """The prefix that runs a command in namespace ``ns``."""
    return ["ip", "netns", "exec", ns]


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    """Build the namespaces and links; delete them afterwards, even on failure (or skip, saying why)."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): the network namespaces cannot be built")
    tag = str(os.getpid() % 100_000)
    h = Hosts(f"fdi-{tag}-r", f"fdi-{tag}-a", f"fdi-{tag}-b")
    made: list[str] = []
    try:
        for ns in (h.router, h.a, h.b):
            done = ip("netns", "add", ns)
            if done.returncode != 0:
                pytest.skip(f"ip netns add: {done.stderr.strip()} (needs root or CAP_NET_ADMIN)")
            made.append(ns)
            assert ip("-n", ns, "link", "set", "lo", "up").returncode == 0
        for side, ns, net in (("a", h.a, "1"), ("b", h.b, "2")):
            near, far = f"fr{tag}{side}", f"fh{tag}{side}"  # the router's end, the host's end (15 chars at most)
            steps = [
                ("link", "add", near, "netns", h.router, "type", "veth", "peer", "name", far, "netns", ns),
                ("-n", h.router, "addr", "add", f"10.203.{net}.1/24", "dev", near),
                ("-n", ns, "addr", "add", f"10.203.{net}.2/24", "dev", far),
                ("-n", h.router, "link", "set", near, "up"),
                ("-n", ns, "link", "set", far, "up"),
            ]
            for step in steps:
                done = ip(*step)
                assert done.returncode == 0, f"ip {' '.join(step)}: {done.stderr}"
        yield h
    finally:
        for ns in made:  # its veth ends go with it
            ip("netns", "del", ns)


@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_the_paper_fleet_split_over_three_network_namespaces(
    hosts: Hosts, tmp_path: Path, paper_thresholds_file: Path
) -> None:
    secrets = tmp_path / "secrets"  # one folder every part reads: the same passwords on every "host"
    common = [*FDI, "up", str(PAPER), "--speed", "3", "--json", "--no-plots", "--fleet", "paper-netns",
              "--secrets", str(secrets)]  # fmt: skip
    began = time.monotonic()
    with processes() as started:
        parts = {
            "r": ["--only", "router", "--listen", "tcp/0.0.0.0:7447"],
            "a": ["--only", "m,diagnoser,recorder", "--connect", f"tcp/{hosts.router_from_a}:7447",
                  "--thresholds", str(paper_thresholds_file)],
            "b": ["--only", "s1,s2", "--connect", f"tcp/{hosts.router_from_b}:7447"],
        }  # fmt: skip
        cmd = {k: [*ip_exec(ns), *common, *parts[k], "--runs-dir", str(tmp_path / k)]
               for k, ns in (("r", hosts.router), ("a", hosts.a), ("b", hosts.b))}  # fmt: skip
        router = start(started, "router", cmd["r"])
        router.wait_line("waiting up to", 60)  # the router listens, and the secrets are made
        a, b = start(started, "a", cmd["a"]), start(started, "b", cmd["b"])
        out_a = summary_of(a, 120)
        out_b, out_r = summary_of(b, 60), summary_of(router, 60)
    wall = time.monotonic() - began
    lat = {edge: out_a["latency_ms"][edge]["transport_p50_ms"] for edge in ("m->s1", "s1->s2", "s2->diagnoser")}
    print(f"\nthree namespaces, paper at speed 3: {wall:.1f} s from the router's start to the last exit; "
          f"transport p50 {lat} ms")  # fmt: skip
    (run_a,) = run_dirs(tmp_path / "a")
    # Diagnosed as on one host: m isolated, no false alarm, and bitwise the simulator while no input was stale
    # (all the run but for a stall of the machine longer than the input wait).
    assert out_a["isolated"] == ["m"] and out_a["false_alarms"] == [] and out_a["complete"]
    assert_realtime_equals_the_simulator(out_a, run_a, paper_thresholds_file)
    # m (namespace a) -> s1 (namespace b) went through the router's namespace, every message of it.
    assert out_a["latency_ms"]["m->s1"]["received"] >= 2999  # its last pose may come after s1 ended
    # Every part ends with the diagnoser's summary, and each started, watched and stopped only its own.
    for out, names in ((out_a, {"m", "diagnoser", "recorder"}), (out_b, {"s1", "s2"}), (out_r, {"router"})):
        assert out["isolated"] == ["m"] and set(out["services"]) == names
        assert all(s["exit_code"] == 0 for s in out["services"].values()), out["services"]
    for part, router_at in (("a", hosts.router_from_a), ("b", hosts.router_from_b), ("r", "127.0.0.1")):
        (run_dir,) = run_dirs(tmp_path / part)
        assert_all_gone(run_dir)
        state = json.loads((run_dir / "state.json").read_text())
        assert state["router"] == f"tcp/{router_at}:7447" and state["secure"]
        assert (run_dir / "secrets").resolve() == secrets.resolve()
    assert wall < 60


def test_a_background_supervisor_is_passed_the_zenoh_config_and_the_bridge(tmp_path: Path) -> None:
    config = tmp_path / "z.json5"
    run_dir = tmp_path / "run"
    args = UpOptions(PAPER, foxglove=8765, zenoh_config=config).background_args(run_dir)
    assert args[-4:] == ["--foxglove", "8765", "--zenoh-config", str(config.resolve())]
    plain = UpOptions(PAPER, plots=False, secure=False, speed=2.0).background_args(run_dir)
    assert plain == ["up", str(PAPER.resolve()), "--clock", "realtime", "--speed", "2", "--run-dir", str(run_dir),
                     "--runs-dir", "runs", "--no-plots", "--no-secure"]  # fmt: skip
    relative = UpOptions(PAPER, zenoh_config=Path("z.json5")).background_args(run_dir)
    assert relative[-2:] == ["--zenoh-config", str(Path.cwd() / "z.json5")]  # the child may start elsewhere
