"""The service shell every process of a deployment shares: stop handlers and exit codes."""

from __future__ import annotations

import signal
import threading
from typing import Final

#: Exit codes of ``fdi`` commands and of the services ``fdi up`` starts.
EXIT_OK: Final = 0
#: A run that failed (a service died, no summary, an incomplete run).
EXIT_FAILED: Final = 1
#: A user error: bad scenario, thresholds, recording or arguments (the message says which).
EXIT_USAGE: Final = 2
#: A lockstep robot whose neighbour stopped sending.
EXIT_STUCK: Final = 3
#: A robot whose scenario ``crash`` fault fired; deploy does not restart it.
EXIT_CRASHED: Final = 70
#: Interrupted by Ctrl-C or SIGTERM, shut down cleanly.
EXIT_INTERRUPTED: Final = 130
#: Exit status when stdout was closed by its reader (128 + SIGPIPE, as a shell reports it).
EXIT_BROKEN_PIPE: Final = 141


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` instead of raising in the middle of a step."""

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


__all__ = [
    "EXIT_BROKEN_PIPE",
    "EXIT_CRASHED",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "EXIT_STUCK",
    "EXIT_USAGE",
    "install_stop_handlers",
]
