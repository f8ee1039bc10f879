"""The service shell every process of a deployment shares: stop handlers, the watch on the parent, and the
garbage collector set for a stream of messages."""

from __future__ import annotations

import gc
import logging
import os
import signal
import threading
import time
from typing import Final

from fdi.errors import EXIT_INTERRUPTED

log = logging.getLogger("fdi.service")

#: The pid of the process that started a service (deploy sets it in the service's environment).
PARENT_ENV: Final = "FDI_PARENT_PID"
#: How often a service checks that its parent is still there (s).
PARENT_POLL_S: Final = 0.5
#: How long an orphaned service may take to shut down cleanly before it exits anyway (s).
ORPHAN_EXIT_S: Final = 10.0


#: Allocations between two young-generation collections in a service (CPython's default is 700).
GC_YOUNG: Final = 50_000


def settle_memory() -> None:
    """Once a service has built what it keeps for the run: no collector passes over it again, and young
    collections come every :data:`GC_YOUNG` allocations, not 700.

    The diagnoser allocates a few objects per residual and frees them at once,
    without cycles; each young collection then walks them for nothing and each full
    one walks everything it keeps. ``gc.freeze`` moves what exists now out of the
    collector's sight. On a 100-robot star the diagnoser went from 31.4 to 27.6 % of
    a core; the recorder and a host showed no difference, so they keep the defaults.
    """
    gc.collect()
    gc.freeze()
    _, older, oldest = gc.get_threshold()
    gc.set_threshold(GC_YOUNG, older, oldest)


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` instead of raising in the middle of a step.

    A service started by deploy (``$FDI_PARENT_PID`` set) also stops when that
    parent is gone, so a killed supervisor leaves no orphans (:func:`watch_parent`).
    """

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    parent = os.environ.get(PARENT_ENV, "")
    if parent.isdigit() and int(parent) > 1:
        watch_parent(stop, int(parent))


def watch_parent(stop: threading.Event, parent: int) -> threading.Thread:
    """Set ``stop`` once ``parent`` is no longer this process's parent; exit ``ORPHAN_EXIT_S`` later.

    The parent's death reparents a process (to init or a subreaper), so polling
    ``getppid`` every ``PARENT_POLL_S`` notices it; unlike ``PR_SET_PDEATHSIG`` it
    does not depend on which of the parent's threads started the service.
    """

    def watch() -> None:
        while not stop.wait(PARENT_POLL_S):
            if os.getppid() != parent:
                log.warning("supervisor pid %d is gone: stopping", parent)
                stop.set()
                # A daemon thread: a clean shutdown ends the process, and this sleep with it.
                time.sleep(ORPHAN_EXIT_S)
                log.error("still running %g s after the supervisor died: exiting", ORPHAN_EXIT_S)
                os._exit(EXIT_INTERRUPTED)

    thread = threading.Thread(target=watch, name="fdi-parent-watch", daemon=True)
    thread.start()
    return thread


__all__ = ["ORPHAN_EXIT_S", "PARENT_ENV", "PARENT_POLL_S", "install_stop_handlers", "watch_parent"]
