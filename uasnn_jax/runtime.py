"""XLA settings for this simulator on CPU, owned by the processes the project starts.

``configure_cpu()`` must run before JAX starts its backend (before the first array is made).
It appends to ``XLA_FLAGS``:

- ``--xla_force_host_platform_device_count=N``: N host devices (default: one per core), so a
  batch sharded over ``jax.devices()`` uses every core (one CPU device runs this loop on one core);
- ``--xla_backend_extra_options=xla_cpu_use_multi_output_fusion=true,xla_cpu_small_while_loop_byte_threshold=1000000``:
  lets XLA:CPU fuse the loop body's many small elementwise kernels (measured in
  ``benchmarks/throughput.py``), and compile each loop whose buffers total under 10⁶ bytes as one
  kernel instead of one call per fused op. One scenario's step is ≈ 90 small kernels, whose calls
  cost more than their arithmetic: one 100 s rollout took 0.026–0.030 s instead of 0.087–0.092 s
  (measured in alternating processes); batches of 64–1024 as fast or faster (1.0–1.3×). The
  gradient's loops must stay out: taken (at 10⁷ bytes, or at 10⁶ with a small batch), they ran 3–6×
  slower (23.5 against 2.1 s per gradient at 32 × 10⁴ steps; the default tuning run 6 instead of
  2.3 s per iteration). Loops holding a sort are never taken, and ``lax.top_k`` is a sort on CPU:
  forward rollouts pick their one sub-stepped scenario per round with argmax
  (``sim.rollout._stiffest``), and the reverse-mode step's loops over the whole batch hold a
  two-element sort that keeps them, and every loop around them, out (``sim.adjoint``; a gathered
  stiff scenario's loops, one scenario wide, are taken);
- ``--xla_cpu_experimental_ynn_fusion_type=-reduce`` (jaxlib ≥ 0.10.2, where it was measured; older
  versions do not get it, an unknown flag would stop XLA): keeps the step's small component sums
  (``physics.linalg``) in XLA's own fused loops instead of handing each to a YNNPACK kernel, which
  costs more than the sum itself. Measured at 1000 steps: float32 2.4× (batch 128) and 4.5× (batch
  1024) faster, float64 1.1× and 1.4×; without it float32 is slower than float64.
- ``--xla_cpu_collective_call_warn_stuck_timeout_seconds=3600`` and
  ``--xla_cpu_collective_call_terminate_timeout_seconds=604800`` (jaxlib ≥ 0.10.2, as above): a
  gradient split over the host devices sums the shared gains' cotangent across them at the end
  (``sim.rollout``), and XLA:CPU's defaults log "may be stuck" after 20 s of waiting there and
  abort the process (a fatal error, no Python exception) after 40 s more. One device's share
  can legitimately take minutes longer than the other's (its scenarios sub-stepped, docs/model.md
  §8): measured, a 22 s wait in a 32-draw tuning gradient, and a process killed by a 60 s wait.
  Warned after an hour, stopped after a week instead.

The CLI and the benchmarks call it; a library user gets the same with
``import uasnn_jax; uasnn_jax.configure_cpu()`` first thing, or with the environment line
``XLA_FLAGS="--xla_force_host_platform_device_count=$(nproc) --xla_backend_extra_options=xla_cpu_use_multi_output_fusion=true,xla_cpu_small_while_loop_byte_threshold=1000000 --xla_cpu_experimental_ynn_fusion_type=-reduce --xla_cpu_collective_call_warn_stuck_timeout_seconds=3600 --xla_cpu_collective_call_terminate_timeout_seconds=604800"``.
Flags already present in ``XLA_FLAGS`` are kept as they are. On a GPU the device-count flag is
ignored by the GPU backend and the fusion option is CPU-only, so the call is harmless there.

``configure_compilation_cache()`` turns on JAX's persistent compilation cache, so a program
compiled once (a rollout, the tuning gradient) is loaded from disk by every later process instead
of being compiled again: the tuning gradient's first call took 46 s in a fresh process with an
empty cache and 12 s with a warm one (results/benchmarks.md). The folder is ``UASNN_COMPILATION_CACHE``, or
``$XDG_CACHE_HOME/uasnn_jax/xla`` (``~/.cache/uasnn_jax/xla``); ``UASNN_COMPILATION_CACHE=off`` turns it
off, and a cache folder the user gave JAX (``JAX_COMPILATION_CACHE_DIR``) is kept. JAX keys every
entry on the program, the XLA flags, the devices and the jax/jaxlib versions, so a stale entry is
never loaded; the folder can be deleted at any time. The CLI calls it; a library user calls
``uasnn_jax.configure_compilation_cache()`` (any time before the first compilation to be cached).
"""

