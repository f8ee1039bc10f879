"""Generated fleets: every topology loads as a scenario with the graph it names."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from fdi.base.fleets import TOPOLOGIES, fleet_toml
from fdi.base.loader import loads
from fdi.diagnoser.signatures import reachability

ROOT = Path(__file__).resolve().parent.parent
PAPER = tomllib.loads((ROOT / "scenarios" / "paper.toml").read_text())


@pytest.mark.parametrize("topology", TOPOLOGIES)
@pytest.mark.parametrize("n", [2, 7, 23])
def test_every_topology_loads_with_its_graph(topology: str, n: int) -> None:
    if topology == "robust" and n < 4:
        with pytest.raises(ValueError, match="at least 4 robots for a robust"):
            fleet_toml(PAPER, topology, n)
        return
    sc = loads(fleet_toml(PAPER, topology, n))
    assert sc.ids == ("m", *(f"r{i}" for i in range(1, n)))
    assert sc.name == f"{topology}{n}"
    reach = reachability(sc.adjacency)
    leaders = 3 if topology == "robust" else 1
    assert reach[0] == (1,) * 1 + (0,) * (leaders - 1) + (1,) * (n - leaders)  # the leader reaches every follower
    followers = [sum(row) for row in sc.adjacency]
    if topology == "chain":
        assert followers == [0] + [1] * (n - 1)
        assert all(reach[j] == tuple(int(i >= j) for i in range(n)) for j in range(n))  # lower triangular
    elif topology == "star":
        assert followers == [0] + [1] * (n - 1)
        assert all(reach[j] == tuple(int(i == j) for i in range(n)) for j in range(1, n))  # leaves fire alone
    elif topology == "tree":
        assert all(sc.adjacency[i][(i - 1) // 2] == 1 for i in range(1, n))
    elif topology == "robust":  # W-MSR's: three leaders, every follower hears three robots, the fleet runs W-MSR
        assert followers == [0, 0, 0] + [3] * (n - 3) and sc.consensus.rule == "wmsr" and sc.consensus.f == 1
    else:  # ring: every robot reaches every other, so no fault can be isolated from the graph alone
        assert all(r == (1,) * n for r in reach)
    # Everything but the robots and the graph is the base's.
    assert sc.te == loads((ROOT / "scenarios" / "paper.toml").read_text()).te


def test_robots_start_apart() -> None:
    sc = loads(fleet_toml(PAPER, "star", 50))
    starts = {tuple(r.initial[:2]) for r in sc.robots}
    assert len(starts) == 50


@pytest.mark.parametrize(
    ("topology", "n", "message"),
    [("mesh", 5, "topology: expected one of chain, star, tree, ring, robust, got 'mesh'"), ("ring", 1, "at least 2"),
     ("star", 0, "at least 1")],
)  # fmt: skip
def test_bad_requests_are_named(topology: str, n: int, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        fleet_toml(PAPER, topology, n)


def test_cli_writes_a_scenario_that_loads(tmp_path: Path) -> None:
    out = tmp_path / "s.toml"
    fdi = [sys.executable, "-m", "fdi.cli"]
    done = subprocess.run([*fdi, "generate", "chain", "12", "-o", str(out)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "12 robots (chain)" in done.stdout
    assert len(loads(out.read_text()).ids) == 12
    bad = subprocess.run([*fdi, "generate", "star", "5", "--from", str(tmp_path / "nope.toml")],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and "nope.toml: cannot read scenario file" in bad.stderr
