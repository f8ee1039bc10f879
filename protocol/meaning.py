"""Checks by meaning: what the codec accepts can still be impossible.

The codec (:mod:`fdi.protocol.codec`) checks shapes and types: a Pose of four
floats passes even when they are NaN, and a step of 10^9 is an int. A receiver
that knows its run (the tick ``te`` and the number of steps) checks here that a
message could have come from it: finite poses and inputs, a step inside the run
whose time is ``k * te``, residuals that are NaN only where nothing was
measured, batches of consecutive steps, a start time within reach of now, and
reports and summaries with the fields their readers use. :func:`problem` names the first
thing wrong, or returns None; :func:`~fdi.protocol.receive.receive` turns that
into a counted rejection.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from fdi.protocol.messages import (
    HOST_AT,
    ROBOT_REPORT_FIELDS,
    Event,
    Flush,
    HostSteps,
    Message,
    Pose,
    Progress,
    Report,
    Start,
    Step,
    Steps,
    Summary,
)

__all__ = [
    "AHEAD_STEPS", "FRESH_S", "START_WINDOW_S", "RunBounds", "RunStart", "ahead_of_clock", "foreign_robots", "problem",
    "stale_send",
]  # fmt: skip

#: How far from the receiver's clock a start time may be (s): a deployment starts within seconds.
START_WINDOW_S = 60.0
#: How many steps a realtime message may be ahead of the step the receiver's wall clock is at.
#: Every process steps on the same clock from the same start, so a real message is never ahead
#: (only behind, by its delay); the margin covers rounding. More is a forged or replayed message.
AHEAD_STEPS = 10


#: How far before the run's start, or after its arrival, a message's stamp may be (s of wall time): every
#: process of a fleet shares one machine's clock, so more is another run's message, or a forged one
#: (``stale_send``; a receiver's own backlog is neither).
FRESH_S = 5.0


class RunStart:
    """When the receiver's run started (``t0`` of the first ``Start`` it accepted; None before).

    Freshness is judged against it, not against the receiver's wall clock: a receiver far
    behind (starved, a backlog in its own queue) still takes what it was sent during the run.
    """

    __slots__ = ("t0",)

    def __init__(self) -> None:
        self.t0: float | None = None

    def saw(self, t0: float) -> None:
        """An accepted ``Start`` of ``t0``: the first one is the run's."""
        if self.t0 is None:
            self.t0 = t0


@dataclass(frozen=True, slots=True)
class RunBounds:
    """What a receiver knows of its run: the tick ``te`` (s), the number of steps and, if it
    refuses old messages, how far outside the run a stamp may be (``fresh_s``; :func:`stale_send`)."""

    te: float
    steps: int
    fresh_s: float | None = None
    #: The receiver's own: when its run started, once it has heard (``stale_send``).
    start: RunStart = field(default_factory=RunStart, compare=False, repr=False)


