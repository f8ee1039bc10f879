"""Recovery: which identified faults the fleet acts on, and when an action is undone.

The diagnoser reports every identification it makes (``fdi.diagnoser.identify``); it
*acts* on far fewer. The rule that acts is stricter than the rule that reports, so
that no action is ever taken on a false alarm. An identified fault is accommodated
(``fdi.agents.accommodation``) only when all of these hold:

1. its robot was isolated by its own innovation (local evidence, not a pattern);
2. two fits in a row, :data:`~fdi.diagnoser.identify.EVERY_S` apart, said the same
   kind, target and size (the later size inside the earlier one's 95 % interval);
3. its kind and target are ones the identification names reliably (:data:`ACTED`) and the robot can
   accommodate (:data:`~fdi.agents.accommodation.ACCOMMODATED`); the size is at least
   :data:`MIN_SIZE`, and its 95 % interval excludes 0 and is narrower than the size itself;
4. no timing condition is active (no robot late, silent or lost, no overload): a
   diagnosis made on starved evidence names no action;
5. nothing is being accommodated on that robot already.

Each action is a ``recovered`` event (channel ``accommodate kind:target``), sent to
the robot as a command. It is undone (a ``recovered`` event ``restore kind:target``)
when its fault is seen to end:

- an accommodated ``offset``: at the robot's next ``isum`` alarm on that coordinate, on
  the side opposite the offset's, :data:`REVERSE_AFTER_S` or more after the action. The
  robot's innovations are its diagnostic filter's, which the accommodation leaves alone;
  it has absorbed the offset, so the offset's end is a jump the other way. Waiting for
  ``cleared`` would leave the correction on a sensor that no longer needs it: every body
  off the path the other way, and the episode never quiet;
- any other action: when the episode is ``cleared``.

**Re-routing.** A robot declared ``lost`` (silent for ``lost_after`` s; never in an overload,
where the diagnoser names no robot) leaves its followers with an input that no longer moves.
Each of them is re-routed (``fdi.agents.commands``): the lost robot is replaced among what it
follows by the lost robot's nearest healthy in-neighbours, searched upstream past robots lost
too, and if there are none (the lost robot led), the follower tracks the path itself. Each is a
``recovered`` event, channel ``route around LOST``, its ``candidates`` what the follower follows
from then on, and the diagnoser's signature table follows the new graph; it keeps the lost
robot's edge to the follower too, so that the follower's reference alarms while it settles on its
new input (the lost robot's doing) are explained by it. When the lost robot is heard again
(``resumed``), its followers are routed back (``route back LOST``).
"""

from __future__ import annotations

import math

from fdi.agents.accommodation import ACCOMMODATED, Accommodation
from fdi.diagnoser.channels import family
from fdi.diagnoser.identify import Answer
from fdi.diagnoser.signatures import SignatureTable
from fdi.protocol.messages import Command, Event

__all__ = ["ACTED", "MIN_SIZE", "REVERSE_AFTER_S", "Recovery", "command_of"]

#: The kinds (and targets) acted on. The campaign (docs/detection.md) names offsets, actuator biases, stuck sensors
#: and noise right in 90 to 100 % of runs, drifts in half and actuator losses in a quarter. A 0.5 loss of the turn
#: rate still comes out a turn-rate bias of -0.6 rad/s at the first fit in 9 of 12 runs (the loss from the second
#: on): acting on the turn rate's biases took such runs 3.7 m off the path where the loss alone takes them 0.9 m
#: (docs/recovery.md). So a drift, a loss and a turn-rate bias are reported, never acted on; an acceleration bias is.
ACTED = {"offset": ("x", "y"), "stuck": ("x", "y"), "noise": ("x", "y"), "actuator_bias": ("a",)}
#: The smallest size acted on, per kind (m, rad/s or m/s^2; a noise's std in m): twice the bank's probe, 2.5 times
#: the sensor's noise. Small answers are where kinds are confused: in 20 runs of a 0.5 loss of m's acceleration,
#: every wrong answer that would have been acted on was an offset or an actuator bias of 0.086 to 0.115.
MIN_SIZE = {"offset": 0.2, "actuator_bias": 0.2, "noise": 0.05}
#: An offset's own response has a reverse lobe in its first second (the filter overshoots back): an alarm on the
#: other side that soon is not the offset's end (the episode's latch waits as long: ``decision_window``).
REVERSE_AFTER_S = 1.0


