"""``fdi up -d``: start the supervisor in the background and return once the run is up (or failed).

The supervisor is an ``fdi up`` started with its own run folder; this process
waits for that folder's ``state.json`` to say ``running`` (or ``failed``), then
leaves it running. ``fdi ps``, ``logs``, ``inject`` and ``down`` find it there.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from fdi.base.scenario import Scenario
from fdi.base.service import PARENT_ENV
from fdi.deploy import processes
from fdi.deploy.plan import UpOptions
from fdi.deploy.state import STATE_FILE, new_run_dir
from fdi.errors import DeployError

__all__ = ["up_detached"]

#: Seconds the background supervisor has to get the whole fleet running.
START_TIMEOUT = 120.0


def up_detached(scenario: Scenario, options: UpOptions) -> tuple[Path, int]:
    """Start ``fdi up`` in the background; return its run folder and supervisor pid once it runs.

    Raises
    ------
    DeployError
        If the supervisor exits, fails or is not running within :data:`START_TIMEOUT`.
    """
    run_dir = options.run_dir or new_run_dir(options.runs_dir, scenario.name)
    argv = [sys.executable, "-m", "fdi.cli", *options.background_args(run_dir)]
    # Detached, it outlives this launcher: it does not watch its parent (as a deployment an experiment runs does).
    child = processes.start("deploy", argv, run_dir / "logs" / "deploy.log", env={PARENT_ENV: ""})
    log = run_dir / "logs" / "deploy.log"
    deadline = time.monotonic() + START_TIMEOUT
    state: dict[str, Any] = {}
    while state.get("status") not in ("running", "failed", "stopped"):
        if child.poll() is not None and not (run_dir / STATE_FILE).exists():
            raise DeployError(f"supervisor exited with code {child.poll()}; see {log}")
        if time.monotonic() > deadline:
            processes.stop(child)
            raise DeployError(f"not running after {START_TIMEOUT:g} s, stopped it; see {log}")
        time.sleep(0.1)  # another process's file is the only signal here: the supervisor is detached
        try:
            state = json.loads((run_dir / STATE_FILE).read_text())
        except (OSError, json.JSONDecodeError):
            state = {}
    if state.get("status") != "running":
        processes.stop(child)
        raise DeployError(f"deployment {state.get('status', 'not running')}; see {log}")
    return run_dir, child.pid
