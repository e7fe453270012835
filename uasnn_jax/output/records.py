"""Records: results in open formats with the configuration that produced them, written
atomically; gains and sampler-spec files read back.

Every command writes its outputs into a temporary folder beside the target and renames it into
place only when all files are written (``result_folder``); an existing non-empty result folder is
replaced only with ``force``. ``prepare_output`` checks the location before any compute starts and
claims it: one run at a time writes a folder (a lock file beside it), so two concurrent runs into one
``--out`` cannot both report success.
"""

from __future__ import annotations

import atexit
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
from ..control.laws import LAWS, law_name
from ..runtime import interrupt_requested
from ..sim.sampling import SamplerSpec
from ..sim.validation import check_gains

GAINS_FORMAT = "uasnn_jax.gains"
GAINS_VERSION = 1
GAIN_NAMES = Gains.parameter_names()  # TSPPC's: a file without "controller"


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
    """Check before any compute that ``target`` can receive a result folder, and claim it for this
    process: refuse an existing non-empty folder without ``force`` (saying what is there), a path under
    a file, a parent that cannot be written, and a folder another live run has claimed
    (``claim_output``). Returns the target as a Path."""
    target = Path(target)
    for parent in [target, *target.parents]:
        if parent.exists() and not parent.is_dir():
            raise ValueError(f"--out {target}: {parent} is a file, not a folder")
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=parent, prefix=f".{target.name}.probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"--out {target}: cannot write in {parent} ({exc.strerror or exc})") from None
    ours = target.resolve() in _claims  # claimed and checked earlier: what is there now is this run's own
    claim_output(target)
    if not ours and not force and target.exists() and any(target.iterdir()):
        release_output(target)
        raise ValueError(f"--out {target}: the folder already holds results ({_describe(target)}); pass --force "
                         f"to replace them, or choose another --out (move the folder away to keep it)")
    return target


# --- one run per output folder ------------------------------------------------------------------
_claims: dict = {}  # resolved target -> its lock file, for the folders this process has claimed


def _lock_path(target: Path) -> Path:
    return target.parent / f".{target.name}.lock"


def _lock_owner(lock: Path):
    """(pid, host) written in a lock file, or None when it cannot be read."""
    try:
        pid, host = lock.read_text().split()[:2]
        return int(pid), host
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def claim_output(target):
    """Make this process the only run writing ``target``: create ``.NAME.lock`` beside it exclusively
    (O_EXCL), holding this process's id and host. A lock whose process on this host is gone is taken
    over; a live one (or one from another host) is refused with one line. Released by
    ``release_output`` (``result_folder`` does it when the folder is in place, the CLI when a command
    ends)."""
    target = Path(target)
    key = target.resolve()
    if key in _claims:
        return
    lock = _lock_path(target)
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = _lock_owner(lock)
            if owner is not None and owner[1] == platform.node() and not _alive(owner[0]):
                with contextlib.suppress(OSError):
                    os.unlink(lock)  # a run that died without releasing it
                continue
            who = f"process {owner[0]} on {owner[1]}" if owner else "another run"
            raise ValueError(f"--out {target}: {who} is writing this folder ({lock} exists); wait for it to end "
                             "or choose another --out") from None
        with os.fdopen(fd, "w") as fh:
            fh.write(f"{os.getpid()} {platform.node()}\n")
        _claims[key] = lock
        return
    raise ValueError(f"--out {target}: could not claim {lock}")


def release_output(target=None):
    """Give up the claim on ``target`` (every claim of this process when None)."""
    keys = list(_claims) if target is None else [Path(target).resolve()]
    for key in keys:
        lock = _claims.pop(key, None)
        owner = None if lock is None else _lock_owner(lock)
        if owner is not None and owner[0] == os.getpid():
            with contextlib.suppress(OSError):
                os.unlink(lock)


atexit.register(release_output)


def _honour_umask(folder: Path):
    """A result folder (made by ``mkdtemp``, which gives 0700) gets the permissions a plain ``mkdir``
    would give it under this process's umask."""
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(folder, 0o777 & ~mask)


@contextlib.contextmanager
def result_folder(target, force=False):
    """Yield a temporary folder beside ``target``; when the block ends without error, the folder
    replaces ``target`` in one rename (the old one is removed only then). On any error or
    interruption the temporary folder is removed and ``target`` is left as it was. The folder is
    claimed for this process (``prepare_output``) until it is in place."""
    target = prepare_output(target, force)
    try:
        tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.tmp-"))
        try:
            yield tmp
            if interrupt_requested():  # an interrupt that native code swallowed: the results may be partial
                raise KeyboardInterrupt
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        _honour_umask(tmp)
        old = None
        if target.exists():
            old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.old-"))
            os.rmdir(old)
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        release_output(target)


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
def gains_record(gains, envelope=None, **provenance) -> dict:
    """The content of a gains file: format, version, the law (``LAWS``: "tsppc" for TSPPC/PPC's Gains),
    its per-axis parameters and static options, an optional tuned envelope (k, t_f) and where the gains
    came from."""
    options = {f.name: getattr(gains, f.name) for f in dataclasses.fields(gains) if f.metadata.get("static")}
    return {"format": GAINS_FORMAT, "version": GAINS_VERSION, "controller": law_name(gains),
            "gains": {k: np.asarray(getattr(gains, k)).tolist() for k in gains.parameter_names()},
            **({"options": options} if options else {}),
            "envelope": None if envelope is None else {k: np.asarray(v).tolist() for k, v in envelope.items()},
            "provenance": jsonable(provenance)}


