"""The chunked runner for large batches (Monte Carlo, held-out evaluation), on every local device.

``run_rollouts(scenarios, gains)`` validates the batch once and cuts it into fixed-size chunks of
``chunk_size`` scenarios per device (the last chunk padded, so one compilation serves all; a batch
of fewer than ``chunk_size`` per device is cut into one chunk split over the devices). Each chunk is
one call of the batch program split evenly over the devices (``shard_map``, as ``simulate_batch``
does): XLA:CPU runs one program's per-device parts at the same time, where separate programs sent to
separate devices run one after the other (docs/performance.md). The next chunk is dispatched before
the last one's metrics come back to the host, in order. Every device runs the same program on its
share, so a scenario's numbers are the same, bit for bit, whichever device ran it; with another
number of devices (another program) they agree to round-off (a test checks both). Memory is flat in
n (metrics only).

Under ``jax.distributed`` (several processes, ``jax.process_count() > 1``) every process builds
the same batch from the same key, runs the chunks k with k mod P = its process index on its own
local devices, and the chunks' metrics are gathered to every process
(``multihost_utils.process_allgather``) and put back in order: the same chunks, padded the same
way, as a single process runs, so the metrics are equal bit for bit (a test launches two
processes). Writing files is the caller's business (process 0 only: ``is_writer``).
"""

from __future__ import annotations

import collections
import math
import time

import jax
import numpy as np

from jax.sharding import Mesh

from .batch import pad_rows, per_scenario_gains
from .checks import check_gains_arrays
from .rollout import rollout_batch_unchecked
from .scenario import Scenario
from .signals import Sharing
from .validation import check_gains, check_scenario

CHUNK_SIZE = 256  # scenarios per chunk and device (blocks of batch.BLOCK_SCENARIOS; docs/performance.md)
CHUNK_ALIGN = 8  # a smaller chunk's size is a multiple of this


def take(tree, start, stop):
    """Rows [start, stop) of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[start:stop], tree)


def is_writer() -> bool:
    """True in the process that writes results (process 0; the only one without jax.distributed)."""
    return jax.process_index() == 0


def _checked(scenarios, gains, chunk_size, devices):
    """Validate ``run_rollouts``' inputs once, before any chunk runs: (batch size, devices to use)."""
    if not isinstance(scenarios, Scenario) or np.ndim(scenarios.dt) != 1:
        raise ValueError("run_rollouts: scenarios must be a batched Scenario with one leading axis "
                         "(sample_scenarios, stack_scenarios); use simulate for one scenario")
    check_scenario(scenarios)
    n = int(np.shape(scenarios.dt)[0])
    check_gains(gains, batch=n)
    check_gains_arrays(gains, like=scenarios.dt, who="run_rollouts")
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size: must be a positive integer, got {chunk_size!r}")
    devices = list(devices if devices is not None else jax.local_devices())
    if not devices:
        raise ValueError("devices: an empty list; pass None (every local device) or some of jax.local_devices()")
    foreign = [d for d in devices if d.process_index != jax.process_index()]
    if foreign:
        raise ValueError(f"devices: {len(foreign)} of them belong to other processes; pass this process's "
                         "jax.local_devices() (each process runs its own share of the chunks)")
    return n, devices


def run_rollouts(scenarios, gains, *, chunk_size=CHUNK_SIZE, devices=None, progress=None):
    """The metrics-only rollouts of a batched Scenario, concatenated on the host (numpy leaves).

    ``gains``: one set shared by the batch (every field (6,)) or one per scenario ((n, 6), chunked
    with the scenarios).

    ``devices``: this process's devices to use (default every local device). ``progress(done,
    total, seconds)`` is called as this process's chunks complete. With several processes
    (``jax.distributed``) each runs its share of the chunks and every process gets all metrics."""
    n, devices = _checked(scenarios, gains, chunk_size, devices)
    host = jax.device_get(scenarios)
    per_scenario = per_scenario_gains(gains)
    gains_host = jax.device_get(gains) if per_scenario else None
    # a batch smaller than a chunk per device is split across the devices (each share rounded up to a
    # multiple of CHUNK_ALIGN, so that nearby sizes, e.g. two flights' dt/5 reruns, share one compiled program)
    per_device = -(-n // (len(devices) * jax.process_count()))
    share = min(chunk_size, n, -(-per_device // CHUNK_ALIGN) * CHUNK_ALIGN)
    chunk = share * len(devices)
    mesh = Mesh(np.array(devices), ("batch",))
    n_chunks, n_proc, me = math.ceil(n / chunk), jax.process_count(), jax.process_index()
    mine = list(range(me, n_chunks, n_proc))
    total = sum(min((k + 1) * chunk, n) - k * chunk for k in mine)
    # what the whole batch shares, every chunk shares (padding repeats a row): one sharing pattern,
    # hence one compiled program for every chunk (a chunk's own pattern would vary by chance)
    sharing = Sharing.detect(host)
    parts, in_flight = [], collections.deque()
    start, done = time.perf_counter(), 0

    def collect():
        nonlocal done
        lo, hi, rollout = in_flight.popleft()
        parts.append(jax.device_get(rollout))
        done += hi - lo
        if progress is not None:
            progress(done, total, time.perf_counter() - start)

    # a process without a chunk of its own runs chunk 0 as a shape template for the gather (discarded)
    for k in mine or [0]:
        lo, hi = k * chunk, min((k + 1) * chunk, n)
        chunk_gains = pad_rows(take(gains_host, lo, hi), chunk) if per_scenario else gains
        in_flight.append((lo, hi, rollout_batch_unchecked(pad_rows(take(host, lo, hi), chunk), chunk_gains,
                                                          sharing=sharing, mesh=mesh)))
        if len(in_flight) > 1:  # the next chunk is queued while this one's metrics come back
            collect()
    while in_flight:
        collect()
    if n_proc > 1:
        parts = _gather_chunks(parts, n_chunks, n_proc)
    return take(jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts), 0, n)


def _gather_chunks(parts, n_chunks, n_proc):
    """Every process's chunks (process p holds chunks p, p + P, …), gathered to all and in order."""
    from jax.experimental import multihost_utils

    per_process = math.ceil(n_chunks / n_proc)
    parts = parts[:per_process] + [parts[0]] * (per_process - len(parts))  # equal shapes for the gather; dropped below
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *parts)
    gathered = jax.device_get(multihost_utils.process_allgather(stacked))  # (P, per_process, chunk, …)
    return [jax.tree_util.tree_map(lambda x, p=k % n_proc, j=k // n_proc: np.asarray(x[p, j]), gathered)
            for k in range(n_chunks)]