def _finite(values: Iterable[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def _step_place(k: int, t: float, b: RunBounds) -> str | None:
    if not 0 <= k < b.steps:
        return f"step {k} outside the run's 0..{b.steps - 1}"
    if not math.isfinite(t) or abs(t - k * b.te) > 1e-6 * max(1.0, abs(k * b.te)):
        return f"step {k} at t = {t!r}, not k * te = {k * b.te:g}"
    return None


def _pose(p: Pose, b: RunBounds) -> str | None:
    if (why := _step_place(p.k, p.t, b)) is not None:
        return why
    if not _finite((*p.x, *p.u_applied, *p.x_hat, *p.u)):
        return f"step {p.k}: a pose or input that is not finite"
    return None


def _step(s: Step, b: RunBounds) -> str | None:
    if (why := _step_place(s.k, s.t, b)) is not None:
        return why
    if not _finite((*s.x, *s.u_applied, *s.x_hat, *s.u, *s.ref, *s.truth_err)):
        return f"step {s.k}: a state, input or reference residual that is not finite"
    if s.measured and not (_finite(s.innov) and math.isfinite(s.nis) and s.nis >= 0.0):
        return f"step {s.k}: measured, but the innovation or NIS is not a finite (non-negative) number"
    if s.age < 0 or s.stale < 0 or not (_finite((s.age_ms, s.lag_ms)) and s.age_ms >= 0.0 and s.lag_ms >= 0.0):
        return f"step {s.k}: negative or non-finite timing"
    return None


def _steps(batch: Steps, b: RunBounds) -> str | None:
    if not batch.steps:
        return "an empty batch"
    k0 = batch.steps[0].k
    for i, s in enumerate(batch.steps):
        if s.k != k0 + i:
            return f"a batch from step {k0} whose step {i} is {s.k}, not {k0 + i} (steps must be consecutive)"
        if (why := _step(s, b)) is not None:
            return why
    return None


#: A host batch's float columns that must be finite in every row: the states, inputs, reference residuals
#: and truth errors (the innovation and the NIS only where measured).
_ALWAYS_FINITE = np.r_[1 : HOST_AT["innov"], HOST_AT["truth_err"] : HOST_AT["truth_err"] + 4]


def _host_steps(h: HostSteps, b: RunBounds) -> str | None:
    """:func:`_steps` for each robot of a host's batch, over its columns at once; the first bad row's robot named."""
    ints, f = h.ints, h.floats
    r, k = ints[:, 0], ints[:, 1]
    kt = k * b.te
    t = f[:, HOST_AT["t"]]
    innov = f[:, HOST_AT["innov"] : HOST_AT["innov"] + 2]
    nis = f[:, HOST_AT["nis"]]
    timing = f[:, HOST_AT["age_ms"] : HOST_AT["lag_ms"] + 1]
    measured = ints[:, 4] == 1
    checks: tuple[tuple[NDArray[np.bool_] | np.bool_, Callable[[int], str]], ...] = (
        ((k < 0) | (k >= b.steps), lambda i: f"step {k[i]} outside the run's 0..{b.steps - 1}"),
        (~(np.abs(t - kt) <= 1e-6 * np.maximum(1.0, np.abs(kt))),
         lambda i: f"step {k[i]} at t = {float(t[i])!r}, not k * te = {float(kt[i]):g}"),
        (~np.isfinite(f[:, _ALWAYS_FINITE]).all(axis=1),
         lambda i: f"step {k[i]}: a state, input or reference residual that is not finite"),
        (measured & ~(np.isfinite(innov).all(axis=1) & (nis >= 0.0)),
         lambda i: f"step {k[i]}: measured, but the innovation or NIS is not a finite (non-negative) number"),
        ((ints[:, 2] < 0) | (ints[:, 3] < 0) | ~(timing >= 0.0).all(axis=1) | ~np.isfinite(timing).all(axis=1),
         lambda i: f"step {k[i]}: negative or non-finite timing"),
    )  # fmt: skip
    for bad, why in checks:
        if bad.any():
            i = int(np.argmax(bad))
            return f"{h.robots[r[i]]}: {why(i)}"
    order = np.lexsort((k, r))
    same = r[order][1:] == r[order][:-1]
    gaps = same & (np.diff(k[order]) != 1)
    if gaps.any():
        i = int(order[1:][np.argmax(gaps)])
        return f"{h.robots[r[i]]}: steps of one robot must be consecutive, and step {k[i]} is not"
    return None


def foreign_robots(batch: HostSteps, hosts: Mapping[str, tuple[str, ...]]) -> str | None:
    """Why a host's batch carries robots that are not the host's in this run (``hosts``: the run's plan), or None.

    The key says which host sent it (the router lets only that host publish there, in
    secure mode); the plan says which robots that host runs.
    """
    theirs = set(hosts.get(batch.host, ()))
    if others := [r for r in batch.robots if r not in theirs]:
        return f"a batch of {batch.host!r} with {others[0]!r}, not a robot of that host"
    return None


def _start(s: Start, now: float) -> str | None:
    if not math.isfinite(s.t0) or abs(s.t0 - now) > START_WINDOW_S:
        return f"start time {s.t0!r} is not within {START_WINDOW_S:g} s of now ({now:.3f})"
    return None


def _report(r: Report, robots: tuple[str, ...]) -> str | None:
    if r.service not in robots or "injected" in r.data:
        return None  # other services' reports and fault confirmations are read field by field
    for name, kind in ROBOT_REPORT_FIELDS.items():
        value = r.data.get(name)
        if not isinstance(value, kind) or isinstance(value, bool):
            return f"report of {r.service!r}: {name}: expected {kind.__name__}, got {type(value).__name__}"
    residuals = r.data["residuals"]
    if not isinstance(residuals, int) or residuals < 0:
        return f"report of {r.service!r}: residuals: expected a count >= 0, got {residuals!r}"
    if not isinstance(r.data.get("crashed", False), bool):
        return f"report of {r.service!r}: crashed: expected a bool"
    return None


def stale_send(send_time: float, now: float, bounds: RunBounds) -> str | None:
    """Why a message stamped ``send_time`` and arriving at ``now`` was not sent during this run, or None.

    A stamp ``fresh_s`` after ``now`` is from the future; one ``fresh_s`` before the run's start
    (:class:`RunStart`; before the start is known, before ``now``) is from another run, or kept
    and sent again. Age on arrival is no test: a receiver that is seconds behind takes its own
    backlog. A message sent again during the run is refused by the order of its sender's steps.
    """
    if bounds.fresh_s is None:
        return None
    if not math.isfinite(send_time):
        return f"stamped {send_time!r}, not a time"
    if send_time > now + bounds.fresh_s:
        return f"stamped {send_time - now:.3f} s after it arrived (more than {bounds.fresh_s:g} s: from the future?)"
    t0 = bounds.start.t0
    if t0 is None and send_time < now - bounds.fresh_s:
        return (
            f"sent {now - send_time:.3f} s before it arrived, before the run started (more than {bounds.fresh_s:g} s)"
        )
    if t0 is not None and send_time < t0 - bounds.fresh_s:
        return f"stamped {t0 - send_time:.3f} s before the run started (more than {bounds.fresh_s:g} s: another run's?)"
    return None


def ahead_of_clock(k: int, now: float, t0: float, speed: float, te: float) -> str | None:
    """Why step ``k`` cannot have been sent yet at wall time ``now`` of a realtime run, or None."""
    due = (now - t0) * speed / te
    if k > due + AHEAD_STEPS:
        return f"step {k} is ahead of the fleet's clock (step {max(0.0, due):.0f})"
    return None


#: What a run summary must hold, with the types its readers (deploy, the CLI's text) rely on.
_SUMMARY = {
    "robots": list, "faults": list, "signature_table": dict, "events": list, "alarms": list,
    "isolated": list, "false_alarms": list, "detection_delay_s": dict, "complete": bool,
}  # fmt: skip


def _summary(s: Summary, robots: tuple[str, ...]) -> str | None:
    for name, kind in _SUMMARY.items():
        if not isinstance(s.data.get(name), kind):
            return f"summary: {name}: expected {kind.__name__}, got {type(s.data.get(name)).__name__}"
    if robots and tuple(s.data["robots"]) != robots:  # type: ignore[arg-type]
        return f"summary: robots: expected {list(robots)}, got {s.data['robots']!r}"
    return None


def _event(e: Event, robots: tuple[str, ...]) -> str | None:
    # No upper bound on t: a decision window opened near the end closes after it.
    if not math.isfinite(e.t) or e.t < 0.0:
        return f"event at t = {e.t!r}"
    if not math.isfinite(e.wall):
        return f"event with wall = {e.wall!r}"
    if e.onset is not None and not math.isfinite(e.onset):
        return f"event with onset = {e.onset!r}"
    if e.size and (len(e.size) != 3 or not all(math.isfinite(v) for v in e.size) or not e.size[1] <= e.size[2]):
        return f"event with size {list(e.size)!r}: expected a finite magnitude, low <= high"
    if robots:
        named = ([e.robot] if e.robot is not None else []) + list(e.candidates)
        strangers = sorted({r for r in named if r not in robots})
        if strangers:
            return f"event about {', '.join(strangers)}, not a robot of this fleet"
    return None


def problem(msg: Message, bounds: RunBounds, now: float, robots: tuple[str, ...] = ()) -> str | None:
    """What makes ``msg`` impossible in this run, or None if it is plausible.

    Parameters
    ----------
    msg : a decoded message (already checked against its key).
    bounds : the receiver's run.
    now : the receiver's wall clock (s since the epoch), for start times.
    robots : the fleet, for reports that must carry a robot's counts and events that name robots.
    """
    if isinstance(msg, Pose):
        return _pose(msg, bounds)
    if isinstance(msg, Steps):
        return _steps(msg, bounds)
    if isinstance(msg, HostSteps):
        return _host_steps(msg, bounds)
    if isinstance(msg, Start):
        return _start(msg, now)
    if isinstance(msg, Report):
        return _report(msg, robots)
    if isinstance(msg, Summary):
        return _summary(msg, robots)
    if isinstance(msg, Event):
        return _event(msg, robots)
    if isinstance(msg, Progress):
        return _step_place(msg.k, msg.t, bounds) or (
            f"progress with {msg.alarms} alarms and {msg.late} late ticks" if msg.alarms < 0 or msg.late < 0 else None
        )
    if isinstance(msg, Flush) and not 0 <= msg.k < bounds.steps:
        return f"a flush of step {msg.k}, outside the run (0 .. {bounds.steps - 1})"
    return None
