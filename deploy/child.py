"""``fdi up`` as a child process of an experiment: its summary, or a :class:`~fdi.errors.DeployError` with the cause.

A sweep or a margin runs real deployments one after the other, each ``fdi up --json``
in its own process (so each has its own router, processes and run folder). A child
that prints no summary failed: the error names the deployment and gives the cause
its error output ends with (``fdi up: error: ...``), as ``fdi up`` itself reports a
service that failed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from fdi.base.service import PARENT_ENV
from fdi.deploy.processes import cause_in
from fdi.errors import DeployError

__all__ = ["up_child"]


def up_child(scenario: Path, args: list[str], timeout: float, what: str) -> dict[str, Any]:
    """Run ``fdi up SCENARIO --json ARGS``; return its summary (an incomplete run's too).

    Raises
    ------
    DeployError
        The child printed no summary (``what`` names it: ``delay 100 ms, seed 1``), or
        ran past ``timeout`` seconds.
    """
    argv = [sys.executable, "-m", "fdi.cli", "up", str(scenario), "--json", *args]
    env = os.environ | {PARENT_ENV: str(os.getpid())}  # it shuts down if this process dies (a killed dask worker)
    with tempfile.TemporaryFile("w+") as err:
        try:
            proc = subprocess.run(argv, stdout=subprocess.PIPE, stderr=err, text=True, timeout=timeout, env=env)
        except subprocess.TimeoutExpired:
            raise DeployError(f"fdi up ({what}) ran past {timeout:.0f} s") from None
        err.seek(0)
        stderr = err.read()
    lines = proc.stdout.strip().splitlines()
    if not lines:
        why = cause_in(stderr) or f"see its error output: {stderr[-500:].strip() or 'none'}"
        raise DeployError(f"fdi up ({what}) exited with code {proc.returncode} and no summary: {why}")
    summary: dict[str, Any] = json.loads(lines[-1])
    return summary
