"""The package layout: one import name, and dependencies that point one way.

Layers, bottom to top (a module may import its own layer and those below):

    0  fdi.errors                      the exception vocabulary
    1  fdi.protocol                    keys, messages, codec, links, transport
    2  fdi.base                        scenario model and loader, service shell, trace
    3  fdi.agents                      the robot core, the simulator, the robot process
    4  fdi.diagnoser                   detection, isolation, calibration, the diagnoser process
    5  fdi.recorder                    MCAP recordings
    6  fdi.deploy, fdi.foxglove_bridge fdi up and its tools; recordings and live runs for Foxglove
    7  fdi.experiments                 sweeps over many runs (they run fdi up as child processes)
    8  fdi.cli, fdi.plots, fdi         the command line and its figures
"""

from __future__ import annotations

import ast
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from .conftest import ROOT

LAYERS = (
    ("fdi.errors",),
    ("fdi.protocol",),
    ("fdi.base",),
    ("fdi.agents",),
    ("fdi.diagnoser",),
    ("fdi.recorder",),
    ("fdi.deploy", "fdi.foxglove_bridge"),
    ("fdi.experiments",),
    ("fdi.cli", "fdi.plots", "fdi"),
)
PACKAGES = ("agents", "base", "deploy", "diagnoser", "experiments", "foxglove_bridge", "protocol", "recorder")


def layer_of(module: str) -> int:
    best = None
    for i, names in enumerate(LAYERS):
        for name in names:
            if (module == name or module.startswith(name + ".")) and (best is None or len(name) > len(best[1])):
                best = (i, name)
    assert best is not None, f"{module} is in no layer"
    return best[0]


def modules() -> dict[str, Path]:
    """Every module of the fdi package, by its dotted name, from the files in the repository."""
    out = {"fdi": ROOT / "fdi" / "__init__.py"}
    for path in (ROOT / "fdi").glob("*.py"):
        out[f"fdi.{path.stem}"] = path
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).with_suffix("")
            name = ".".join(("fdi", *rel.parts))
            out[name.removesuffix(".__init__")] = path
    return out


def imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every absolute import in a file, wherever it is (lazy ones too)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def test_every_module_imports_only_its_layer_and_below() -> None:
    wrong = []
    for name, path in modules().items():
        own = layer_of(name)
        for line, target in imports(path):
            top = target.split(".")[0]
            if top in PACKAGES:
                wrong.append(f"{path.relative_to(ROOT)}:{line}: imports {target!r}, not fdi.{target}")
            elif top == "fdi" and layer_of(target) > own:
                wrong.append(
                    f"{path.relative_to(ROOT)}:{line}: {name} (layer {own}) imports {target} (layer {layer_of(target)})"
                )
    assert not wrong, "\n".join(wrong)


def test_the_layering_check_catches_an_upward_import(tmp_path: Path) -> None:
    # The check itself: a protocol module importing the CLI is reported.
    bad = tmp_path / "bad.py"
    bad.write_text("from fdi.cli import main\nimport agents.robot\n")
    found = imports(bad)
    assert found == [(1, "fdi.cli"), (2, "agents.robot")]
    assert layer_of("fdi.cli") > layer_of("fdi.protocol.codec")
    assert layer_of("fdi.diagnoser.process") == layer_of("fdi.diagnoser")


def test_fdi_links_each_package_in_the_repository() -> None:
    for pkg in PACKAGES:
        link = ROOT / "fdi" / pkg
        assert link.is_symlink() and link.resolve() == (ROOT / pkg).resolve(), f"fdi/{pkg} must link to ../{pkg}"


@pytest.mark.slow
def test_the_wheel_installs_one_top_level_package(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    (wheel,) = tmp_path.glob("fdi_fleet-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"fdi"}, sorted(top)
    # The linked packages are real files in the wheel, with the same content as in the repository.
    assert "fdi/agents/robot.py" in names and "fdi/protocol/codec.py" in names
    assert zipfile.ZipFile(wheel).read("fdi/agents/robot.py") == (ROOT / "agents" / "robot.py").read_bytes()
