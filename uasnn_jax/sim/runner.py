"""The chunked runner for large batches (Monte Carlo, held-out evaluation), on every local device.

``run_rollouts(scenarios, gains)`` validates the batch once, cuts it into fixed-size chunks
(the last one padded, so one compilation serves all; a batch of fewer than ``chunk_size`` per
device is cut into one chunk per device), and sends the chunks round-robin to the
local devices (``configure_cpu`` gives one per core): each device runs the same compiled
single-device rollout on its chunk while the others run theirs, and the metrics come back to
the host in order. A chunk's numbers are therefore the same, bit for bit, whichever device ran
it and however many there are (a test checks it). Memory is flat in n (metrics only).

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

from .batch import per_scenario_gains
from .checks import check_gains_arrays
from .rollout import rollout_batch_unchecked
from .scenario import Scenario
from .signals import Sharing
from .validation import check_gains, check_scenario

CHUNK_SIZE = 128  # scenarios per chunk and device: the best measured rate on this CPU (benchmarks/)
CHUNK_ALIGN = 8  # a smaller chunk's size is a multiple of this


def take(tree, start, stop):
    """Rows [start, stop) of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[start:stop], tree)


def _pad(tree, size):
    """Pad the leading axis to ``size`` by repeating the last row (shapes stay fixed)."""
    def pad(x):
        extra = size - x.shape[0]
        return x if extra == 0 else np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])
    return jax.tree_util.tree_map(pad, tree)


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
    # a batch smaller than a chunk per device is split across the devices (rounded up to a multiple of
    # CHUNK_ALIGN, so that nearby sizes, e.g. two flights' dt/5 reruns, share one compiled program)
    per_device = -(-n // (len(devices) * jax.process_count()))
    chunk = min(chunk_size, n, -(-per_device // CHUNK_ALIGN) * CHUNK_ALIGN)
    n_chunks, n_proc, me = math.ceil(n / chunk), jax.process_count(), jax.process_index()
    mine = list(range(me, n_chunks, n_proc))
    total = sum(min((k + 1) * chunk, n) - k * chunk for k in mine)
    gains_on = None if per_scenario else [jax.device_put(gains, d) for d in devices]
    # what the whole batch shares, every chunk shares (padding repeats a row): one sharing pattern,
    # hence one compiled program per device for every chunk (a chunk's own pattern would vary by chance)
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
    for i, k in enumerate(mine or [0]):
        lo, hi = k * chunk, min((k + 1) * chunk, n)
        part = _pad(take(host, lo, hi), chunk)
        device = i % len(devices)
        chunk_gains = (jax.device_put(_pad(take(gains_host, lo, hi), chunk), devices[device]) if per_scenario
                       else gains_on[device])
        rollout = rollout_batch_unchecked(jax.device_put(part, devices[device]), chunk_gains, sharing=sharing)
        in_flight.append((lo, hi, rollout))
        if len(in_flight) >= len(devices):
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
