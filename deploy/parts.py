"""A fleet split over several ``fdi up``s: who must join before the start, when to give up, when to leave.

The parts of a fleet (``--only``, ``--except``, ``--connect``; on one host or several)
are clients of one router under one ``--fleet``. Each starts, watches and stops only
its own services (``fdi.deploy.services``); what they know of each other comes from
the bus (``fdi.deploy.bus``): the other parts' liveliness tokens and the start.

- Before it starts anything on a router it joins, a part makes sure none of its
  services already runs in the fleet (two ``m`` would both step).
- The part that runs the diagnoser sends the start once every other part's services
  have joined; the others wait for that start.
- A part without the diagnoser stops waiting for the summary once it cannot come.
- The part that runs the router stops it last, once the other parts' services have left
  (with two routers on two parts, each stops its own when it is done: the other's
  clients move to the other router).

A whole fleet on one ``fdi up`` is the case with no other parts: every wait returns at once.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Final

import zenoh

from fdi.deploy.bus import BusView
from fdi.deploy.plan import Service
from fdi.errors import DeployError, Interrupted
from fdi.protocol import keys
from fdi.protocol.diagnosers import diagnoser_role

__all__ = ["GONE_S", "JOIN_TIMEOUT", "LEAVE_S", "Parts"]

log = logging.getLogger("fdi.up")

#: Seconds a part of a split fleet waits for the other parts to join (they are started by hand, maybe elsewhere).
JOIN_TIMEOUT: Final = 300.0
#: Seconds the diagnoser may be gone from the bus before a part without it stops waiting for its summary.
GONE_S: Final = 10.0
#: Seconds the part that runs the router waits, at the end, for the other parts to stop their services.
LEAVE_S: Final = 15.0
#: The kinds of service a fleet cannot start without (not a router: a zenohd has no token; nor a viewer).
_NEEDED: Final = ("recorder", "diagnoser", "robot", "host")


class Parts:
    """This ``fdi up``'s part of a fleet and the others'.

    Parameters
    ----------
    here : the services this ``fdi up`` starts (``fdi.deploy.plan.started_here``).
    fleet : every service of the fleet, this part's and the others'.
    bus : deploy's view of the bus (the other parts' tokens, the start).
    interrupted : set on Ctrl-C; every wait ends with :class:`~fdi.errors.Interrupted`.

    ``_gone_since`` is the supervisor's main thread's alone.
    """

    def __init__(self, here: frozenset[str], fleet: list[Service], bus: BusView, interrupted: threading.Event) -> None:
        self.here = here
        self.fleet = fleet
        self.bus = bus
        self.interrupted = interrupted
        #: Since when (monotonic) the diagnoser of another part has been gone from the bus.
        self._gone_since: float | None = None

    @property
    def starts(self) -> bool:
        """Whether this part sends the fleet's start (it runs the diagnoser)."""
        return "diagnoser" in self.here

    def others(self) -> list[str]:
        """The other parts' services that must be on the bus before the start."""
        return [s.name for s in self.fleet if s.name not in self.here and s.kind in _NEEDED]

    def refuse_taken(self, session: zenoh.Session, endpoint: str) -> None:
        """A part joining a router: none of its services may run in the fleet already."""
        replies = session.liveliness().get(keys.alive_all(self.bus.fleet), timeout=2.0)
        alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
        taken = sorted(alive & {s.name for s in self.fleet if s.name in self.here and s.kind != "router"})
        if taken:
            raise DeployError(
                f"{', '.join(taken)} already running in fleet {self.bus.fleet} at {endpoint} (another fdi up "
                "started them): leave them out of this one (--only/--except), or pick another --fleet"
            )

    def wait_others(self, check_local: Callable[[], None], endpoint: str) -> None:
        """Until the other parts' services have joined and, in a part without the diagnoser, the start came.

        ``check_local`` raises if a service of this part exited meanwhile.
        """
        others = self.others()
        if not others:
            return
        fleet = self.bus.fleet
        log.info("waiting up to %g s for %s (another fdi up's) to join fleet %s at %s",
                 JOIN_TIMEOUT, ", ".join(others), fleet, endpoint)  # fmt: skip

        def tick() -> None:
            if self.interrupted.is_set():
                raise Interrupted("interrupted while the fleet was joining")
            check_local()

        bus = self.bus
        if not bus.wait_until(lambda: set(others) <= bus.alive and (self.starts or bool(bus.t0)), JOIN_TIMEOUT, tick):
            with bus.cond:
                missing = sorted(set(others) - bus.alive) or ["the start (sent by the fdi up with the diagnoser)"]
            raise DeployError(
                f"fleet {fleet}: {', '.join(missing)} did not come within {JOIN_TIMEOUT:g} s; start the "
                f"other parts with fdi up --fleet {fleet} --connect and --only/--except"
            )
        log.info("fleet %s complete: %s joined", fleet, ", ".join(others))

    def check(self, robots_finished: bool) -> None:
        """A part without the diagnoser: stop waiting for the summary once it cannot come.

        It cannot once the diagnoser (another part's) has been gone from the bus for
        :data:`GONE_S`, or once every robot of this part has finished and left without
        it (a robot waits 60 s for its stop). A robot that died is the diagnoser's to
        judge: its summary is still to come.
        """
        bus = self.bus
        with bus.cond:
            if self.starts or bus.summary is not None:
                return
            gone = not any(diagnoser_role(name) is not None for name in bus.alive)  # a standby counts
        now = time.monotonic()
        self._gone_since = (self._gone_since or now) if gone else None
        if self._gone_since is not None and now - self._gone_since > GONE_S:
            raise DeployError(f"the diagnoser (another fdi up's) has been gone for {GONE_S:g} s: no summary will come")
        if robots_finished:
            raise DeployError("every robot of this part has finished, and no summary came from the diagnoser")

    def let_others_leave(self) -> None:
        """A part that runs the only router stops it last: once the other parts' services have gone (at most
        LEAVE_S). With a router in another part too, theirs moves to that one."""
        routers = {s.name for s in self.fleet if s.kind == "router"}
        if not routers & self.here or routers - self.here:
            return
        others = {s.name for s in self.fleet if s.name not in self.here and s.kind != "router"}
        bus = self.bus
        if not bus.wait_until(lambda: not others & bus.alive or self.interrupted.is_set(), LEAVE_S):
            with bus.cond:
                still = ", ".join(sorted(others & bus.alive))
            log.warning("%s still on the bus after %g s; stopping the router anyway", still, LEAVE_S)