def _read_json(path, what):
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} {path}: not a text file (not UTF-8)") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{what} {path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    except RecursionError:
        raise ValueError(f"{what} {path}: nested too deeply to be a {what}") from None


RECORD_KEYS = frozenset({"format", "version", "controller", "gains", "options", "envelope", "provenance"})
LEGACY_KEYS = frozenset(GAIN_NAMES) | {"envelope_k", "envelope_tf"}


def _numbers(path, name, value):
    """A gain or envelope entry: one number or 6 (one per axis), real numbers only (not true, not "0.5")."""
    items = value if isinstance(value, list) else [value]
    if not items or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in items):
        raise ValueError(f"gains file {path}: {name} must be a number or a list of 6 numbers, got {value!r}"[:300])
    arr = np.asarray(items, dtype=float)
    if arr.shape not in ((1,), (6,)):
        raise ValueError(f"gains file {path}: {name} has {arr.size} numbers, expected 6 (one per axis)")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"gains file {path}: {name} must be finite, got {value!r}")
    return np.broadcast_to(arr, (6,))


def _envelope_of(path, env):
    """The tuned envelope of a gains file: None, or {"k": 6 numbers > 0, "tf": 6 numbers > 0}."""
    if env is None:
        return None
    if not isinstance(env, dict) or set(env) != {"k", "tf"}:
        raise ValueError(f"gains file {path}: envelope must be null or {{\"k\": [...], \"tf\": [...]}} (the k and "
                         f"t_f of (5), 6 each), got {env!r}"[:300])
    out = {name: _numbers(path, f"envelope.{name}", env[name]) for name in ("k", "tf")}
    for name, arr in out.items():
        if np.any(arr <= 0):
            raise ValueError(f"gains file {path}: envelope.{name} must be > 0, got {arr.tolist()}")
    return out


def check_static_conditions(gains, where):
    """(26)'s conditions that do not depend on the trajectory: κ₁'s static part λ_min(P K₂) − ½ λ_max(P)²
    > 0 and κ₃ = λ_min(K₃) − ½ λ_max(K₄)² − ½ > 0 (docs/model.md §7)."""
    from ..control.lyapunov import kappa1_static, kappa3

    for name, value, text in (("kappa1_static", float(kappa1_static(gains)), "λ_min(P K₂) − ½ λ_max(P)² > 0"),
                              ("kappa3", float(kappa3(gains)), "λ_min(K₃) − ½ λ_max(K₄)² − ½ > 0")):
        if not value > 0:
            raise ValueError(f"{where}: the gains break (26): {text} fails ({name} = {value:.4g}); pass "
                             "--allow-unstable-gains to fly them deliberately")


def _law_of(path, data):
    """The law class and static options of a gains file ("controller" absent: TSPPC's Gains)."""
    name = data.get("controller", "tsppc")
    if name not in LAWS:
        raise ValueError(f"gains file {path}: controller must be one of {sorted(LAWS)}, got {name!r}"[:300])
    cls = LAWS[name]
    allowed = {f.name: f.default for f in dataclasses.fields(cls) if f.metadata.get("static")}
    options = data.get("options", {})
    if not isinstance(options, dict) or set(options) - set(allowed):
        raise ValueError(f"gains file {path}: options must be an object of {sorted(allowed)} for controller "
                         f"{name!r}, got {options!r}"[:300])
    for key, value in options.items():
        if type(value) is not type(allowed[key]):
            raise ValueError(f"gains file {path}: options.{key} must be a {type(allowed[key]).__name__}, got {value!r}")
    return cls, options


