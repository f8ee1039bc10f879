"""Installed like a library: the wheel, in a fresh virtual environment, works from an empty folder.

The wheel is built from this checkout and installed (without its dependencies) into a
new virtual environment, which borrows this environment's site-packages for the
dependencies only: the ``fdi`` it imports is the wheel's, and nothing of the checkout
is on its path. Then, in an empty folder, as a new user would: ``fdi scenarios``,
``fdi sim paper``, ``fdi generate star 5`` and ``fdi up`` on the generated file.
"""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from .helpers import ROOT

pytestmark = [pytest.mark.slow, pytest.mark.multiprocess]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel of this checkout."""
    wheels = tmp_path_factory.mktemp("wheels")
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(wheels), str(ROOT)],
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert built.returncode == 0, built.stderr[-2000:]
    (path,) = wheels.glob("fdi_fleet-*.whl")
    return path


def test_the_wheel_installs_one_top_level_package_with_its_scenarios(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert top == {"fdi"}, sorted(top)
    # The linked packages are real files in the wheel, with the same content as in the repository.
    assert "fdi/agents/robot.py" in names and "fdi/protocol/codec.py" in names and "fdi/cli/up.py" in names
    assert zipfile.ZipFile(wheel).read("fdi/agents/robot.py") == (ROOT / "agents" / "robot.py").read_bytes()
    shipped = {n.removeprefix("fdi/scenarios/") for n in names if n.startswith("fdi/scenarios/")}
    assert shipped == {p.name for p in (ROOT / "scenarios").glob("*.toml")}
    assert "fdi/py.typed" in names


@pytest.fixture(scope="module")
def installed(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``bin/`` of a fresh virtual environment with the wheel of this checkout installed."""
    run = subprocess.run
    venv = tmp_path_factory.mktemp("install") / "venv"
    made = run([sys.executable, "-m", "venv", "--without-pip", str(venv)], capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    python = venv / "bin" / "python"
    got = run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps", "--quiet", str(wheel)],
              capture_output=True, text=True, timeout=600)  # fmt: skip
    assert got.returncode == 0, got.stderr[-2000:]
    # The dependencies come from this environment (a path, not a site dir: its editable fdi is not seen).
    purelib = Path(run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                       capture_output=True, text=True, check=True).stdout.strip())  # fmt: skip
    ours = [sysconfig.get_paths()["purelib"], *site.getsitepackages()]
    (purelib / "dependencies.pth").write_text("\n".join(dict.fromkeys(ours)) + "\n")
    return venv / "bin"


def _fdi(bin_dir: Path, cwd: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    proc = subprocess.run([str(bin_dir / "fdi"), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout, start_new_session=True)  # fmt: skip
    assert proc.returncode == 0, f"fdi {' '.join(args)}: exit {proc.returncode}\n{proc.stderr[-3000:]}"
    return proc


def test_the_wheel_runs_the_paper_and_a_generated_fleet_from_an_empty_folder(installed: Path, tmp_path: Path) -> None:
    where = subprocess.run([str(installed / "python"), "-c", "import fdi; print(fdi.__file__)"], cwd=tmp_path,
                           capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert str(installed.parent) in where and str(ROOT) not in where  # the wheel's fdi, not the checkout's
    api = "import fdi; r = fdi.simulate(fdi.load('paper'), seed=1); print(fdi.diagnose(r).isolated)"
    printed = subprocess.run([str(installed / "python"), "-c", api], cwd=tmp_path, capture_output=True, text=True,
                             timeout=120, check=True).stdout  # fmt: skip
    assert printed.strip() == "['m']"
    listed = _fdi(installed, tmp_path, "scenarios").stdout
    assert "paper" in listed and "star" in listed and "3 robots" in listed
    sim = _fdi(installed, tmp_path, "sim", "paper").stdout
    assert "result: isolated m (injected on m)" in sim
    _fdi(installed, tmp_path, "generate", "star", "5", "-o", "s5.toml")
    out = _fdi(installed, tmp_path, "up", "s5.toml", "--speed", "4", "--json", "--no-plots").stdout
    summary = json.loads(out)
    assert summary["complete"] and summary["isolated"] == ["m"] and len(summary["robots"]) == 5
    assert Path(tmp_path, summary["run_dir"]).resolve().is_relative_to(tmp_path.resolve())  # under the folder
    # An experiment and the benchmark run installed too, and write where they are asked to.
    mc = json.loads(_fdi(installed, tmp_path, "mc", "paper", "--runs", "8", "--json").stdout)
    assert mc["runs"] == 8 and mc["scenario"] == "paper"
    _fdi(installed, tmp_path, "bench", "--quick", "--only", "step_us", "-o", "bench.json")
    assert json.loads((tmp_path / "bench.json").read_text())["step_us"]["baseline"] > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bench.json", "runs", "s5.toml"]


USER_SCRIPT = '''
"""A user's script: what mypy --strict must accept of the installed package."""
from pathlib import Path

import fdi
from fdi import Diagnosis, Run, Scenario


def delays(name: str, seed: int) -> dict[str, float | None]:
    scenario: Scenario = fdi.load(name).replace({"faults[0].robot": "s1"}, duration=20.0)
    run: Run = fdi.simulate(scenario, seed=seed)
    diagnosis: Diagnosis = fdi.diagnose(run)
    return diagnosis.detection_delay_s


def isolated_live(scenario: Scenario) -> list[str]:
    with fdi.up(scenario.without_faults(), speed=4.0) as fleet:
        fleet.inject("s1", kind="offset", target="x", magnitude=0.3)
        return [str(e["robot"]) for e in fleet.events(timeout=60.0) if e["kind"] == "isolated"]


print(delays("paper", 1), fdi.mc(fdi.load("paper"), runs=4).to_dict()["runs"], Path("."))
'''


def test_a_users_script_passes_mypy_strict_against_the_installed_package(installed: Path, tmp_path: Path) -> None:
    script = tmp_path / "mine.py"
    script.write_text(USER_SCRIPT)
    proc = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--no-incremental", "--python-executable",
         str(installed / "python"), str(script)],
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-1000:]
    # And the check has teeth: a wrong use of the API is an error.
    script.write_text(USER_SCRIPT.replace("seed=seed", 'seed="one"'))
    proc = subprocess.run(
        [sys.executable, "-m", "mypy", "--strict", "--no-incremental", "--python-executable",
         str(installed / "python"), str(script)],
        cwd=tmp_path, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 1 and 'Argument "seed" to "simulate" has incompatible type "str"' in proc.stdout
