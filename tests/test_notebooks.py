"""Every notebook runs top to bottom at a small size (so they never rot)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from helpers import SHORT

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))
# the tuning and falsification notebooks compile their own gradient programs in the kernel (≈ 1–2 min
# each on 2 cores), the Monte Carlo notebook its own sampler and runner programs (≈ 30 s; `uasnn
# montecarlo` itself runs in tests/test_montecarlo.py): slow
COMPILE_BOUND = ("tuning", "falsification", "monte_carlo")
EXECUTED = [pytest.param(p, marks=pytest.mark.slow) if any(k in p.name for k in COMPILE_BOUND) else p
            for p in NOTEBOOKS]


@pytest.mark.parametrize("path", EXECUTED, ids=lambda p: p.name)
def test_notebook_executes(path, monkeypatch):
    monkeypatch.setenv("UASNN_NB_DURATION", str(SHORT))  # the tests' horizon: compiled rollouts are shared
    monkeypatch.setenv("UASNN_NB_SMALL", "1")
    nb = nbformat.read(path, as_version=4)  # executed in memory: the committed outputs are left as they are
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]
    assert not errors


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_committed_executed(path):
    """The committed notebook shows its results: every code cell ran (in order) and a figure is there."""
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") for c in code), path.name
    assert [c.execution_count for c in code] == sorted(c.execution_count for c in code)
    outputs = [o for c in code for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any("image/png" in o.get("data", {}) for o in outputs), path.name
