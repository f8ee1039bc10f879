"""W-MSR resilient consensus (``[graph] consensus = "wmsr"``, ``fdi generate robust N``) beside fdi's recovery.

The kernel drops the odd ones out and keeps the rest; a faulty leader's value never steers a follower of a
robust graph; the scalar core, the batch and a robot host step it alike; a graph W-MSR cannot run on is refused by name.
"""

from __future__ import annotations

import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fdi.agents.batch import Batch
from fdi.agents.consensus import wmsr
from fdi.agents.sim import simulate
from fdi.base.fleets import fleet_toml
from fdi.base.graph import Consensus
from fdi.base.loader import loads
from fdi.base.scenario import Scenario
from fdi.errors import ScenarioError, UserError
from fdi.experiments.containment import containment, distances
from fdi.protocol.messages import Command

ROOT = Path(__file__).resolve().parent.parent
PAPER = tomllib.loads((ROOT / "scenarios" / "paper.toml").read_text())


def robust(n: int = 6) -> Scenario:
    return loads(fleet_toml(PAPER, "robust", n))


def test_the_kernel_drops_up_to_f_values_each_side_of_its_own_and_averages_the_rest() -> None:
    own = np.array([0.0, 0.0])
    values = np.array([[1.0, -1.0], [0.1, 0.2], [-0.1, 9.0]])  # coordinate 0: one above far; 1: one far above
    np.testing.assert_allclose(wmsr(values, own, 1), [0.1, 0.2])  # the largest above and smallest below dropped
    # Own above all of coordinate 0: only its smallest goes; in 1 the 9 is above own, so one goes each side.
    np.testing.assert_allclose(wmsr(values, np.array([5.0, 5.0]), 1), [0.55, 0.2])
    heard = np.array([[0.3, np.nan], [np.nan, np.nan], [0.5, np.nan]])  # one not heard in 0, nobody in 1
    np.testing.assert_allclose(wmsr(heard, np.array([0.4, 7.0]), 1), [0.4, 7.0])  # nothing left: its own
    runs = np.stack([values, values + 1.0])  # (runs, M, C): every run at once
    np.testing.assert_allclose(wmsr(runs, np.stack([own, own + 1.0]), 1), [[0.1, 0.2], [1.1, 1.2]])


def test_a_faulty_leader_never_steers_the_followers_of_a_robust_graph() -> None:
    sc = robust()  # m, r1 and r2 lead; r3, r4, r5 each hear the three robots before them
    assert sc.consensus == Consensus("wmsr", 1) and sc.faults[0].robot == "m"
    t, under_wmsr = distances(sc, simulate(sc))
    t, under_mean = distances(sc, simulate(replace(sc, consensus=Consensus())))
    late = t >= 22.0
    assert under_wmsr[late, 3:].max() < 0.1 < 0.15 < under_mean[late, 3].max()  # r3: m's third, or not at all
    assert under_wmsr[late, 0].max() > 0.4  # W-MSR names nothing and fixes nothing: m stays off


def test_the_batch_steps_wmsr_as_the_scalar_core_does() -> None:
    sc = robust(5).with_faults_on("r1")
    batch = Batch(sc, [1, 4], trajectories=True)
    for _ in range(sc.steps):
        batch.step()
    assert batch.trajectories is not None
    traj = np.stack(batch.trajectories)
    for i, seed in enumerate((1, 4)):
        trace = simulate(sc.with_seed(seed))
        for j, r in enumerate(sc.ids):
            assert np.abs(trace.robots[r].x() - traj[:, i, j]).max() < 1e-9, (seed, r)


def test_a_host_steps_wmsr_as_the_scalar_core_does() -> None:
    # r1's fault, relative sensing noise, and r4 routed to r2 alone at 20 s (a host re-wires its W-MSR inputs).
    sc = robust(5).with_faults_on("r1").replace({"noise.relative": 0.01, "recovery.enabled": True})
    route = Command("r4", "route", {"inputs": ["r2"]})

    def script(k: int, _: object) -> list[Command]:
        return [route] if k == 2000 else []

    scalar = simulate(sc, on_step=script)
    for per_host in (2, len(sc.ids)):
        hosted = simulate(sc, on_step=script, robots_per_host=per_host)
        for r in sc.ids:
            for get in ("x", "x_hat"):
                a, b = getattr(hosted.robots[r], get)(), getattr(scalar.robots[r], get)()
                assert np.abs(a - b).max() < 1e-9, (per_host, r, get)
    unrouted = simulate(sc).robots["r4"].x()
    assert np.abs(scalar.robots["r4"].x()[2001:] - unrouted[2001:]).max() > 1e-3  # the route acted


def test_a_graph_wmsr_cannot_run_on_is_refused_by_name() -> None:
    chain = dict(PAPER) | {"graph": PAPER["graph"] | {"consensus": "wmsr", "f": 1}}
    with pytest.raises(ScenarioError, match=r"graph.consensus: expected a graph where every follower receives from 3"
                       r" robots at least for wmsr with f = 1 \(s1 receives from 1"):  # fmt: skip
        loads(tomllib_dumps(chain))
    with pytest.raises(ScenarioError, match=r"graph.consensus: expected one of 'mean', 'wmsr', got 'median'"):
        loads(tomllib_dumps(dict(PAPER) | {"graph": PAPER["graph"] | {"consensus": "median"}}))
    with pytest.raises(UserError, match="--wmsr: W-MSR with f = 1 needs every follower to receive from 3 robots; s1"):
        containment(loads(tomllib_dumps(PAPER)), None, [1], wmsr=1)  # type: ignore[arg-type]
    sc = robust()
    assert loads(sc.to_toml()) == sc


def tomllib_dumps(doc: dict[str, object]) -> str:
    from fdi.base.tomlout import dumps

    return dumps(doc)


def test_fdi_mc_recover_wmsr_runs_the_three_arms_on_the_same_seeds() -> None:
    from fdi.api import containment as contain

    out = contain(robust(), runs=1, wmsr=True).to_dict()
    (run,) = out["per_run"]
    assert set(run) >= {"off", "on", "wmsr"} and run["actions"] == ["m accommodate offset:x at 16 s"]
    assert run["on"]["late_m"] < 0.15 < 0.4 < run["wmsr"]["late_m"]  # W-MSR leaves m off; the recovery does not
