"""What every ``fdi bench`` figure shares: its shape (a figure beside a same-run baseline), progress, the paper."""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["PY", "TICK", "figure", "paper", "say"]

PY = sys.executable
TICK = 0.01


def paper() -> Path:
    """The shipped paper scenario's file."""
    from fdi.base.loader import shipped

    return shipped()["paper"]


def figure(value: float, baseline: float, unit: str, command: str, baseline_is: str, **detail: Any) -> dict[str, Any]:
    return {
        "figure": round(value, 4),
        "baseline": round(baseline, 4),
        "ratio": round(value / baseline, 4) if baseline else None,
        "unit": unit,
        "command": command,
        "baseline_is": baseline_is,
        "detail": detail,
    }


def say(msg: str) -> None:
    """Progress on stderr (stdout stays the table or the JSON)."""
    sys.stderr.write(f"[bench {time.strftime('%H:%M:%S')}] {msg}\n")
    sys.stderr.flush()
