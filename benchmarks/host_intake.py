"""The diagnoser's intake of robot hosts' batches, in one process: microseconds per residual.

A star of N robots simulated (its leader's fault moved to ``--fault ROBOT`` at 6 s, or
none), its steps packed as hosts of PER robots send them (one ``HostSteps`` per host
and 10 steps), decoded, then pushed into a live-style diagnoser (``own_silence``
False) two ways: as each robot's ``Residual`` (``HostSteps.residuals``, what it took
before rows) and as the batches' rows (``Diagnoser.rows_of``). Best of 3; same events.

    .venv/bin/python benchmarks/host_intake.py 500 --per 250 --seconds 6 [--fault r317]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from fdi.agents.sim import simulate
from fdi.base.fault import Fault
from fdi.base.loader import load
from fdi.base.scenario import Scenario
from fdi.bench.fleet import _fleet
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.thresholds import load as load_thresholds
from fdi.protocol.codec import decode, encode
from fdi.protocol.messages import HOST_FLOATS, HostSteps, Step


def host_batches(sc: Scenario, per: int) -> list[HostSteps]:
    """The run's steps as hosts of ``per`` robots send them, encoded and decoded again."""
    trace = simulate(sc)
    steps = {
        r: [Step.of(*s) for s in zip(rt.truth, rt.state, rt.residual, strict=True)] for r, rt in trace.robots.items()
    }
    hosts = [sc.ids[i : i + per] for i in range(0, len(sc.ids), per)]
    out = []
    for first in range(0, sc.steps, 10):
        for h, robots in enumerate(hosts):
            rows = [(j, steps[r][k]) for k in range(first, min(sc.steps, first + 10)) for j, r in enumerate(robots)]
            ints = np.array([(j, s.k, s.age, s.stale, int(s.measured)) for j, s in rows], dtype=np.int64)
            floats = np.array([[v for name in HOST_FLOATS for v in np.atleast_1d(getattr(s, name))] for _, s in rows])
            batch = HostSteps(f"host{h}", tuple(robots), ints, floats)
            msg = decode(encode(batch, first, 0.0)).msg
            assert isinstance(msg, HostSteps)
            out.append(msg)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robots", type=int)
    ap.add_argument("--per", type=int, default=250)
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--fault", default="", help="an offset of 0.5 m on this robot's x from t = 6 s")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path, thresholds_path = _fleet("star", args.robots, args.seconds, Path(tmp))
        sc, thresholds = load(str(path)), load_thresholds(thresholds_path)
    sc = replace(sc, faults=(Fault(args.fault, "offset", "x", 0.5, 6.0),) if args.fault else ())
    batches = host_batches(sc, args.per)
    table = SignatureTable.from_inputs(sc.ids, sc.inputs)

    def judge(rows: bool) -> tuple[float, Diagnoser]:
        d = Diagnoser(table, thresholds, sc.diagnoser, own_silence=False)
        began = time.perf_counter()
        for b in batches:
            d.push_many([d.rows_of(b)] if rows else [m for _, ms in b.residuals() for m in ms])  # type: ignore[list-item]
        d.finish()
        return time.perf_counter() - began, d

    events = []
    for rows in (False, True):
        best, d = min((judge(rows) for _ in range(3)), key=lambda x: x[0])
        events.append(d.events)
        how = "rows     " if rows else "residuals"
        rate = f"{best / d.received * 1e6:.2f} us a residual, {d.received / best:,.0f}/s"
        print(f"{how}: {d.received} residuals in {best:.3f} s, {rate}; {d.fleet_steps} of {sc.steps} steps over arrays")
    print("same events:", events[0] == events[1])


if __name__ == "__main__":
    main()
