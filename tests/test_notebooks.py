"""Every notebook runs top to bottom at a small size (so they never rot)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from helpers import SHORT

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("UASNN_NB_DURATION", str(SHORT))  # the tests' horizon: compiled rollouts are shared
    monkeypatch.setenv("UASNN_NB_SMALL", "1")
    nb = nbformat.read(path, as_version=4)  # executed in memory: the committed outputs are left as they are
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors
