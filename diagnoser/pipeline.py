"""The one diagnose pipeline: residuals as the diagnoser receives them, diagnosed, summarised.

``fdi sim`` (the simulator's residuals), ``fdi diagnose`` (a recording's) and the
benchmarks call :func:`diagnose`; the diagnoser process feeds the same core one
message at a time and closes with the same :func:`~fdi.diagnoser.summary.summarize`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Any

from fdi.agents.robot import StepOutput
from fdi.base.fault import Fault
from fdi.base.scenario import Scenario
from fdi.diagnoser.calibration import with_glr_if_needed
from fdi.diagnoser.decision import Diagnoser
from fdi.diagnoser.identify import Identifier
from fdi.diagnoser.recovery import Recovery, command_of
from fdi.diagnoser.signatures import SignatureTable
from fdi.diagnoser.summary import run_fields, summarize
from fdi.diagnoser.thresholds import Thresholds
from fdi.protocol.links import DIAGNOSER, LinkModel
from fdi.protocol.messages import Command, Residual

__all__ = ["Online", "diagnose", "diagnoser_feed", "diagnoser_of"]


def diagnoser_feed(scenario: Scenario, residuals: Iterable[Residual], seed: int | None = None) -> list[Residual]:
    """The residuals as the diagnoser receives them over its robot -> diagnoser links.

    Loss is drawn per message in each robot's step order, exactly as the
    diagnoser process draws it on arrival. Delay and jitter only change when a
    message arrives, which a watermark-ordered diagnosis does not see.
    """
    arrives = _arrival(scenario, scenario.seed if seed is None else seed)
    return [m for m in residuals if arrives(m)]


def _arrival(scenario: Scenario, seed: int) -> Callable[[Residual], bool]:
    """Whether each residual, taken in step order, survives its robot -> diagnoser link's loss."""
    links = {r: LinkModel(scenario.link(r, DIAGNOSER), seed, r, DIAGNOSER) for r in scenario.ids}
    return lambda m: links[m.robot].extra_delay(m.t) is not None


def diagnose(
    scenario: Scenario,
    residuals: Iterable[Residual],
    thresholds: Thresholds,
    faults: tuple[Fault, ...] | None = None,
) -> tuple[Diagnoser, dict[str, Any]]:
    """Diagnose a finished stream of residuals (in step order) against the run's ground truth.

    Parameters
    ----------
    scenario : the run (its graph, links, diagnoser settings, seed).
    residuals : every residual the robots sent, in step then fleet order.
    thresholds : the calibrated bands.
    faults : the injected ground truth (default: the scenario's own faults).

    Returns
    -------
    (Diagnoser, dict)
        The diagnoser after the run, and the summary (``fdi sim --json``'s schema).
    """
    d = diagnoser_of(scenario, thresholds)
    for msg in diagnoser_feed(scenario, residuals):
        d.push(msg)
    d.finish()
    truth = scenario.faults if faults is None else faults
    return d, summarize(d.table, truth, d.events, d.alarm_onsets) | run_fields(scenario)


def diagnoser_of(scenario: Scenario, thresholds: Thresholds) -> Diagnoser:
    """The offline diagnoser of ``scenario``: its signature table, identification, and recovery if enabled."""
    table = SignatureTable.from_inputs(scenario.ids, scenario.inputs)
    identifier = Identifier.of(scenario, thresholds.signatures)
    recovery = Recovery() if scenario.recovery else None
    return Diagnoser(table, thresholds, scenario.diagnoser, identifier=identifier, recovery=recovery)


class Online:
    """A diagnoser stepped with the simulator (``fdi sim`` with recovery): each step's residuals as they arrive
    over the robot -> diagnoser links, the recovery's commands back (``simulate``'s ``on_step``).

    It pushes exactly what :func:`diagnose` pushes, in the same order, so the run's diagnosis after the fact
    has the same events, ``recovered`` ones too.
    """

    def __init__(self, scenario: Scenario, thresholds: Thresholds) -> None:
        #: The thresholds it judges by: ``thresholds``, with the ``glr`` models made if the detector needs them.
        self.thresholds = with_glr_if_needed(thresholds, scenario)
        self.diagnoser = diagnoser_of(scenario, self.thresholds)
        self._arrives = _arrival(scenario, scenario.seed)

    def __call__(self, k: int, outputs: Mapping[str, StepOutput]) -> list[Command]:
        commands = []
        for out in outputs.values():
            if not self._arrives(out.residual):
                continue
            for event in self.diagnoser.push(out.residual):
                if (cmd := command_of(event)) is not None:
                    commands.append(cmd)
        return commands
