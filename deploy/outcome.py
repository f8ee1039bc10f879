"""What a run leaves in its folder: ``state.json`` while it runs, ``summary.json`` when it ends.

``state.json`` (``fdi.deploy.state`` writes it atomically) says at every moment what
runs: ``fdi ps``, ``logs``, ``inject`` and ``down`` read it. ``summary.json`` is the
diagnoser's summary with what only deploy knows (each service's pid, exit code and
restarts, the recorder's counts, every process's refusals, the restart gaps, the
services that died), or, when no summary came (the diagnoser or the router died for
good), the summary deploy writes from what it saw itself.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from fdi.base.scenario import Scenario
from fdi.deploy.plan import UpOptions
from fdi.deploy.services import Services
from fdi.deploy.state import write_state
from fdi.diagnoser.summary import event_dict
from fdi.protocol.messages import Event

__all__ = ["fallback_summary", "final_summary", "save_state"]


def save_state(run_dir: Path, status: str, options: UpOptions, fleet: str, endpoint: str, services: Services) -> None:
    """Rewrite ``state.json``: ``status`` (``starting``, ``running``, ``stopped`` or ``failed``) and every service."""
    write_state(
        run_dir,
        {
            "status": status,
            "supervisor_pid": os.getpid(),
            "scenario": str(options.scenario_path),
            "fleet": fleet,
            "router": endpoint,
            "run_dir": str(run_dir),
            "clock": options.clock,
            "secure": options.secure,
            "speed": options.speed,
            "services": services.table(),
        },
    )


def _lost(services: Services) -> list[str]:
    """The services other than robots that stopped for good while the run went on, as the summary names them."""
    return [f"{name} exited with code {code} at t = {t:g} s" for name, code, t in services.lost]


def _died(services: Services) -> list[str]:
    """Every service that stopped for good while the run went on, robots first."""
    return [f"{r} exited with code {code}" for r, code in services.dead] + _lost(services)


def final_summary(
    run_dir: Path,
    summary: dict[str, Any],
    services: Services,
    recorder: dict[str, Any],
    deploy_rejects: dict[str, int],
    t0: float,
    ready_s: float | None = None,
) -> dict[str, Any]:
    """The diagnoser's ``summary`` with what only deploy knows; written to ``summary.json`` and returned.

    Adds ``run_dir``, ``t0`` (the wall clock of step 0: step ``k`` was due at
    ``t0 + k te / speed``), ``ready_s`` (from the first service's start until every
    service here was ready), ``services`` (pid, exit code and restarts of each), ``recorded``
    (the recorder's count per key), ``rejected_by`` (the recorder's and deploy's
    refusals beside the diagnoser's and the robots'), ``gaps``, ``failovers`` (a diagnoser
    or a router that died while another of its kind ran on), and ``complete: false``
    with the reason for every other service that died.
    """
    out = dict(summary)
    out["run_dir"] = str(run_dir)
    out["t0"] = t0
    out["ready_s"] = None if ready_s is None else round(ready_s, 3)
    out["services"] = {
        r.service.name: {"pid": r.child.pid if r.child else None, "exit_code": r.exit_code, "restarts": r.restarts}
        for r in services
    }
    out["recorded"] = recorder.get("counts", {})
    by = dict(out.get("rejected_by", {}))
    by["recorder"] = dict(recorder.get("rejected", {}))
    by["deploy"] = deploy_rejects
    out["rejected_by"] = by
    out["gaps"] = [g.as_dict() for g in services.gaps]
    if services.failovers:  # a diagnoser or router died and the other ran on (the run is whole)
        out["failovers"] = [{"service": n, "exit_code": c, "t": t} for n, c, t in services.failovers]
    if died := _died(services):
        out["complete"] = False
        out["incomplete_reason"] = "; ".join(filter(None, [out.get("incomplete_reason"), *died]))
    (run_dir / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
    return out


def fallback_summary(
    run_dir: Path, scenario: Scenario, failure: str, services: Services, events: list[Event], alarms: int
) -> dict[str, Any]:
    """No diagnoser summary came (it or the router died for good): write what deploy itself knows."""
    out = {
        "complete": False,
        "incomplete_reason": "; ".join([f"{failure}; no diagnosis summary", *_lost(services)]),
        "scenario": scenario.name,
        "robots": list(scenario.ids),
        "events": [event_dict(e) for e in events],
        "alarms_seen": alarms,
        "gaps": [g.as_dict() for g in services.gaps],
        "services": {r.service.name: {"exit_code": r.exit_code, "restarts": r.restarts} for r in services},
        "run_dir": str(run_dir),
    }
    (run_dir / "summary.json").write_text(json.dumps(out, indent=2) + "\n")
    return out
