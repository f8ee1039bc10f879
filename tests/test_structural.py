"""``fdi isolability --model``: the fleet's structural model in the Fault Diagnosis Toolbox, beside fdi's residuals.

The toolbox is the ``analysis`` extra; without it the module is skipped.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fdi.base.loader import load
from fdi.cli import main as cli_main
from fdi.diagnoser.isolability import analyse, format_analysis
from fdi.diagnoser.structural import compare, structural_model
from fdi.errors import UserError

from .helpers import PAPER

fdt = pytest.importorskip(
    "faultdiagnosistoolbox", reason="the analysis extra is not installed: pip install 'fdi-fleet[analysis]'"
)

#: The toolbox's fault variables, by the kind fdi names them with (``fx_s1`` is ``s1.x``).
KINDS = {"fx": "x", "fy": "y", "fa": "a", "fw": "omega"}
NEEDS_EXTRA = "fdi: error: --model needs the analysis extra: pip install 'fdi-fleet[analysis]'\n"


@pytest.fixture(scope="module")
def fleets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The paper's chain, a 4-star, a 5-ring and one robot alone, as scenario files."""
    folder = tmp_path_factory.mktemp("fleets")
    paths = {"paper": PAPER}
    for topology, n in (("star", 4), ("ring", 5), ("chain", 1)):
        path = folder / f"{topology}{n}.toml"
        assert cli_main(["generate", topology, str(n), "-o", str(path)]) == 0
        paths[f"{topology}{n}"] = path
    return paths


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``fdi ARGS`` in this process: its exit code, stdout and stderr."""
    capsys.readouterr()
    code = cli_main(list(args))
    got = capsys.readouterr()
    return code, got.out, got.err


def toolbox_matrix(path: Path) -> tuple[list[str], np.ndarray]:
    """The toolbox's own answer on the model the module builds: its fault names (``s1.x``) and matrix."""
    model = structural_model(load(path))
    names = [f"{var.split('_', 1)[1]}.{KINDS[var.split('_', 1)[0]]}" for var in model.f]
    return names, np.asarray(model.IsolabilityAnalysis(), dtype=int)


def printed_table(text: str, title: str, faults: list[str]) -> dict[str, list[int]]:
    """The ``1``/``.`` rows of the table under ``title``, by fault."""
    lines = text.splitlines()
    start = lines.index(title) + 3  # the title, the robots, the kinds
    rows: dict[str, list[int]] = {}
    for line in lines[start : start + len(faults)]:
        label, cells = line.split(maxsplit=1)
        rows[label] = [1 if c == "1" else 0 for c in cells if c in "1."]
    assert list(rows) == faults
    return rows