from __future__ import annotations

import os
import signal
import threading
import warnings

# XLA:CPU's backend options: multi-output fusion, and loops whose buffers total under 10⁶ bytes compiled
# as one kernel each (XLA's default 1024 bytes takes none of the rollout's loops)
SMALL_WHILE_LOOP = "xla_cpu_small_while_loop_byte_threshold=1000000"
MULTI_OUTPUT_FUSION = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion=true," + SMALL_WHILE_LOOP
DEVICE_COUNT = "--xla_force_host_platform_device_count"
NO_YNN_REDUCE = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
NO_YNN_REDUCE_SINCE = (0, 10, 2)  # the jaxlib version where the flag was measured (it is new in XLA)
# how long a device waits for the others at a collective before XLA:CPU warns, and before it aborts
COLLECTIVE_WAIT = ("--xla_cpu_collective_call_warn_stuck_timeout_seconds=3600",
                   "--xla_cpu_collective_call_terminate_timeout_seconds=604800")
COLLECTIVE_WAIT_SINCE = (0, 10, 2)  # the jaxlib version where they were checked (XLA added them in 2025)


def _jaxlib_version() -> tuple:
    """jaxlib's version as a tuple (the version ``run_metadata`` records); importing jaxlib does not
    start the backend, so the flags can still be set."""
    import jaxlib

    return tuple(int(p) for p in jaxlib.__version__.split(".")[:3] if p.isdigit())


def recommended_flags(devices=None, multi_output_fusion=True) -> list:
    n = devices if devices is not None else (os.cpu_count() or 1)
    flags = [f"{DEVICE_COUNT}={int(n)}"]
    if multi_output_fusion:
        flags.append(MULTI_OUTPUT_FUSION)
    if _jaxlib_version() >= NO_YNN_REDUCE_SINCE:
        flags.append(NO_YNN_REDUCE)
    if _jaxlib_version() >= COLLECTIVE_WAIT_SINCE:
        flags.extend(COLLECTIVE_WAIT)
    return flags


def configure_cpu(devices=None, multi_output_fusion=True, warn=True) -> str:
    """Add the recommended XLA CPU flags to ``XLA_FLAGS`` (keeping any the user set); returns the
    resulting ``XLA_FLAGS``. Changes nothing (and warns, unless ``warn`` is false) once JAX's
    backend has started."""
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        if warn:
            warnings.warn("uasnn_jax.configure_cpu: JAX's backend has already started; XLA flags are left as they "
                          "are (call configure_cpu before creating any array)", stacklevel=2)
        return os.environ.get("XLA_FLAGS", "")
    current = os.environ.get("XLA_FLAGS", "").split()
    for flag in recommended_flags(devices, multi_output_fusion):
        name = flag.split("=")[0]
        if flag == MULTI_OUTPUT_FUSION:
            present = any("xla_cpu_use_multi_output_fusion" in f for f in current)
        else:
            present = any(f.split("=")[0] == name for f in current)
        if not present:
            current.append(flag)
    os.environ["XLA_FLAGS"] = " ".join(current)
    return os.environ["XLA_FLAGS"]


CACHE_ENV = "UASNN_COMPILATION_CACHE"


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "uasnn_jax", "xla")


def configure_compilation_cache(path=None):
    """Turn on JAX's persistent compilation cache in ``path`` (default: ``UASNN_COMPILATION_CACHE``,
    else ``default_cache_dir()``); returns the folder in use, or None when it is off
    (``UASNN_COMPILATION_CACHE=off``) or cannot be created. A folder already set in JAX's config
    (e.g. by ``JAX_COMPILATION_CACHE_DIR``) is kept."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return current
    path = path or os.environ.get(CACHE_ENV) or default_cache_dir()
    if path == "off":
        return None
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as err:
        warnings.warn(f"uasnn_jax.configure_compilation_cache: cannot create {path} ({err}); compiling without "
                      "a persistent cache", stacklevel=2)
        return None
    jax.config.update("jax_compilation_cache_dir", path)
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
