"""Process-level settings the project owns: JAX's persistent compilation cache, several processes
under ``jax.distributed``, and interrupts in the CLI. (XLA's flags live in ``backend``.)

``configure_compilation_cache()`` turns on JAX's persistent compilation cache, so a program compiled
once (a rollout, the tuning gradient) is loaded from disk by every later process instead of being
compiled again. The folder is ``UASNN_COMPILATION_CACHE``, or ``$XDG_CACHE_HOME/uasnn_jax/xla``
(``~/.cache/uasnn_jax/xla``); ``UASNN_COMPILATION_CACHE=off`` turns it off, and a folder the user gave
JAX (``JAX_COMPILATION_CACHE_DIR``) is kept. JAX keys every entry on the program, the XLA flags, the
devices and the jax/jaxlib versions, so a stale entry is never loaded; the folder can be deleted at
any time.

It also configures the program store (``program_store``) in the folder's ``programs/``: the traced and
lowered programs themselves, so that a later process skips tracing too.
"""

from __future__ import annotations

import os
import signal
import threading
import warnings

CACHE_ENV = "UASNN_COMPILATION_CACHE"
PROGRAMS = "programs"  # the program store's folder inside the compilation cache's (``program_store``)


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "uasnn_jax", "xla")


def configure_compilation_cache(path=None):
    """Turn on JAX's persistent compilation cache in ``path`` (default: ``UASNN_COMPILATION_CACHE``,
    else ``default_cache_dir()``); returns the folder in use, or None when it is off
    (``UASNN_COMPILATION_CACHE=off``) or cannot be created. A folder already set in JAX's config
    (e.g. by ``JAX_COMPILATION_CACHE_DIR``) is kept."""
    import jax

    from . import program_store

    current = jax.config.jax_compilation_cache_dir
    if current:
        program_store.use_folder(os.path.join(current, PROGRAMS))
        return current
    path = path or os.environ.get(CACHE_ENV) or default_cache_dir()
    if path == "off":
        program_store.use_folder(None)
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        warnings.warn(f"uasnn_jax.configure_compilation_cache: cannot create {path} ({err}); compiling without "
                      "a persistent cache", stacklevel=2)
        program_store.use_folder(None)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
    # every program, however small or quick to compile: a fresh process otherwise compiles again each of the
    # few hundred small programs that building a scenario and checking its inputs run eagerly
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    program_store.use_folder(os.path.join(path, PROGRAMS))
    return path


DISTRIBUTED_ENV = ("UASNN_COORDINATOR", "UASNN_NUM_PROCESSES", "UASNN_PROCESS_ID")


def initialize_distributed(coordinator, num_processes, process_id):
    """Join a multi-process JAX run (``jax.distributed.initialize``; CPU collectives over gloo).

    Call it before any array is made, in every process, with the same coordinator
    ``host:port`` and process count and a distinct id in [0, num_processes). The runner then
    splits a batch's chunks over the processes and gathers the metrics (``sim.runner``)."""
    import jax

    if not (isinstance(num_processes, int) and num_processes >= 1):
        raise ValueError(f"num_processes: must be a positive integer, got {num_processes!r}")
    if not (isinstance(process_id, int) and 0 <= process_id < num_processes):
        raise ValueError(f"process_id: must be an integer in [0, {num_processes}), got {process_id!r}")
    if not (isinstance(coordinator, str) and ":" in coordinator):
        raise ValueError(f"coordinator: must be host:port, got {coordinator!r}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)


_interrupted = threading.Event()


def record_interrupts() -> bool:
    """In a process the project owns (the CLI): make SIGINT raise KeyboardInterrupt as Python's
    default handler does, and also remember that it came, so that an interrupt swallowed on its
    way through native code (JAX's callbacks and worker threads can drop the exception) still
    keeps a result folder from being committed (``output.records.result_folder``) and still ends
    the command with its interrupted exit code. A SIGINT that the parent set to be ignored stays
    ignored. Returns whether the handler was installed."""
    if threading.current_thread() is not threading.main_thread():
        return False  # only the main thread may set a signal handler
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return False

    def handler(signum, frame):
        _interrupted.set()
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    return True


def interrupt_requested() -> bool:
    """Whether a SIGINT came since ``record_interrupts`` (False where it was never called)."""
    return _interrupted.is_set()
