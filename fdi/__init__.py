"""fdi: distributed fault detection and isolation for a fleet of unicycle robots.

The Python API, at the top of the package (``docs/api.md``)::

    import fdi
    scenario = fdi.load("paper")                     # a file, or a shipped scenario's name
    run = fdi.simulate(scenario, seed=1)             # one run in this process: arrays per robot
    fdi.diagnose(run).isolated                       # ['m']
    with fdi.up(scenario.without_faults()) as fleet: # a live deployment of real processes
        fleet.inject("s1", kind="offset", target="x", magnitude=0.3)

Every name is imported on first use, so ``import fdi`` stays cheap (the command
line's services start without numpy). Subpackages, bottom to top (each imports only
those below it): ``fdi.protocol``, ``fdi.base``, ``fdi.agents``, ``fdi.diagnoser``,
``fdi.recorder``, ``fdi.deploy``, ``fdi.experiments``; ``fdi.cli`` is the command line.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Each public name and the module it comes from.
_FROM = {
    "calibrate": "fdi.api",
    "campaign": "fdi.api",
    "compare": "fdi.api",
    "containment": "fdi.api",
    "diagnose": "fdi.api",
    "generate": "fdi.api",
    "isolability": "fdi.api",
    "load": "fdi.api",
    "margin": "fdi.api",
    "mc": "fdi.api",
    "read_recording": "fdi.api",
    "recorded_run": "fdi.api",
    "report": "fdi.api",
    "scenarios": "fdi.api",
    "simulate": "fdi.api",
    "sweep": "fdi.api",
    "up": "fdi.fleet",
    "Fleet": "fdi.fleet",
    "Diagnosis": "fdi.results",
    "Result": "fdi.results",
    "RobotRun": "fdi.results",
    "Run": "fdi.results",
    "Scenario": "fdi.base.scenario",
    "Thresholds": "fdi.diagnoser.thresholds",
    "Recording": "fdi.recorder.reader",
    "FdiError": "fdi.errors",
}

__all__ = [
    "Diagnosis",
    "FdiError",
    "Fleet",
    "Recording",
    "Result",
    "RobotRun",
    "Run",
    "Scenario",
    "Thresholds",
    "calibrate",
    "campaign",
    "compare",
    "containment",
    "diagnose",
    "generate",
    "isolability",
    "load",
    "margin",
    "mc",
    "read_recording",
    "recorded_run",
    "report",
    "scenarios",
    "simulate",
    "sweep",
    "up",
]

if TYPE_CHECKING:  # what type checkers and editors see; at run time each is imported on first use
    from fdi.api import (
        calibrate,
        campaign,
        compare,
        containment,
        diagnose,
        generate,
        isolability,
        load,
        margin,
        mc,
        read_recording,
        recorded_run,
        report,
        scenarios,
        simulate,
        sweep,
    )
    from fdi.base.scenario import Scenario
    from fdi.diagnoser.thresholds import Thresholds
    from fdi.errors import FdiError
    from fdi.fleet import Fleet, up
    from fdi.recorder.reader import Recording
    from fdi.results import Diagnosis, Result, RobotRun, Run


def __getattr__(name: str) -> Any:
    module = _FROM.get(name)
    if module is None:
        raise AttributeError(f"module 'fdi' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return [*globals(), *__all__]
