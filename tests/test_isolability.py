"""``fdi isolability``: the single faults a graph cannot tell apart, the fewest edges to drop, and a campaign
that shows the advice holds."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest

from fdi.base.fleets import fleet_toml
from fdi.base.graph import dense
from fdi.base.loader import load, loads
from fdi.diagnoser.isolability import _acyclic, analyse, edges_of, fewest_removals, patterns, without_edges

from .helpers import PAPER, fdi

RING = ("m", "r1", "r2", "r3", "r4")


def _ring(n: int) -> tuple[tuple[int, ...], ...]:
    """The adjacency matrix of ``fdi generate ring n``."""
    return dense(loads(fleet_toml(load("paper").as_dict(), "ring", n)).inputs)


def test_a_ring_s_actuator_faults_share_one_pattern_and_dropping_the_edge_into_the_leader_fixes_it() -> None:
    a = analyse(RING, _ring(5), "sensed")
    assert a.indistinct == (tuple(f"actuator {r}" for r in RING),)
    assert a.remove == ((4, 0),) and a.fewest
    assert a.edge_name(a.remove[0]) == "r4->m"
    fixed = analyse(RING, without_edges(_ring(5), a.remove), "sensed")
    assert fixed.isolable and fixed.remove == ()
    # Every sensor fault and every link fault has a pattern of its own, in the ring already.
    assert len(a.faults) == 5 * 2 + 5 and sum(f.startswith("link ") for f in a.faults) == 5


def test_patterns_follow_the_coupling_a_sensor_fault_stays_local_when_followers_use_its_estimate() -> None:
    chain = [[0, 0, 0], [1, 0, 0], [0, 1, 0]]
    sensed = patterns(("m", "s1", "s2"), chain, "sensed")
    communicated = patterns(("m", "s1", "s2"), chain, "communicated")
    assert sensed["sensor m"] == {"ref m", "ref s1", "ref s2", "innov m"}
    assert communicated["sensor m"] == {"ref m", "innov m"}
    assert sensed["actuator s1"] == communicated["actuator s1"] == {"ref s1", "ref s2"}
    assert sensed["link s1->s2"] == {"link s1->s2"}
    assert analyse(("m", "s1", "s2"), chain, "communicated").isolable


def test_two_separate_cycles_need_two_edges_and_the_search_proves_none_fewer_does() -> None:
    # m <-> r1 and r2 -> r3 -> r4 -> r2, with r1 -> r2 joining them: two cycles, so two edges at least.
    a = [[0] * 5 for _ in range(5)]
    for src, dst in ((0, 1), (1, 0), (1, 2), (2, 3), (3, 4), (4, 2)):
        a[dst][src] = 1
    remove, fewest = fewest_removals(a)
    assert fewest and len(remove) == 2
    assert remove[0] == (1, 0)  # the edge into the leader comes first
    assert _acyclic(5, [e for e in edges_of(a) if e not in remove])
    groups = analyse(RING, a, "sensed").indistinct
    assert set(groups) == {("actuator m", "actuator r1"), ("actuator r2", "actuator r3", "actuator r4")}


def test_beyond_the_exact_search_the_depth_first_fallback_still_leaves_no_cycle() -> None:
    rng = random.Random(7)
    n = 12
    a = [[1 if i != j and rng.random() < 0.3 else 0 for j in range(n)] for i in range(n)]
    remove, fewest = fewest_removals(a)
    assert not fewest and remove
    assert _acyclic(n, [e for e in edges_of(a) if e not in set(remove)])
    ids = tuple(f"r{i}" for i in range(n))
    assert analyse(ids, without_edges(a, remove), "sensed").isolable


def test_the_written_scenario_drops_the_edge_and_its_link_table_and_loads(tmp_path: Path) -> None:
    base = load(PAPER).as_dict()
    text = fleet_toml(base, "ring", 5)
    ring = tmp_path / "ring5.toml"
    ring.write_text(text + '\n[[links]]\nfrom = "r4"\nto = "m"\ndelay = 0.05\n'
                    '\n[[links]]\nfrom = "m"\nto = "r1"\ndelay = 0.05\n')  # fmt: skip
    printed = fdi("isolability", str(ring), "-o", str(tmp_path / "fixed.toml")).stdout
    assert "same pattern: actuator m, actuator r1, actuator r2, actuator r3, actuator r4" in printed
    assert "remove 1 edge(s), the fewest: r4->m" in printed and "m has no leader and tracks the path" in printed
    fixed = load(tmp_path / "fixed.toml")
    assert fixed.adjacency[0] == (0, 0, 0, 0, 0) and sum(map(sum, fixed.adjacency)) == 4
    assert [(s.src, s.dst) for s in fixed.links] == [("m", "r1")]
    again = json.loads(fdi("isolability", str(tmp_path / "fixed.toml"), "--json").stdout)
    assert again["isolable"] and again["indistinct"] == [] and again["remove_edges"] == []
    assert fdi("isolability", "nowhere.toml", check=False).returncode != 0


@pytest.mark.slow
def test_the_campaign_of_the_advised_scenario_is_diagonal_where_the_ring_s_was_not(tmp_path: Path) -> None:
    """A 5-ring, communicated coupling, an actuator loss on every robot: the ring's confusion is off the
    diagonal (it does not track the path, and its robots reach each other), the advised scenario's is not."""
    ring = tmp_path / "ring5.toml"
    ring.write_text(fleet_toml(load(PAPER).as_dict(), "ring", 5))
    fdi("isolability", str(ring), "-o", str(tmp_path / "fixed.toml"))
    confusion = {}
    for name in ("ring5", "fixed"):
        base = str(tmp_path / f"{name}.toml")
        out = fdi("campaign", "--base", base, "--topologies", "own", "--couplings", "communicated",
                  "--kinds", "actuator_loss", "--seeds", "1", "-o", str(tmp_path / name), "--json")  # fmt: skip
        (case,) = json.loads(out.stdout)["cases"]
        assert case["topology"] == "own" and case["robots"] == list(RING)
        confusion[name] = case["confusion"]
    columns = [*RING, "ambiguous", "none"]
    assert confusion["fixed"] == {r: {c: int(c == r) for c in columns} for r in RING}
    assert sum(confusion["ring5"][r][r] for r in RING) < len(RING)
    assert loads(Path(tmp_path / "fixed.toml").read_text()).name == "ring5-isolable"
