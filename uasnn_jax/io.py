"""Saving results in open formats, with the configuration that produced them."""

from __future__ import annotations

import datetime
import inspect
import json
import platform
import subprocess
from pathlib import Path

import jax
import numpy as np


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return _jsonable(np.asarray(x).tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_json(path, data):
    Path(path).write_text(json.dumps(_jsonable(data), indent=2, ensure_ascii=False) + "\n")


def pytree_to_dict(tree):
    """{'truth.mass': 240.0, …}: every leaf of a pytree by its path."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path).lstrip("."): _jsonable(np.asarray(leaf)) for path, leaf in flat}


def git_revision(cwd=None):
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=cwd, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, cwd=cwd, timeout=10)
        if rev.returncode == 0:
            return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


def run_metadata(command, **extra):
    """Package versions, git revision, machine and time of a run."""
    import jaxlib
    import matplotlib
    import optax

    import uasnn_jax

    return {
        "command": command,
        "time_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_revision": git_revision(Path(uasnn_jax.__file__).parent),
        "versions": {"uasnn_jax": uasnn_jax.__version__, "python": platform.python_version(),
                     "jax": jax.__version__, "jaxlib": jaxlib.__version__,
                     "numpy": np.__version__, "optax": optax.__version__, "matplotlib": matplotlib.__version__},
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "devices": [str(d) for d in jax.devices()], "x64": bool(jax.config.jax_enable_x64)},
        **extra,
    }


def signature_defaults(fn):
    return {k: _jsonable(v.default) for k, v in inspect.signature(fn).parameters.items()
            if v.default is not inspect.Parameter.empty}
