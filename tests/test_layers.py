"""The package layout: one import name, and dependencies that point one way.

Layers, bottom to top (a module may import its own layer and those below):

    0  fdi.errors                      the exception vocabulary
    1  fdi.protocol                    keys, messages, codec, links, transport
    2  fdi.base                        scenario model and loader, service shell, trace
    3  fdi.agents, fdi.plants          the robot core, the simulator, the robot process, and the bodies they
                                       step or drive (the unicycle, a robot on ROS 2)
    4  fdi.diagnoser                   detection, isolation, calibration, the diagnoser process
    5  fdi.recorder                    MCAP recordings
    6  fdi.deploy, fdi.foxglove_bridge fdi up and its tools; recordings and live runs for Foxglove and ROS 2
       fdi.ros2
    7  fdi.experiments, fdi.bench      sweeps over many runs, benchmarks (they run fdi up as child processes)
    8  fdi.cli, fdi.api, fdi.results,  the command line, the Python API and its results, the figures
       fdi.plots, fdi
"""

from __future__ import annotations

import ast
from pathlib import Path

from .helpers import ROOT

LAYERS = (
    ("fdi.errors",),
    ("fdi.protocol",),
    ("fdi.base",),
    ("fdi.agents", "fdi.plants"),
    ("fdi.diagnoser",),
    ("fdi.recorder",),
    ("fdi.deploy", "fdi.foxglove_bridge", "fdi.ros2"),
    ("fdi.experiments", "fdi.bench"),
    ("fdi.cli", "fdi.api", "fdi.results", "fdi.plots", "fdi"),
)
PACKAGES = (
    "agents", "base", "bench", "deploy", "diagnoser", "experiments", "foxglove_bridge", "plants", "protocol",
    "recorder", "ros2",
)  # fmt: skip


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
    for path in (ROOT / "fdi" / "cli").glob("*.py"):
        out[f"fdi.cli.{path.stem}".removesuffix(".__init__")] = path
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


def test_the_architecture_page_draws_the_same_layers() -> None:
    import re

    text = (ROOT / "docs" / "architecture.md").read_text()
    block = text.split("## Layers", 1)[1].split("```")[1]
    named: dict[str, int] = {}
    layer = None
    for line in block.splitlines():
        if m := re.match(r"\s*(\d)\s{2,}", line):
            layer = int(m.group(1))
        if layer is None:
            continue
        left = line[:35]  # the first column names the folders and modules of the layer
        for token in re.findall(r"([a-z_][a-z0-9_]*/(?:[a-z0-9_]+/)?(?:[a-z0-9_]+\.py)?)", left):
            name = "fdi." + token.removeprefix("fdi/").removesuffix("/").removesuffix(".py").replace("/", ".")
            named[name.removesuffix(".")] = layer
    assert {"fdi.cli", "fdi.api", "fdi.deploy", "fdi.protocol", "fdi.bench", "fdi.errors"} <= set(named), named
    for name, layer in named.items():
        assert layer_of(name) == layer, (
            f"docs/architecture.md puts {name} in layer {layer}, the test in {layer_of(name)}"
        )
    for names in LAYERS:
        for name in names:
            if name != "fdi":
                assert name in named, f"{name} is missing from docs/architecture.md's layers"


#: The most lines a module of the package may have: one that grows past it is doing two jobs.
MAX_LINES = 500


def test_no_module_is_longer_than_a_reader_can_hold() -> None:
    long = {name: n for name, path in modules().items() if (n := len(path.read_text().splitlines())) > MAX_LINES}
    assert not long, f"split these by job (at most {MAX_LINES} lines): {long}"


def test_no_test_module_imports_another() -> None:
    """Shared test code lives in tests/helpers.py and tests/conftest.py; a test module is nobody's library."""
    tests = {p.stem for p in (ROOT / "tests").glob("test_*.py")}
    for path in (ROOT / "tests").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                name = (node.module or "").removeprefix("tests.")
                assert name not in tests, f"{path.name} imports {node.module}"
            elif isinstance(node, ast.Import):
                assert not any(a.name.removeprefix("tests.") in tests for a in node.names), path.name
