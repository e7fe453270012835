"""Records: results in open formats with the configuration that produced them, written
atomically; gains and sampler-spec files read back.

Every command writes its outputs into a temporary folder beside the target and renames it into
place only when all files are written (``result_folder``); an existing non-empty result folder is
replaced only with ``force``. ``prepare_output`` checks the location before any compute starts.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime
import inspect
import json
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import jax
import numpy as np

from ..control.gains import Gains
from ..runtime import interrupt_requested
from ..sim.sampling import SamplerSpec
from ..sim.validation import check_gains

GAINS_FORMAT = "uasnn_jax.gains"
GAINS_VERSION = 1
GAIN_NAMES = tuple(f.name for f in dataclasses.fields(Gains))


def jsonable(x):
    """Plain JSON values: arrays → lists, numpy scalars → Python, NaN/inf → None, dataclasses → dicts."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.ndarray, jax.Array)):
        return jsonable(np.asarray(x).tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if np.isfinite(x) else None
    return x


def dumps(data) -> str:
    return json.dumps(jsonable(data), indent=2, ensure_ascii=False) + "\n"


def write_text_atomic(path, text):
    """Write a file through a temporary file in the same folder and a rename (never half-written)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_json(path, data):
    write_text_atomic(path, dumps(data))


def write_npz_atomic(path, **arrays):
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def pytree_to_dict(tree):
    """{'truth.mass': 240.0, …}: every leaf of a pytree by its path."""
    flat = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(path).lstrip("."): jsonable(np.asarray(leaf)) for path, leaf in flat}


# --- result folders ---------------------------------------------------------------------------
def _describe(folder: Path) -> str:
    names = sorted(p.name for p in folder.iterdir())
    return f"{len(names)} entries: {', '.join(names[:6])}{' …' if len(names) > 6 else ''}"


def prepare_output(target, force=False) -> Path:
    """Check before any compute that ``target`` can receive a result folder: refuse an existing
    non-empty folder without ``force`` (saying what is there), a path under a file, and a parent
    that cannot be written. Returns the target as a Path."""
    target = Path(target)
    for parent in [target, *target.parents]:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"--out {target}: {parent} is a file, not a folder")
    if target.exists() and any(target.iterdir()) and not force:
        raise ValueError(f"--out {target}: the folder already holds results ({_describe(target)}); pass --force "
                         f"to replace them, or choose another --out (move the folder away to keep it)")
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=parent, prefix=f".{target.name}.probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"--out {target}: cannot write in {parent} ({exc.strerror or exc})") from None
    return target


@contextlib.contextmanager
def result_folder(target, force=False):
    """Yield a temporary folder beside ``target``; when the block ends without error, the folder
    replaces ``target`` in one rename (the old one is removed only then). On any error or
    interruption the temporary folder is removed and ``target`` is left as it was."""
    target = prepare_output(target, force)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.tmp-"))
    try:
        yield tmp
        if interrupt_requested():  # an interrupt that native code swallowed: the results may be partial
            raise KeyboardInterrupt
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if target.exists():
        old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old-"))
        os.rmdir(old)
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


# --- provenance -------------------------------------------------------------------------------
# what a run writes: results/ being written must not mark the source tree dirty
PROVENANCE_PATHS = (":(top)", ":(top,exclude)results")


def git_revision(cwd=None):
    """The checked-out commit, with ``+dirty`` when the source tree differs from it: a change to a
    tracked file or an untracked file that git does not ignore, anywhere but results/ (what runs
    write). "unknown" outside a git checkout."""
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=cwd, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=normal", "--",
                                *PROVENANCE_PATHS], capture_output=True, text=True, cwd=cwd, timeout=10)
        if rev.returncode == 0 and dirty.returncode == 0:
            return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    return "unknown"


def with_provenance(markdown: str, metadata: dict) -> str:
    """``markdown`` with a line after its title saying which source revision produced it, and whether
    that tree had uncommitted changes (``git_revision``'s ``+dirty``)."""
    rev = str(metadata.get("git_revision", "unknown"))
    if rev == "unknown":
        line = "Source: not a git checkout (revision unknown)."
    elif rev.endswith("+dirty"):
        line = (f"Source: revision `{rev.removesuffix('+dirty')[:12]}` **with uncommitted changes** (the revision "
                "alone does not reproduce it).")
    else:
        line = f"Source: revision `{rev[:12]}`."
    title, _, rest = markdown.partition("\n")
    return f"{title}\n\n{line}\n{rest}"


def run_metadata(command, **extra):
    """Package versions, git revision, machine, XLA settings and time of a run."""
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
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpu_count": os.cpu_count(),
                    "devices": [str(d) for d in jax.devices()], "x64": bool(jax.config.jax_enable_x64),
                    "xla_flags": os.environ.get("XLA_FLAGS", ""),
                    "compilation_cache": jax.config.jax_compilation_cache_dir},
        **extra,
    }


