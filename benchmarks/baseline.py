"""The baseline of ``benchmarks/throughput.py``: the package as shipped at commit ``BASELINE``.

``baseline_path()`` extracts that commit's ``uasnn_jax`` from this repository's git history into
a temporary folder (``git archive``) and returns the folder to put first on ``sys.path``. No copy
of the old code is kept in the tree; the commit is the record.
"""

from __future__ import annotations

import subprocess
import tarfile
import tempfile
from functools import lru_cache
from pathlib import Path

BASELINE = "06799de"  # the last commit before issue 9/10 (structure-of-arrays batch, one CPU device)
ROOT = Path(__file__).parent.parent


@lru_cache(maxsize=1)
def baseline_path() -> Path:
    folder = Path(tempfile.mkdtemp(prefix=f"uasnn-baseline-{BASELINE}-"))
    archive = folder / "baseline.tar"
    subprocess.run(["git", "archive", "--format=tar", "-o", str(archive), BASELINE, "uasnn_jax"], cwd=ROOT, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(folder, filter="data")
    archive.unlink()
    return folder
