"""How ``fdi mc`` identifies the robots its verdicts isolate (``fdi.diagnoser.identify`` over the batch).

The judge (``fdi.experiments.judge``) decides each run's verdict once the run is over, and the
identifier needs the residuals from :data:`~fdi.diagnoser.identify.BACK_S` before the episode's
first alarm to a full window after it. Keeping every run's residuals for that long would cost
``runs x robots x steps x 6`` floats. Instead the runs whose verdict named a robot are stepped
again, alone (a run draws only from its own seed, so it follows the same trajectory to the bit),
each with the identifier's ring of residuals, and every asked robot is fitted once, at the
diagnoser's last fit: :data:`~fdi.diagnoser.identify.IDENTIFY_S` and 1 s after the first alarm
(or at the run's end).

:func:`label` names an answer as the campaign does (``kind:target``, ``unidentified``, ``none``), and
:func:`count` adds a run's answers to a :class:`~fdi.experiments.mc.BatchResult`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from fdi.agents.batch import Batch
from fdi.base.scenario import Scenario
from fdi.diagnoser.identify import IDENTIFY_S, Answer, Identifier
from fdi.diagnoser.thresholds import Thresholds

if TYPE_CHECKING:
    from fdi.experiments.mc import BatchResult

__all__ = ["Ask", "count", "identify_runs", "label"]

#: One robot to identify: (run of the shard, robot, step of the episode's first alarm).
Ask = tuple[int, str, int]


def identify_runs(
    scenario: Scenario, thresholds: Thresholds, seeds: tuple[int, ...], asks: set[Ask]
) -> dict[Ask, Answer]:
    """The identifier's answer for each of ``asks`` (runs of ``seeds``); none without the scenario's signatures."""
    identifier = Identifier.of(scenario, thresholds.signatures)
    if identifier is None or not asks:
        return {}
    runs = sorted({run for run, _, _ in asks})
    row = {run: j for j, run in enumerate(runs)}
    horizon = round((IDENTIFY_S + 1.0) / scenario.te)
    due: dict[int, list[Ask]] = {}
    for ask in asks:
        due.setdefault(min(ask[2] + horizon, scenario.steps - 1), []).append(ask)
    ids, span = scenario.ids, identifier.span
    buf = np.full((len(runs), len(ids), span, 6), np.nan)
    commands = np.full((len(runs), len(ids), span, 2), np.nan)
    steps = np.full((len(ids), span), -1, dtype=np.int64)
    batch = Batch(scenario, [seeds[run] for run in runs])
    answers: dict[Ask, Answer] = {}
    for k in range(max(due) + 1):
        out = batch.step()
        slot = k % span
        buf[:, :, slot, :2] = np.stack([out[r][1] for r in ids], axis=1)
        buf[:, :, slot, 2:] = np.stack([out[r][0] for r in ids], axis=1)
        commands[:, :, slot] = np.stack([robot.u for robot in batch.robots], axis=1)  # fleet order, as ids
        steps[:, slot] = k
        for ask in due.get(k, ()):
            run, robot, k_alarm = ask
            answers[ask] = identifier.reading(buf[row[run]], steps, commands[row[run]]).identify(robot, k_alarm, k)
    return answers


def label(answer: Answer | None) -> str:
    """``kind:target`` (``kind`` without a target), ``unidentified``, or ``none`` (never identified)."""
    if answer is None:
        return "none"
    if answer.kind is None:
        return "unidentified"
    return f"{answer.kind}:{answer.target}" if answer.target else answer.kind


def count(result: BatchResult, faults: tuple[Any, ...], said: dict[str, Answer | None]) -> None:
    """One run's identifications into ``result``: each faulty robot's against its fault (``none`` when it was not
    isolated), and each other isolated robot's (a false identification unless ``unidentified``)."""
    wanted = {f.robot: (f"{f.kind}:{f.target}", f.magnitude) for f in faults}
    for robot in sorted(set(wanted) | set(said)):
        want, magnitude = wanted.get(robot, ("none", 0.0))
        got = label(said.get(robot))
        row = result.identified.setdefault(want, {})
        row[got] = row.get(got, 0) + 1
        answer = said.get(robot)
        if got == want and answer is not None and answer.size is not None and magnitude:
            result.magnitude_errors.append(abs(answer.size[0] - magnitude) / abs(magnitude))
