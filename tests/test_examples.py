"""The example notebook runs top to bottom, as a user would run it, and is stored without outputs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .helpers import ROOT

NOTEBOOK = ROOT / "examples" / "paper.ipynb"


def test_the_notebook_is_stored_without_outputs() -> None:
    nb = json.loads(NOTEBOOK.read_text())
    code = [c for c in nb["cells"] if c["cell_type"] == "code"]
    assert code and all(not c["outputs"] and c["execution_count"] is None for c in code)


@pytest.mark.slow
@pytest.mark.multiprocess
def test_the_notebook_runs_top_to_bottom(tmp_path: Path) -> None:
    nbformat = pytest.importorskip("nbformat", reason="the test extra installs nbformat")
    nbclient = pytest.importorskip("nbclient", reason="the test extra installs nbclient")
    pytest.importorskip("ipykernel", reason="the test extra installs ipykernel")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    # Any cell's error fails the run (CellExecutionError names the cell); the runs go under tmp_path.
    nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    results = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "execute_result"]
    texts = [r["data"]["text/plain"] for r in results]
    assert "(['m'], {'m': 0.0," in texts[1]  # the paper: isolated at m
    assert "'fault on s1': (['s1']" in texts[3] and "'s1, 100 ms on m->s1': (['s1']" in texts[3]
    assert "'kind': 'isolated'" in texts[-1] and "'robot': 's1'" in texts[-1]  # the live fleet
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert images  # the residuals were drawn
    assert (tmp_path / "runs").is_dir()  # the live run went where the notebook ran
