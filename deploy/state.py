"""The run folder and its ``state.json``: how ``fdi ps``, ``logs``, ``inject`` and ``down`` find a deployment.

The supervisor rewrites ``state.json`` atomically whenever a service starts or
stops: ``status`` (``starting``, ``running``, then ``stopped`` or ``failed``),
the supervisor's pid, the fleet and router, and one entry per service (pid,
running, exit code, restarts, log, command).
"""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path
from typing import Any

__all__ = ["STATE_FILE", "new_run_dir", "read_state", "write_state"]

STATE_FILE = "state.json"


def new_run_dir(runs_dir: Path, name: str) -> Path:
    """Create ``runs_dir/<name>-<timestamp>/logs/`` and point ``runs_dir/latest`` at it."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    base = runs_dir / f"{name}-{stamp}"
    path, i = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{i}")
        i += 1
    (path / "logs").mkdir(parents=True)
    latest = runs_dir / "latest"
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink()
        latest.symlink_to(path.name)
    except OSError:
        pass
    return path


def write_state(run_dir: Path, state: dict[str, Any]) -> None:
    """Replace ``run_dir/state.json`` atomically (readers never see half a file)."""
    tmp = run_dir / (STATE_FILE + ".tmp")
    tmp.write_text(json.dumps(state, indent=2) + "\n")
    tmp.replace(run_dir / STATE_FILE)


def read_state(run_dir: Path) -> dict[str, Any]:
    """The run's ``state.json``."""
    data: dict[str, Any] = json.loads((run_dir / STATE_FILE).read_text())
    return data