@pytest.mark.parametrize("fleet", ["paper", "star4", "ring5"])
def test_what_the_command_prints_is_the_toolbox_s_answer_on_the_model(
    fleet: str, fleets: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    names, im = toolbox_matrix(fleets[fleet])
    direct = {(a, b): int(im[i, j]) for i, a in enumerate(names) for j, b in enumerate(names)}
    code, out, _ = run(capsys, "isolability", str(fleets[fleet]), "--model", "--json")
    assert code == 0
    got: dict[str, Any] = json.loads(out)["model"]
    faults = got["faults"]
    assert sorted(faults) == sorted(names) and len(faults) == 4 * len(load(fleets[fleet]).ids)
    assert {(a, b): got["model"][i][j] for i, a in enumerate(faults) for j, b in enumerate(faults)} == direct
    assert got["undetectable"] == structural_model(load(fleets[fleet])).DetectabilityAnalysis()[1] == []
    # The text's table is the same matrix.
    code, text, _ = run(capsys, "isolability", str(fleets[fleet]), "--model")
    assert code == 0
    rows = printed_table(text, "the structural model (faultdiagnosistoolbox):", faults)
    assert rows == {a: [direct[a, b] for b in faults] for a in faults}
    fdi_rows = printed_table(text, "fdi's residuals (a robot's sensor and actuator faults fire them alike):", faults)
    assert fdi_rows == {a: got["fdi"][i] for i, a in enumerate(faults)}


def test_one_robot_alone_isolates_its_four_faults(fleets: dict[str, Path]) -> None:
    # DESIGN.md section 13: the model separates sensor from actuator; fdi's residuals do not.
    c = compare(load(fleets["chain1"]))
    assert c.faults == ("m.x", "m.y", "m.a", "m.omega")
    assert (c.model == np.eye(4, dtype=bool)).all() and c.undetectable == ()
    assert c.fdi.all() and len(c.only_model) == 6
    names, im = toolbox_matrix(fleets["chain1"])
    assert names == ["m.x", "m.y", "m.a", "m.omega"]
    assert (im == np.eye(4, dtype=int)).all()


def test_on_the_paper_chain_only_the_model_separates_the_faults_of_one_robot(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code, out, _ = run(capsys, "isolability", "paper", "--model")
    assert code == 0
    named = {line.split(":")[0] for line in out.splitlines() if line.endswith("the model separates them, fdi's "
                                                                            "residuals do not")}  # fmt: skip
    kinds = ("x", "y", "a", "omega")
    within = {f"{r}.{a} vs {r}.{b}" for r in ("m", "s1", "s2") for i, a in enumerate(kinds) for b in kinds[i + 1 :]}
    assert named == within and len(within) == 18
    assert out.splitlines()[-1] == (
        "18 pairs only the model separates; of 66 pairs the model separates 66, fdi's residuals 48"
    )
    # DESIGN.md section 13: all 66 pairs whether the diagnoser knows the commands or not.
    unknown = compare(load(PAPER), commands_known=False)
    assert (unknown.model == np.eye(12, dtype=bool)).all()


def test_fdi_does_not_separate_the_actuator_faults_of_a_ring_s_robots(fleets: dict[str, Path]) -> None:
    ring = compare(load(fleets["ring5"]))
    only = set(ring.only_model)
    assert ("m.a", "r1.a") in only and ("r1.omega", "r4.a") in only and ("m.x", "r1.x") not in only
    assert len(only) == 5 * 6 + 10 * 4  # every pair within a robot, and the actuators' across robots
    star = compare(load(fleets["star4"]))
    assert {a.split(".")[0] for pair in star.only_model for a in pair} == set(load(fleets["star4"]).ids)
    assert all(a.split(".")[0] == b.split(".")[0] for a, b in star.only_model)  # across robots fdi separates all


def test_without_the_toolbox_model_is_refused_and_the_plain_analysis_still_runs(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "faultdiagnosistoolbox", None)  # import fails as if not installed
    assert run(capsys, "isolability", "paper", "--model") == (2, "", NEEDS_EXTRA)
    with pytest.raises(UserError, match=r"needs the analysis extra: pip install 'fdi-fleet\[analysis\]'"):
        structural_model(load(PAPER))
    code, out, _ = run(capsys, "isolability", "paper")
    paper = load(PAPER)
    assert code == 0 and out == format_analysis(paper, analyse(paper.ids, paper.adjacency, paper.coupling)) + "\n"


def test_a_fleet_past_the_limit_is_refused_naming_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "chain51.toml"
    assert cli_main(["generate", "chain", "51", "-o", str(path)]) == 0
    code, out, err = run(capsys, "isolability", str(path), "--model")
    assert code == 2 and out == ""
    assert err.startswith("fdi: error: ") and "it takes fleets of up to 50 robots, this one has 51" in err


def test_the_help_teaches_the_flag(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        cli_main(["isolability", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert done.value.code == 0
    assert "--model" in help_text and "Fault Diagnosis Toolbox" in help_text
    assert "Needs the analysis extra: pip install 'fdi-fleet[analysis]'" in help_text