class Recovery:
    """The actions on a fleet: started on confirmed identifications, undone on ``cleared``."""

    def __init__(self) -> None:
        self._acting: dict[str, tuple[Accommodation, float]] = {}  # each robot's action, and when it was taken
        self._lost: set[str] = set()
        #: Each re-routed robot: what it followed before its first route, and what it follows now.
        self._before: dict[str, tuple[str, ...]] = {}
        self._follows: dict[str, tuple[str, ...]] = {}

    @property
    def acting(self) -> dict[str, Accommodation]:
        """Per robot, the fault it accommodates now."""
        return {r: a for r, (a, _) in self._acting.items()}

    def confirmed(self, robot: str, channel: str | None, answer: Answer, t: float, calm: bool) -> Event | None:
        """A fit of isolated ``robot`` (isolated on ``channel``) agreed with the one before; ``calm``: no timing
        condition is active. The ``recovered`` event of the action it starts, or None (rules 1 to 5)."""
        action = _action(answer)
        if action is None or not calm or robot in self._acting or not _innovation(channel):
            return None
        self._acting[robot] = (action, t)
        size = answer.size or ()
        return Event("recovered", t, robot=robot, channel=f"accommodate {action.kind}:{action.target}",
                     onset=action.onset, size=size)  # fmt: skip

    def alarmed(self, robot: str, channel: str, direction: int, t: float) -> list[Event]:
        """An alarm of ``robot`` on ``channel`` began at ``t`` (``direction``: an ``isum`` side, else 0): the
        reverse jump of an accommodated offset's end undoes it."""
        if (acting := self._acting.get(robot)) is None:
            return []
        action, since = acting
        if action.kind != "offset" or channel != f"isum_{action.target}":
            return []
        if direction != -math.copysign(1.0, action.magnitude) or t < since + REVERSE_AFTER_S:
            return []
        return [self._restore(robot, t)]

    def rerouted(self, robot: str, t: float, table: SignatureTable, lost: bool) -> tuple[list[Event], SignatureTable]:
        """``robot`` is ``lost`` (or heard again): the ``recovered`` events that route the robots it changes for
        around it (or back), and the signature table of the graph they leave."""
        if lost:
            self._lost.add(robot)
        elif robot in self._lost:
            self._lost.discard(robot)
        else:
            return [], table
        rows = dict(zip(table.robots, table.inputs, strict=True))
        index = {r: i for i, r in enumerate(table.robots)}
        events = []
        for f in table.robots:
            before = self._before.get(f, rows[f])  # what it followed before any route
            if f in self._lost or (f not in self._before and not set(before) & self._lost):
                continue
            found = {r for src in before for r in self._healthy(src, rows, {f})} - {f}
            follows = tuple(sorted(found, key=index.__getitem__))
            if follows == self._follows.get(f, before):
                continue
            self._before[f], self._follows[f] = before, follows
            if follows == before:
                del self._before[f], self._follows[f]
            # The table keeps the lost robots' edges: what the follower did before the route is their doing still.
            rows[f] = tuple(sorted(found | (set(before) & self._lost), key=index.__getitem__))
            gone = ",".join(r for r in before if r in self._lost)
            what = f"around {robot}" if lost else f"around {gone}" if f == robot else f"back {robot}"
            events.append(Event("recovered", t, robot=f, channel=f"route {what}", candidates=follows))
        return events, SignatureTable(table.robots, tuple(rows[r] for r in table.robots))

    def _healthy(self, src: str, rows: dict[str, tuple[str, ...]], seen: set[str]) -> set[str]:
        """``src`` if it is not lost, else its nearest healthy in-neighbours upstream, along what each robot followed
        before any route (none past a lost leader)."""
        if src not in self._lost:
            return {src}
        seen.add(src)
        return {r for up in self._before.get(src, rows[src]) if up not in seen for r in self._healthy(up, rows, seen)}

    def cleared(self, t: float) -> list[Event]:
        """The episode is over: every action of it undone."""
        return [self._restore(r, t) for r in list(self._acting)]

    def _restore(self, robot: str, t: float) -> Event:
        a, _ = self._acting.pop(robot)
        return Event("recovered", t, robot=robot, channel=f"restore {a.kind}:{a.target}")


def command_of(event: Event) -> Command | None:
    """The command that carries out a ``recovered`` event at its robot; None for any other event."""
    if event.kind != "recovered" or event.robot is None or not event.channel:
        return None
    verb, _, what = event.channel.partition(" ")
    kind, _, target = what.partition(":")
    if verb == "route":
        return Command(event.robot, "route", {"inputs": list(event.candidates)})
    if verb == "restore":
        return Command(event.robot, "restore", {"kind": kind, "target": target})
    magnitude = event.size[0] if event.size else 0.0
    fault = {"kind": kind, "target": target, "magnitude": magnitude, "onset": event.onset or 0.0}
    return Command(event.robot, "accommodate", fault)


def _innovation(channel: str | None) -> bool:
    return channel is not None and family(channel) == "innovation"


def _action(answer: Answer) -> Accommodation | None:
    """The accommodation of an identified fault, if it is one a robot can do and its size is sure enough."""
    if answer.kind is None or answer.target not in ACTED.get(answer.kind, ()) or answer.kind not in ACCOMMODATED:
        return None
    if answer.size is None:  # stuck: the channel is dropped, no size needed
        return Accommodation(answer.kind, answer.target, 0.0, answer.onset) if answer.kind == "stuck" else None
    m, low, high = answer.size
    if abs(m) < MIN_SIZE[answer.kind] or not (low > 0.0 or high < 0.0) or high - low >= abs(m):
        return None
    return Accommodation(answer.kind, answer.target, m, answer.onset)