def load_gains(path, dtype=None, allow_unstable=False):
    """(Gains, record) from a gains file (the ``tuned_gains.json`` that ``uasnn tune`` writes), one
    schema validated strictly: no unknown keys, real numbers where numbers are expected, an envelope
    that is null or 6 positive k and t_f, gains valid as any gains and, unless ``allow_unstable``,
    satisfying (26)'s static conditions. The envelope is in ``record["envelope"]`` (or None)."""
    import jax.numpy as jnp

    data = _read_json(path, "gains file")
    if not isinstance(data, dict):
        raise ValueError(f"gains file {path}: expected a JSON object")
    if data.get("format") == GAINS_FORMAT:
        if data.get("version") != GAINS_VERSION:
            raise ValueError(f"gains file {path}: version {data.get('version')!r}, this code reads {GAINS_VERSION}")
        unknown = sorted(set(data) - RECORD_KEYS)
        values, env = data.get("gains"), data.get("envelope")
    else:  # the flat layout written before the format had a version: {lam: [...], …}
        unknown = sorted(set(data) - LEGACY_KEYS)
        values = {k: data[k] for k in GAIN_NAMES if k in data}
        env = {"k": data["envelope_k"], "tf": data["envelope_tf"]} if "envelope_k" in data else None
    if unknown:
        raise ValueError(f"gains file {path}: unknown keys {unknown} (a gains file holds "
                         f"{sorted(RECORD_KEYS)})")
    cls, options = _law_of(path, data)
    names = cls.parameter_names()
    if not isinstance(values, dict):
        raise ValueError(f"gains file {path}: gains must be an object of {list(names)}")
    missing, extra = [k for k in names if k not in values], sorted(set(values) - set(names))
    if missing or extra:
        raise ValueError(f"gains file {path}: " + (f"missing gains {missing}" if missing else f"unknown gains {extra}")
                         + f" (expected exactly {list(names)})")
    dtype = dtype or jnp.result_type(float)
    gains = cls(**{k: jnp.asarray(_numbers(path, f"gains.{k}", values[k]), dtype) for k in names}, **options)
    envelope = _envelope_of(path, env)
    try:
        check_gains(gains)
    except ValueError as exc:
        raise ValueError(f"gains file {path}: {exc}") from None
    if not allow_unstable and cls is Gains:
        check_static_conditions(gains, f"gains file {path}")
    record = dict(data) if data.get("format") == GAINS_FORMAT else {"format": "legacy", "gains": values,
                                                                    "provenance": {}}
    record["envelope"] = None if envelope is None else {k: v.tolist() for k, v in envelope.items()}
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


def load_scenario_file(path, index=None):
    """(SamplerSpec, draw, the record) of a scenario file: a JSON object with ``spec`` (SamplerSpec fields)
    and either ``draw`` (one draw of ``sim.draw_parameters``: every key it makes, nothing else) or
    ``counterexamples`` (a list of records with a ``draw`` each, as ``uasnn falsify`` writes; ``index``
    picks one, required when there are several). Everything is checked before any compute."""
    import jax
    import numpy as np

    from ..sim.sampling import draw_parameters

    path = Path(path)
    data = _read_json(path, "scenario file")
    if not isinstance(data, dict) or "spec" not in data or not ({"draw", "counterexamples"} & set(data)):
        raise ValueError(f"scenario file {path}: expected an object with 'spec' and 'draw' (one scenario) or "
                         "'counterexamples' (uasnn falsify's counterexamples.json)")
    if not isinstance(data["spec"], dict):
        raise ValueError(f"scenario file {path}: 'spec' must be an object of SamplerSpec fields")
    try:
        spec = SamplerSpec.from_dict(data["spec"], where=f"scenario file {path}: spec")
    except TypeError as exc:
        raise ValueError(f"scenario file {path}: spec: {exc}") from None
    if "draw" in data:
        if index is not None:
            raise ValueError(f"--index: {path} holds one scenario ('draw'); drop --index")
        record = data
    else:
        found = data["counterexamples"]
        if not isinstance(found, list) or not found:
            raise ValueError(f"scenario file {path}: 'counterexamples' is empty: nothing to replay")
        if index is None and len(found) > 1:
            raise ValueError(f"--index: {path} holds {len(found)} counterexamples; pick one with --index 0 … "
                             f"{len(found) - 1}")
        index = 0 if index is None else index
        if not 0 <= index < len(found):
            raise ValueError(f"--index: must be in [0, {len(found)}) for {path}, got {index}")
        record = found[index]
        if not isinstance(record, dict) or "draw" not in record:
            raise ValueError(f"scenario file {path}: counterexample {index} has no 'draw'")
    draw = record["draw"]
    shapes = jax.eval_shape(lambda: draw_parameters(jax.random.PRNGKey(0), 1, spec))
    if not isinstance(draw, dict) or set(draw) != set(shapes):
        got = set(draw) if isinstance(draw, dict) else set()
        raise ValueError(f"scenario file {path}: the draw's keys differ from the sampler's: missing "
                         f"{sorted(set(shapes) - got)}, unknown {sorted(got - set(shapes))}")
    out = {}
    for key, like in shapes.items():
        try:
            value = np.asarray(draw[key], dtype=like.dtype)
        except (TypeError, ValueError):
            value = None
        if value is None or value.shape != like.shape[1:] or not np.all(np.isfinite(value)):
            raise ValueError(f"scenario file {path}: draw['{key}'] must be finite numbers of shape "
                             f"{like.shape[1:]}, got {draw[key]!r}")
        out[key] = value
    return spec, out, record
