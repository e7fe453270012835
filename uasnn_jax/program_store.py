"""Programs traced once per source tree: ``stored_jit``, a ``jax.jit`` whose concrete calls in a fresh
process skip tracing and lowering.

A fresh process pays three things for each program it runs: tracing the Python into a jaxpr,
lowering the jaxpr to StableHLO, and compiling that. JAX's persistent compilation cache serves only
the last: its key is a hash of the lowered module, so every process traces and lowers first, which
for the closed loop is much of what a warm ``uasnn simulate`` waits for (results/backend_measurements.json,
"program_store"). The program store keeps the lowered module itself, serialised by ``jax.export``, under
a key of everything the module can depend on:

- this package's source (a digest of every ``.py`` file in it) and, for a function defined outside
  it, its own file, so an edited tree never loads a program of another;
- the versions of Python, jax, jaxlib and numpy, the platform, the device count, and the JAX options
  a trace reads (``jax_enable_x64``, ``jax_default_matmul_precision``);
- the function, its static arguments, and the structure, shapes, dtypes and weak types of the array
  arguments.

A process that finds its entry deserialises it and compiles it, which the compilation cache then
serves. Calls inside a trace (``jit``, ``vmap``, ``grad`` of a caller) and calls while no store is
configured go to the plain ``jax.jit`` program, as does any program ``jax.export`` refuses. A
program split over the devices of a mesh (``shard_map``) is called under that mesh
(``jax.set_mesh``; where this jax has none, it runs the plain jit). Both paths run the same
StableHLO, so their results are equal bit for bit (a test checks it).

``StoredJit.prepare`` compiles a program in a background thread while the caller does something
else (``sim.rollout.simulate`` checks its step size meanwhile, which compiles a program of its own);
the call then runs the prepared program.

``runtime.configure_compilation_cache`` configures the store in a folder inside the compilation
cache's (deleting it at any time is safe); ``UASNN_COMPILATION_CACHE=off`` turns both off.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import inspect
import os
import pickle
import sys
import tempfile
import threading
from pathlib import Path

import jax
import numpy as np

from ._pytree import is_concrete

FORMAT = 1  # bumped when an entry's layout changes
_SET_MESH = getattr(jax, "set_mesh", None)  # the mesh a split program is called under (newer jax)
_folder: Path | None = None
_source_digest: str | None = None


def use_folder(path) -> Path | None:
    """Keep stored programs in ``path`` (None: keep none). Returns the folder in use."""
    global _folder
    _folder = None if path is None else Path(path)
    return _folder


def folder() -> Path | None:
    """The folder in use, or None when no store is configured."""
    return _folder


def source_digest() -> str:
    """SHA-256 over the relative path and bytes of every ``.py`` file of this package."""
    global _source_digest
    if _source_digest is None:
        root = Path(__file__).parent
        h = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
        _source_digest = h.hexdigest()
    return _source_digest


def _outside_source_digest(fun) -> str | None:
    """SHA-256 of the file defining ``fun`` when it lies outside this package ("" inside it: the
    package's digest covers it); None where there is no such file (a notebook cell's function, say),
    whose programs are then never stored."""
    try:
        path = Path(inspect.getsourcefile(fun)).resolve()
        if Path(__file__).parent.resolve() in path.parents:
            return ""
        return hashlib.sha256(path.read_bytes()).hexdigest()
    except (TypeError, OSError):
        return None


def _environment() -> tuple:
    import jaxlib

    return (FORMAT, source_digest(), sys.version_info[:2], jax.__version__, jaxlib.__version__, np.__version__,
            jax.default_backend(), jax.device_count(), bool(jax.config.jax_enable_x64),
            str(jax.config.jax_default_matmul_precision))


@dataclasses.dataclass(frozen=True)
class _Route:
    """Where a call goes: its in-process key, flat arguments and tree (key None: the plain jit), and the
    mesh its program is split over (None: one device)."""

    key: tuple | None
    leaves: list | None
    in_tree: object
    mesh: object


class StoredJit:
    """``jax.jit(fun, static_argnames=..., compiler_options=...)`` whose concrete calls go through the
    store. Static arguments are passed by keyword; ``mesh_of(**static)`` names the mesh a program is
    split over (None, or no ``mesh_of``: one device)."""

    def __init__(self, fun, *, static_argnames=(), compiler_options=None, mesh_of=None):
        self.fun = fun
        self.static_argnames = tuple(static_argnames)
        self.compiler_options = compiler_options
        self.plain = jax.jit(fun, static_argnames=self.static_argnames, compiler_options=compiler_options)
        self._mesh_of = mesh_of
        self._programs = {}  # in-process key -> the jitted call of a deserialised program (or None: not storable)
        self._pending = {}  # in-process key -> the thread compiling its program (``prepare``)
        self.name = f"{fun.__module__}.{fun.__qualname__}"
        self._own_source = _outside_source_digest(fun)

    def __call__(self, *args, **static):
        route = self._route(args, static)
        pending = self._pending.pop(route.key, None)  # never None's: the plain jit is not prepared
        if pending is not None:
            pending.join()  # its compiled program is in this process's caches now
        return self._run(route, args, static, lower_only=False)

    def prepare(self, *args, **static) -> None:
        """Trace and lower the program of these (concrete) arguments here, then compile it in a
        background thread and return; the next call with arguments of the same shapes waits for it,
        then runs the compiled program. A caller that checks its inputs eagerly (``sim.rollout.simulate``:
        the start linearisation, a program of its own) thereby traces its check while XLA compiles the
        rollout outside Python's lock, and compiles the check beside it on a second core. A
        preparation that fails leaves the call to compile (and raise) as it would have. Only stored
        programs are prepared."""
        route = self._route(args, static)
        if route.key is None or route.key in self._pending or route.key in self._programs:
            return  # not stored, being prepared, or already run in this process
        try:
            lowered = self._run(route, args, static, lower_only=True)
        except Exception:  # noqa: BLE001 (the call itself meets and raises whatever this was)
            return

        def compile_ahead():
            try:
                lowered.compile()
            except Exception:  # noqa: BLE001 (as above)
                pass

        thread = threading.Thread(target=compile_ahead, name=f"compile {self.name}", daemon=True)
        self._pending[route.key] = thread
        thread.start()

    def _route(self, args, static) -> _Route:
        unknown = set(static) - set(self.static_argnames)
        if unknown:
            raise TypeError(f"{self.name}: pass only the static arguments {self.static_argnames} by keyword, "
                            f"got {sorted(unknown)}")
        mesh = self._mesh_of(**static) if self._mesh_of is not None else None
        if _folder is None or not is_concrete(args) or (mesh is not None and _SET_MESH is None):
            return _Route(None, None, None, mesh)  # the plain jit
        leaves, in_tree = jax.tree_util.tree_flatten(args)
        statics = tuple(sorted(static.items()))
        return _Route((in_tree, tuple(str(jax.typeof(x)) for x in leaves), statics), leaves, in_tree, mesh)

    def _run(self, route, args, static, lower_only):
        """Call (or only trace and lower) the stored program of ``route``, loaded or exported on first use,
        under the mesh it was split over; the plain jit where there is none."""
        program = None
        if route.key is not None:
            program = self._programs.get(route.key, ...)
            if program is ...:
                program = self._programs[route.key] = self._load_or_export(route.leaves, route.in_tree, route.key,
                                                                           static)
        if program is None:
            return self.plain.lower(*args, **static) if lower_only else self.plain(*args, **static)
        call, out_tree = program
        with _SET_MESH(route.mesh) if route.mesh is not None else contextlib.nullcontext():
            if lower_only:
                return call.lower(*route.leaves)
            return jax.tree_util.tree_unflatten(out_tree, call(*route.leaves))

    def _cache_size(self) -> int:
        """Programs this process holds, stored or plain (for tests that a new input does not retrace)."""
        return len([p for p in self._programs.values() if p is not None]) + self.plain._cache_size()

    def _entry_path(self, key) -> Path | None:
        if self._own_source is None:
            return None
        try:
            in_tree, avals, statics = key
            statics = tuple((k, _describe(v)) for k, v in statics)
            blob = pickle.dumps((_environment(), self._own_source, self.name, (in_tree, avals, statics)),
                                protocol=5)
        except Exception:  # a static argument that does not pickle: not storable
            return None
        return _folder / f"{hashlib.sha256(blob).hexdigest()}.program"

    def _load_or_export(self, leaves, in_tree, key, static):
        path = self._entry_path(key)
        if path is None:
            return None
        try:
            exported, out_tree = pickle.loads(path.read_bytes())
            exported = jax.export.deserialize(exported)
        except Exception:  # absent, partly written by a killed process, or of a jax that changed format
            try:
                exported, out_tree = self._export(leaves, in_tree, static)
                entry = pickle.dumps((exported.serialize(), out_tree), protocol=5)
            except Exception:  # a program jax.export cannot hold (a host callback, say): the plain jit
                return None
            _write_atomically(path, entry)
        call = jax.jit(exported.call, compiler_options=self.compiler_options)
        return call, out_tree

    def _export(self, leaves, in_tree, static):
        out_tree = []

        def flat(*leaves):
            out = self.fun(*jax.tree_util.tree_unflatten(in_tree, leaves), **static)
            flat_out, tree = jax.tree_util.tree_flatten(out)
            out_tree.append(tree)
            return flat_out

        exported = jax.export.export(jax.jit(flat))(*leaves)
        return exported, out_tree[0]


def stored_jit(fun=None, **options):
    """``StoredJit(fun, **options)``; with only keywords, a decorator."""
    return (lambda f: StoredJit(f, **options)) if fun is None else StoredJit(fun, **options)


def _describe(value):
    """A static argument as its key part: a mesh by its axes and devices (a Mesh does not pickle)."""
    if isinstance(value, jax.sharding.Mesh):
        return ("Mesh", value.axis_names, value.devices.shape, tuple(d.id for d in value.devices.flat))
    return value


def _write_atomically(path: Path, data: bytes):
    """Write ``data`` to ``path`` through a temporary file in its folder; a failure leaves no entry."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError:
        pass  # a read-only or full disk: the program runs, unstored
