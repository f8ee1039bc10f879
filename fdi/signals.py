"""Signal handling shared by every service process (robot, diagnoser, recorder, router)."""

from __future__ import annotations

import signal
import threading


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` instead of raising in the middle of a step."""

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