def signature_defaults(fn):
    return {k: jsonable(v.default) for k, v in inspect.signature(fn).parameters.items()
            if v.default is not inspect.Parameter.empty}


# --- gains files ------------------------------------------------------------------------------
def gains_record(gains: Gains, envelope=None, **provenance) -> dict:
    """The content of a gains file: format, version, the six per-axis gains, an optional tuned
    envelope (k, t_f) and where the gains came from."""
    return {"format": GAINS_FORMAT, "version": GAINS_VERSION,
            "gains": {k: np.asarray(getattr(gains, k)).tolist() for k in GAIN_NAMES},
            "envelope": None if envelope is None else {k: np.asarray(v).tolist() for k, v in envelope.items()},
            "provenance": jsonable(provenance)}


def _read_json(path, what):
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot read ({exc.strerror or exc})") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} {path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None


def load_gains(path, dtype=None):
    """(Gains, record) from a gains file (the ``tuned_gains.json`` that ``uasnn tune`` writes),
    validated like any gains. The envelope of a record is in ``record["envelope"]`` (or None)."""
    import jax.numpy as jnp

    data = _read_json(path, "gains file")
    if not isinstance(data, dict):
        raise ValueError(f"gains file {path}: expected a JSON object")
    if data.get("format") == GAINS_FORMAT:
        if data.get("version") != GAINS_VERSION:
            raise ValueError(f"gains file {path}: version {data.get('version')!r}, this code reads {GAINS_VERSION}")
        values, record = data.get("gains"), data
    else:  # the flat layout written before the format had a version: {lam: [...], …}
        values = {k: data[k] for k in GAIN_NAMES if k in data}
        env = {"k": data["envelope_k"], "tf": data["envelope_tf"]} if "envelope_k" in data else None
        record = {"format": "legacy", "gains": values, "envelope": env, "provenance": {}}
    missing = [k for k in GAIN_NAMES if not isinstance(values, dict) or k not in values]
    if missing:
        raise ValueError(f"gains file {path}: missing gains {missing} (expected {list(GAIN_NAMES)})")
    dtype = dtype or jnp.result_type(float)
    arrays = {}
    for k in GAIN_NAMES:
        try:
            arr = np.asarray(values[k], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"gains file {path}: gains.{k} is not a list of numbers") from None
        if arr.shape not in ((), (6,)):
            raise ValueError(f"gains file {path}: gains.{k} has shape {arr.shape}, expected 6 numbers (one per axis)")
        arrays[k] = jnp.broadcast_to(jnp.asarray(arr, dtype), (6,))
    gains = Gains(**arrays)
    try:
        check_gains(gains)
    except ValueError as exc:
        raise ValueError(f"gains file {path}: {exc}") from None
    return gains, record


def save_gains(path, gains: Gains, envelope=None, **provenance):
    write_json(path, gains_record(gains, envelope, **provenance))


# --- sampler spec files -----------------------------------------------------------------------
def load_spec(path) -> SamplerSpec:
    """A SamplerSpec from a JSON or TOML file (fields by name; unknown ones are refused)."""
    path = Path(path)
    if path.suffix.lower() == ".toml":
        import tomllib

        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise ValueError(f"spec file {path}: cannot read ({exc.strerror or exc})") from None
        except tomllib.TOMLDecodeError as exc:
            raise ValueError(f"spec file {path}: not valid TOML ({exc})") from None
    else:
        data = _read_json(path, "spec file")
    if not isinstance(data, dict):
        raise ValueError(f"spec file {path}: expected a table/object of SamplerSpec fields")
    data = data.get("spec", data)
    try:
        return SamplerSpec.from_dict(data, where=f"spec file {path}")
    except TypeError as exc:
        raise ValueError(f"spec file {path}: {exc}") from None
