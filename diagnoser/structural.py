"""The fleet's structural model in the Fault Diagnosis Toolbox, and what it can isolate beside fdi's residuals.

``fdi isolability --model`` builds the model of a scenario's fleet as a ``VarStruc``
:class:`faultdiagnosistoolbox.DiagnosisModel` (Frisk, Krysander and Jung; the
``analysis`` extra) and sets its single-fault isolability matrix beside the one
fdi's residuals achieve. Per robot ``r``:

- unknowns ``x_r, y_r, th_r, v_r`` and their derivatives ``dx_r, dy_r, dth_r, dv_r``;
- faults ``fx_r, fy_r`` (position sensors) and ``fa_r, fw_r`` (actuators);
- known ``zx_r, zy_r`` (measurements) and ``u_w_r, u_a_r`` (commands);
- relations ``dx(v, th)``, ``dy(v, th)``, ``dth(u_w, fw)``, ``dv(u_a, fa)``,
  ``zx(x, fx)``, ``zy(y, fy)`` and a differential constraint per derivative;
- the coupling: each follower's two commands are a function of its own estimate,
  which the filter makes from known signals (``zx_r, zy_r`` and the commands), and of
  each in-neighbour ``j``'s state: its true ``x_j, y_j, th_j, v_j`` under ``sensed``
  coupling, its published estimate (from ``zx_j, zy_j``) under ``communicated``.

A relation among known signals alone (the leader's commands; every command under
communicated coupling) constrains no unknown and is left out.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from itertools import combinations
from types import ModuleType
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from fdi.base.scenario import Scenario
from fdi.diagnoser.isolability import patterns
from fdi.errors import ScenarioError, UserError

__all__ = [
    "INSTALL",
    "MODELLED_UP_TO",
    "Comparison",
    "compare",
    "fault_names",
    "fdi_matrix",
    "format_comparison",
    "structural_model",
]

Matrix = NDArray[np.bool_]
#: How to get the toolbox.
INSTALL: Final = "pip install 'fdi-fleet[analysis]'"
#: The largest fleet modelled: the toolbox decomposes the whole model once per fault, and the time grows
#: about as N^3.6 (measured on 2 cores: 1 s at 30 robots, 6 s at 50, 9 s at 55, 12 s at 60).
MODELLED_UP_TO: Final = 50
#: Each robot's faults, in order: the name's suffix (``s1.x``), the toolbox's variable, fdi's kind.
FAULTS: Final = (("x", "fx", "sensor"), ("y", "fy", "sensor"), ("a", "fa", "actuator"), ("omega", "fw", "actuator"))
STATES: Final = ("x", "y", "th", "v")


def require(what: str) -> ModuleType:
    """The toolbox, imported; or a :class:`UserError`: ``what`` needs the analysis extra, and how to get it."""
    try:
        return importlib.import_module("faultdiagnosistoolbox")
    except ImportError:
        raise UserError(f"{what} needs the analysis extra: {INSTALL}") from None


def fault_names(scenario: Scenario) -> tuple[str, ...]:
    """Every single fault, robot by robot in fleet order: ``r.x``, ``r.y``, ``r.a``, ``r.omega``."""
    return tuple(f"{r}.{suffix}" for r in scenario.ids for suffix, _, _ in FAULTS)


def _check_size(scenario: Scenario) -> None:
    n = len(scenario.ids)
    if n > MODELLED_UP_TO:
        raise ScenarioError(
            f"{scenario.source}: robots: the structural model's isolability analysis grows about as N^3.6 "
            f"(6 s at 50 robots, 12 s at 60); it takes fleets of up to {MODELLED_UP_TO} robots, this one has {n}"
        )


def _definition(scenario: Scenario, fdt: ModuleType, commands_known: bool) -> dict[str, Any]:
    """The ``VarStruc`` definition of the fleet (the module docstring's model)."""
    x: list[str] = []
    f: list[str] = []
    z: list[str] = []
    rels: list[Any] = []
    for i, r in enumerate(scenario.ids):
        state = [f"{s}_{r}" for s in STATES]
        commands = [f"u_w_{r}", f"u_a_{r}"]
        x += state + [f"d{s}_{r}" for s in STATES]
        f += [f"{var}_{r}" for _, var, _ in FAULTS]
        z += [f"zx_{r}", f"zy_{r}"]
        (z if commands_known else x).extend(commands)
        rels += [
            [f"dx_{r}", f"v_{r}", f"th_{r}"],
            [f"dy_{r}", f"v_{r}", f"th_{r}"],
            [f"dth_{r}", f"u_w_{r}", f"fw_{r}"],
            [f"dv_{r}", f"u_a_{r}", f"fa_{r}"],
            [f"zx_{r}", f"x_{r}", f"fx_{r}"],
            [f"zy_{r}", f"y_{r}", f"fy_{r}"],
        ]
        rels += [fdt.DiffConstraint(f"d{s}_{r}", f"{s}_{r}") for s in STATES]
        seen: list[str] = []
        for j in scenario.inputs[i]:
            q = scenario.ids[j]
            seen += [f"{s}_{q}" for s in STATES] if scenario.coupling == "sensed" else [f"zx_{q}", f"zy_{q}"]
        if (scenario.coupling == "sensed" and seen) or not commands_known:
            rels += [[u, f"zx_{r}", f"zy_{r}", *seen] for u in commands]
    return {"type": "VarStruc", "x": x, "f": f, "z": z, "rels": rels}


def structural_model(scenario: Scenario, commands_known: bool = True) -> Any:
    """The fleet's structural model, a ``faultdiagnosistoolbox.DiagnosisModel``.

    Parameters
    ----------
    scenario : its robots, graph (``inputs``) and ``coupling`` are modelled.
    commands_known : whether the diagnoser knows every robot's commands ``u_w, u_a``
        (they are unknowns of the model otherwise, and the leader's commands get a
        relation to its measurements too).

    Raises
    ------
    ScenarioError
        A fleet of more than :data:`MODELLED_UP_TO` robots.
    UserError
        The toolbox is not installed (the ``analysis`` extra).
    """
    _check_size(scenario)
    fdt = require("the structural model")
    return fdt.DiagnosisModel(_definition(scenario, fdt, commands_known), name=scenario.name)


def fdi_matrix(scenario: Scenario) -> Matrix:
    """Which single faults fdi's residuals cannot tell apart, in :func:`fault_names` order and the toolbox's
    convention (``[i, j]`` True: fault ``i`` cannot be isolated from fault ``j``).

    Notes
    -----
    fdi isolates a robot, not a kind of fault: a sensor and an actuator fault of one
    robot move its innovation and its reference residual alike at first (only their
    responses over time differ), so no two faults of a robot are told apart. Across
    robots, two faults are told apart when their patterns over the residual families
    differ (:func:`fdi.diagnoser.isolability.patterns`): always, but for the actuator
    faults of robots on one cycle, which reach the same robots.
    """
    pattern = patterns(scenario.ids, scenario.adjacency, scenario.coupling)
    keys = [(r, f"{kind} {r}") for r in scenario.ids for _, _, kind in FAULTS]
    n = len(keys)
    out = np.zeros((n, n), dtype=np.bool_)
    for i, (r, p) in enumerate(keys):
        for j, (q, k) in enumerate(keys):
            out[i, j] = r == q or pattern[p] == pattern[k]
    return out


@dataclass(frozen=True, slots=True, eq=False)
class Comparison:
    """The model's single-fault isolability beside fdi's, over the same faults.

    Both matrices follow the toolbox's ``IsolabilityAnalysis()`` as its code computes it
    (its docstring says the opposite): ``[i, j]`` True when fault ``i`` *cannot* be
    isolated from fault ``j``, so the diagonal is True and a fully isolable model's
    matrix is the identity.
    """

    scenario: str
    coupling: str
    #: Every single fault (:func:`fault_names`), the rows and columns of both matrices.
    faults: tuple[str, ...]
    #: The structural model's, from ``IsolabilityAnalysis()`` (mixed causality).
    model: Matrix
    #: fdi's residuals' (:func:`fdi_matrix`).
    fdi: Matrix
    #: The faults the model cannot detect (``DetectabilityAnalysis()``), in :attr:`faults` order.
    undetectable: tuple[str, ...]

    def separated(self, matrix: Matrix) -> list[tuple[str, str]]:
        """The pairs of faults ``matrix`` tells apart both ways, in :attr:`faults` order."""
        return [(self.faults[i], self.faults[j]) for i, j in combinations(range(len(self.faults)), 2)
                if not matrix[i, j] and not matrix[j, i]]  # fmt: skip

    @property
    def only_model(self) -> list[tuple[str, str]]:
        """The pairs the model separates and fdi's residuals do not."""
        fdi = set(self.separated(self.fdi))
        return [pair for pair in self.separated(self.model) if pair not in fdi]

    def as_dict(self) -> dict[str, object]:
        return {
            "faults": list(self.faults),
            "convention": "[i][j] = 1: fault i cannot be isolated from fault j",
            "model": self.model.astype(int).tolist(),
            "fdi": self.fdi.astype(int).tolist(),
            "undetectable": list(self.undetectable),
            "pairs": len(self.faults) * (len(self.faults) - 1) // 2,
            "model_separates": len(self.separated(self.model)),
            "fdi_separates": len(self.separated(self.fdi)),
            "only_model": [list(pair) for pair in self.only_model],
        }


def compare(scenario: Scenario, commands_known: bool = True) -> Comparison:
    """The structural model's isolability matrix (:func:`structural_model`) beside fdi's (:func:`fdi_matrix`).

    Raises
    ------
    ScenarioError, UserError
        As :func:`structural_model`.
    """
    model = structural_model(scenario, commands_known)
    variables = [f"{var}_{r}" for r in scenario.ids for _, var, _ in FAULTS]  # fault_names' order
    order = [list(model.f).index(v) for v in variables]
    im = np.asarray(model.IsolabilityAnalysis(), dtype=np.bool_)[np.ix_(order, order)]
    _, undetectable = model.DetectabilityAnalysis()
    names = fault_names(scenario)
    missed = tuple(name for name, v in zip(names, variables, strict=True) if v in undetectable)
    return Comparison(scenario.name, scenario.coupling, names, im, fdi_matrix(scenario), missed)


def _table(faults: tuple[str, ...], matrix: Matrix) -> list[str]:
    """``matrix`` with the faults as row labels and each robot's four faults as its columns (``1`` and ``.``)."""
    width = max(len(f) for f in faults)
    robots = list(dict.fromkeys(f.rsplit(".", 1)[0] for f in faults))
    cell = max(7, *(len(r) for r in robots))
    lines = [" " * width + "  " + "  ".join(r.ljust(cell) for r in robots).rstrip(),
             " " * width + "  " + "  ".join("x y a w".ljust(cell) for _ in robots).rstrip()]  # fmt: skip
    for i, fault in enumerate(faults):
        groups = (" ".join("1" if matrix[i, j] else "." for j in range(k, k + 4)) for k in range(0, len(faults), 4))
        lines.append(fault.ljust(width) + "  " + "  ".join(g.ljust(cell) for g in groups).rstrip())
    return lines


def format_comparison(c: Comparison) -> str:
    """What ``fdi isolability --model`` prints: both matrices, the pairs only the model separates, their count."""
    n = len(c.faults)
    detectable = n - len(c.undetectable)
    lines = [f"{c.scenario}: {n // 4} robots, {c.coupling} coupling; {n} single faults, {detectable} detectable "
             f"by the structural model" + (f" (not: {', '.join(c.undetectable)})" if c.undetectable else ""),
             "1: the row's fault cannot be isolated from the column's; columns: each robot's x, y, a, w (omega)",
             "", "the structural model (faultdiagnosistoolbox):", *_table(c.faults, c.model),
             "", "fdi's residuals (a robot's sensor and actuator faults fire them alike):", *_table(c.faults, c.fdi),
             ""]  # fmt: skip
    only = c.only_model
    lines += [f"{a} vs {b}: the model separates them, fdi's residuals do not" for a, b in only]
    pairs = n * (n - 1) // 2
    lines.append(f"{len(only)} pairs only the model separates; of {pairs} pairs the model separates "
                 f"{len(c.separated(c.model))}, fdi's residuals {len(c.separated(c.fdi))}")  # fmt: skip
    return "\n".join(lines)
