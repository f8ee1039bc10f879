"""Several diagnosers, one voice: who publishes, decided over Zenoh liveliness, and a hand-over that loses nothing.

``[deploy] diagnosers = 2`` runs ``diagnoser`` and ``diagnoser-2`` (``fdi.protocol.diagnosers``); with
``[deploy] diagnoser_shards`` each shard has its own (``diagnoser-s2`` and ``diagnoser-s2-2``), and the roles
are decided within a shard: one diagnoser of each publishes, for its shard. Both
subscribe to everything and judge everything: a standby is *hot*, so the hand-over
changes nothing on the network. Only the **active** one publishes its events, the
summary and its file. The roles follow the diagnosers' liveliness
tokens (``fdi/<fleet>/alive/<name>``, one key each, as tokens on one key merge)
and no timer of our own: the active one is the lowest-ranked diagnoser whose token
is alive. A SIGKILL takes the token away within milliseconds (the router sees the
socket close), so the next one publishes from then on.

**No event missing, none twice.** Every diagnoser hears the events on the diagnosis
key. A standby holds the events it judged itself; when it becomes active it
publishes those of them it did not hear from its predecessor (one killed with
events still unsent leaves them to it), then every new one, and never one it
heard. Events are compared by what they say, not by their wall clock.

**A lost router is not a lost diagnoser.** When its own router link goes, a client
hears every other token go at once, and when it is back on a router (the other of
two), a token comes back only once its owner is back too. So a token counts as gone
only if it went while this diagnoser's own link stayed as it was: the shell reports
every transport that opens or closes (:meth:`Roles.transport`), and a token lost
across such a change, or within ``settle`` s after one, still counts as there. The
window is there because Zenoh hears the tokens go and the link change on threads of
its own: the link closed and reopened on the other router within 2 ms, and a busy
machine can deliver the tokens' loss after both. A token lost across a change that
is not back ``rejoin`` s after this diagnoser's last one counts as gone: its owner
died while the link changed. A standby with no router at all never takes over.

Either thread may come first, so a token lost on a link that has not changed (yet)
counts as gone only ``grace`` s later, if the link still has not changed: on a busy
machine the standby heard the primary's token go 0.1 s before its own link closed,
and published for that 0.1 s. A real takeover waits ``grace`` s more for it.

:class:`Roles` is this logic without Zenoh: the shell (``fdi.diagnoser.process``)
feeds it the tokens and events it hears and asks it what to publish.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from fdi.protocol.diagnosers import diagnoser_role
from fdi.protocol.messages import Event

__all__ = ["Roles", "event_identity"]


def _rank(name: str) -> int:
    role = diagnoser_role(name)
    return role[1] if role is not None else 0


def event_identity(e: Event) -> tuple[object, ...]:
    """What an event says, without when it was published (``wall``)."""
    return (e.kind, round(e.t, 6), e.robot, e.candidates, e.signature, e.channel)


class Roles:
    """Which diagnoser publishes, and what this one has to publish now.

    Parameters
    ----------
    name : this diagnoser's name (``diagnoser``, ``diagnoser-2``, ...).
    connected : whether this process is connected to a router now (a standby
        cut off from it does not take over).
    settle : a token lost within this many seconds after a change of this process's
        own link is lost with the link, not by its owner.
    rejoin : a token lost with the link counts as gone once this many seconds have
        passed since the link's last change without it coming back.
    grace : a token lost on a steady link counts as gone this many seconds later, if
        the link is still steady (its change may be told after the loss).
    clock : monotonic seconds (a test's own).
    """

    def __init__(
        self,
        name: str,
        connected: Callable[[], bool] = lambda: True,
        settle: float = 1.0,
        rejoin: float = 3.0,
        grace: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if (role := diagnoser_role(name)) is None:
            raise ValueError(f"a diagnoser's name is diagnoser, diagnoser-sS, either with -N (N >= 2), got {name!r}")
        self.name, self.shard = name, role[0]
        self._connected = connected
        self._settle, self._rejoin, self._grace, self._clock = settle, rejoin, grace, clock
        self._lock = threading.Lock()
        self._alive: set[str] = {name}
        #: Transports of this process opened or closed so far, and when the last one did.
        self._epoch = 0
        self._changed = -float("inf")
        #: A token's loss: the link's epoch then, whether it went with the link (else: its owner went), and when.
        self._gone: dict[str, tuple[int, bool, float]] = {}
        self._heard: set[tuple[object, ...]] = set()
        self._heard_count = 0
        self._held: list[Event] = []
        self._was_active: bool | None = None
        #: Who published from when: ``(diagnoser, fleet time)``, in order.
        self.served: list[tuple[str, float]] = []

    # ---------------------------------------------------------------- fed by Zenoh's threads

    def token(self, name: str, alive: bool) -> None:
        """A diagnoser's liveliness token appeared (``alive``) or went."""
        if (role := diagnoser_role(name)) is None or role[0] != self.shard or name == self.name:
            return  # not a diagnoser of this one's shard
        with self._lock:
            if alive:
                self._alive.add(name)
                self._gone.pop(name, None)
            else:
                self._alive.discard(name)
                now = self._clock()
                self._gone[name] = (self._epoch, now - self._changed < self._settle, now)

    def transport(self) -> None:
        """A transport of this process (its link to a router) opened or closed."""
        with self._lock:
            self._epoch += 1
            self._changed = self._clock()

    def heard(self, event: Event) -> None:
        """An event another diagnoser published."""
        with self._lock:
            self._heard.add(event_identity(event))
            self._heard_count += 1

    # ---------------------------------------------------------------- the shell's loop

    def active_name(self) -> str:
        with self._lock:
            return self._lowest()

    def _lowest(self) -> str:
        """The lowest-ranked diagnoser there (lock held): alive, lost with this one's own link lately, or lost
        too recently to tell."""
        now = self._clock()
        waiting = now - self._changed < self._rejoin
        with_link = {n for n, (epoch, settling, _) in self._gone.items() if epoch != self._epoch or settling}
        recent = {n for n, (_, _, at) in self._gone.items() if now - at < self._grace}
        there = self._alive | recent | (with_link if waiting else set())
        return min(there, key=_rank)

    @property
    def publishing(self) -> bool:
        """Whether this diagnoser published at its last :meth:`to_publish`."""
        return self._was_active is True

    def active(self) -> bool:
        """Whether this diagnoser publishes now (a standby without a router never takes over)."""
        if self.active_name() != self.name:
            return False
        return self._was_active is True or self.name == "diagnoser" or self._connected()

    def to_publish(self, events: Iterable[Event], t: float) -> list[Event]:
        """This diagnoser judged ``events`` (fleet time ``t``): those it is to publish now, in order.

        While standing by they are held; on taking over, the held ones nobody
        published come first. An event heard from another diagnoser is never published.
        """
        now_active = self.active()
        with self._lock:
            self._held.extend(events)
            if self._was_active != now_active or not self.served:
                self._note(now_active, t)
            self._was_active = now_active
            if not now_active:
                return []
            out = [e for e in self._held if event_identity(e) not in self._heard]
            self._held.clear()
            return out

    def _note(self, active: bool, t: float) -> None:
        who = self.name if active else self._lowest()
        if not self.served or self.served[-1][0] != who:
            self.served.append((who, t))

    def last_word(self, summary_heard: threading.Event, timeout: float = 30.0) -> bool:
        """At the end: whether this diagnoser publishes the summary (it is active, or became so because its
        active one went before it had published one); a standby waits up to ``timeout`` s for either."""
        deadline = time.monotonic() + timeout
        while not self.active() and not summary_heard.is_set() and time.monotonic() < deadline:
            summary_heard.wait(0.05)
        return self.active()

    def heard_count(self) -> int:
        with self._lock:
            return self._heard_count

    def timeline(self, end: float) -> list[dict[str, Any]]:
        """``served`` as the summary's ``diagnosers``: each one with the fleet times it published from and to."""
        out = []
        for i, (name, start) in enumerate(self.served):
            to = self.served[i + 1][1] if i + 1 < len(self.served) else end
            out.append({"name": name, "from": round(start, 3), "to": round(to, 3)})
        return out
