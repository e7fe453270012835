"""Everything this project does because of XLA:CPU, in one place.

The closed loop is small arithmetic on many short arrays, which XLA:CPU runs best when it fuses a
whole loop into one kernel. Two kinds of thing follow, both named here and nowhere else:

**Flags** (``configure_cpu``), set in ``XLA_FLAGS`` before JAX starts its backend:

- ``DEVICE_COUNT``: one host device per core, so a batch split over ``jax.devices()`` uses every
  core (one CPU device runs the loop on one core).
- ``LOOP_FUSION``: multi-output fusion, and every ``while`` loop whose buffers total under 10⁷ bytes
  compiled as one kernel (XLA's default threshold of 1024 bytes takes none of the rollout's loops):
  a step is a few dozen small kernels per RK4 stage whose calls cost more than their arithmetic. The
  bound takes a block of ``sim.batch.BLOCK_SCENARIOS`` distinct scenarios with its chunk of tabulated
  time signals (a few MB); under 10⁶ bytes only a batch that shares its signals fitted.
- ``NO_YNN_REDUCE``: the step's small component sums (``physics.linalg``) stay in XLA's own fused
  loops instead of each being handed to a YNNPACK kernel that costs more than the sum.
- ``COLLECTIVE_WAIT``: a device waits at a collective for as long as the others need; XLA:CPU's
  default aborts the process after a minute, which a split gradient whose one share is sub-stepped
  can reach.

**Compiler options** of one program:

- ``UNOPTIMISED``: XLA's backend optimisation level 0, for a program that runs once on a few rows
  before a rollout (the start linearisation of ``sim.checks``): the user waits for its compilation,
  which level 0 halves, not for its run.

**In-graph helpers**, which the core calls instead of carrying the trick inline. On any other
backend each reduces to the plain operation:

- ``outside_small_loop_kernels(counter)``: keep a loop (and every loop around it) out of the
  small-loop kernels, where the reverse-mode step's batch-wide loops run slower than op by op.
- ``select_column(whole, part, hit)``: put one gathered scenario back into its batch by a select,
  never a scatter (XLA:CPU's fusion emitter mis-compiles a scatter inside a ``cond`` with
  multi-output fusion on).

The measurements behind each choice are on one page, docs/performance.md.
"""

from __future__ import annotations

import os
import warnings

import jax
import jax.numpy as jnp

DEVICE_COUNT = "--xla_force_host_platform_device_count"
SMALL_WHILE_LOOP = "xla_cpu_small_while_loop_byte_threshold=10000000"
LOOP_FUSION = "--xla_backend_extra_options=xla_cpu_use_multi_output_fusion=true," + SMALL_WHILE_LOOP
NO_YNN_REDUCE = "--xla_cpu_experimental_ynn_fusion_type=-reduce"
COLLECTIVE_WAIT = ("--xla_cpu_collective_call_warn_stuck_timeout_seconds=3600",
                   "--xla_cpu_collective_call_terminate_timeout_seconds=604800")
# jaxlib versions from which XLA knows a flag (an unknown flag stops XLA, so older versions go without it)
NEWER_FLAGS_SINCE = (0, 10, 2)
OPT_OUT_ENV = "UASNN_NO_XLA_FLAGS"  # set to 1: the package never touches XLA_FLAGS
UNOPTIMISED = {"xla_backend_optimization_level": 0}  # jax.jit(..., compiler_options=UNOPTIMISED)


def _jaxlib_version() -> tuple:
    """jaxlib's version as a tuple; importing jaxlib does not start the backend."""
    import jaxlib

    return tuple(int(p) for p in jaxlib.__version__.split(".")[:3] if p.isdigit())


def recommended_flags(devices=None, loop_fusion=True) -> list:
    """The XLA flags ``configure_cpu`` adds: ``devices`` host devices (default one per core) and the
    options above that this jaxlib knows."""
    n = devices if devices is not None else (os.cpu_count() or 1)
    flags = [f"{DEVICE_COUNT}={int(n)}"]
    if loop_fusion:
        flags.append(LOOP_FUSION)
    if _jaxlib_version() >= NEWER_FLAGS_SINCE:
        flags.append(NO_YNN_REDUCE)
        flags.extend(COLLECTIVE_WAIT)
    return flags


def backend_started() -> bool:
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def configure_cpu(devices=None, loop_fusion=True, warn=True) -> str:
    """Add the recommended XLA:CPU flags to ``XLA_FLAGS``, keeping every flag the user set; returns
    the resulting ``XLA_FLAGS``. ``import uasnn_jax`` calls it (unless ``UASNN_NO_XLA_FLAGS=1``), so
    the default path is the configured one. Once JAX's backend has started it changes nothing and,
    with ``warn``, says so once, naming the fix. The flags are harmless on a GPU (the device count
    and the CPU options are ignored there)."""
    if backend_started():
        if warn and not _flags_in_force():
            warnings.warn("uasnn_jax: JAX's backend started before uasnn_jax could set its XLA:CPU flags, so "
                          "rollouts run on one core with XLA's default fusion; import uasnn_jax (or call "
                          "uasnn_jax.configure_cpu()) before creating any JAX array", stacklevel=2)
        return os.environ.get("XLA_FLAGS", "")
    current = os.environ.get("XLA_FLAGS", "").split()
    for flag in recommended_flags(devices, loop_fusion):
        key = "xla_cpu_use_multi_output_fusion" if flag == LOOP_FUSION else flag.split("=")[0]
        if not any(key in f for f in current):
            current.append(flag)
    os.environ["XLA_FLAGS"] = " ".join(current)
    return os.environ["XLA_FLAGS"]


def _flags_in_force() -> bool:
    return DEVICE_COUNT in os.environ.get("XLA_FLAGS", "")


def configure_at_import():
    """What ``import uasnn_jax`` does: ``configure_cpu`` unless the user opted out."""
    if os.environ.get(OPT_OUT_ENV, "") not in ("", "0"):
        return
    configure_cpu(warn=True)


def _on_cpu() -> bool:
    return jax.default_backend() == "cpu"


def outside_small_loop_kernels(counter):
    """``counter`` passed through a sort of two elements, on CPU: XLA:CPU never compiles a loop that
    holds a sort, nor any loop around it, as one small-loop kernel (``SMALL_WHILE_LOOP``). The
    reverse-mode step's loops over the whole batch call it: as such kernels the tuning gradient runs
    several times slower (docs/performance.md). ``counter`` must be a loop's traced counter: XLA folds
    the sort of a constant away. Elsewhere the identity."""
    if not _on_cpu():
        return counter
    return jnp.sort(jnp.stack([counter, counter]))[0]


def select_column(whole, part, hit):
    """``whole`` with the batch column(s) ``hit`` (bool, the batch's shape) taken from ``part``, leaf
    by leaf (``part`` holds one gathered scenario, broadcast along the batch): a select, not a scatter,
    since XLA:CPU mis-compiles a scatter inside a ``cond`` with multi-output fusion on. The argument
    order is ``sim.stepping.each_stiff``'s merge."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(hit, b, a), whole, part)
