"""The notebooks under notebooks/ run top to bottom (fast mode) and are stored clean.

Each notebook is executed with nbclient in a fresh kernel, with ``EHA_FAST=1`` (cases cut
to 0.2 s) and this checkout first on the kernel's ``PYTHONPATH`` (so it runs the code
under test, not an installed copy). Any cell error fails the test. No time is asserted
(the machine may be loaded); a generous per-cell timeout only guards against a hang.
"""

from __future__ import annotations

import os
from pathlib import Path

import nbclient  # the test extra installs nbformat, nbclient and ipykernel
import nbformat
import pytest

REPO = Path(__file__).resolve().parent.parent
NOTEBOOK_DIR = REPO / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
#: Per-cell hang guard [s], not a performance limit.
CELL_TIMEOUT = 900


def test_the_notebooks_are_there():
    names = {p.name for p in NOTEBOOKS}
    assert {"01_model_and_decomposition.ipynb", "02_verification.ipynb", "03_simulation.ipynb"} <= names
    readme = (NOTEBOOK_DIR / "README.md").read_text(encoding="utf-8")
    for n in names:
        assert n in readme, f"notebooks/README.md does not list {n}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_is_stored_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for cell in nb.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, \
                f"{path.name}: clear the outputs before committing"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs_in_fast_mode(path, monkeypatch):
    monkeypatch.setenv("EHA_FAST", "1")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=CELL_TIMEOUT, kernel_name="python3",
                                     resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()  # raises CellExecutionError naming the cell on any error
    if path.name.startswith("03"):
        text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
        assert "FAST mode" in text
