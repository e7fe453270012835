"""The chunked runner for large batches (Monte Carlo, held-out evaluation), on every local device.

``run_rollouts(scenarios, gains)`` validates the batch once, cuts it into fixed-size chunks
(the last one padded, so one compilation serves all), and sends the chunks round-robin to the
local devices (``configure_cpu`` gives one per core): each device runs the same compiled
single-device rollout on its chunk while the others run theirs, and the metrics come back to
the host in order. A chunk's numbers are therefore the same, bit for bit, whichever device ran
it and however many there are (a test checks it). Memory is flat in n (metrics only).
"""

from __future__ import annotations

import collections
import math
import time

import jax
import numpy as np

from .rollout import rollout_batch_unchecked
from .signals import Sharing
from .validation import check_gains, check_scenario

CHUNK_SIZE = 128  # scenarios per chunk and device: the best measured rate on this CPU (benchmarks/)


def take(tree, start, stop):
    """Rows [start, stop) of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[start:stop], tree)


def _pad(tree, size):
    """Pad the leading axis to ``size`` by repeating the last row (shapes stay fixed)."""
    def pad(x):
        extra = size - x.shape[0]
        return x if extra == 0 else np.concatenate([x, np.repeat(x[-1:], extra, axis=0)])
    return jax.tree_util.tree_map(pad, tree)


def run_rollouts(scenarios, gains, *, chunk_size=CHUNK_SIZE, devices=None, progress=None):
    """The metrics-only rollouts of a batched Scenario, concatenated on the host (numpy leaves).

    ``devices``: the devices to use (default every local device). ``progress(done, total,
    seconds)`` is called as chunks complete."""
    check_scenario(scenarios)
    check_gains(gains, shared=True)
    if not (isinstance(chunk_size, int) and chunk_size >= 1):
        raise ValueError(f"chunk_size: must be a positive integer, got {chunk_size!r}")
    host = jax.device_get(scenarios)
    n = int(np.shape(host.eta0)[0])
    devices = list(devices if devices is not None else jax.local_devices())
    chunk = min(chunk_size, n)
    gains_on = [jax.device_put(gains, d) for d in devices]
    parts, in_flight = [], collections.deque()
    start, done = time.perf_counter(), 0

    def collect():
        nonlocal done
        lo, hi, rollout = in_flight.popleft()
        parts.append(take(jax.device_get(rollout), 0, hi - lo))
        done = hi
        if progress is not None:
            progress(done, n, time.perf_counter() - start)

    for k in range(math.ceil(n / chunk)):
        lo, hi = k * chunk, min((k + 1) * chunk, n)
        part = _pad(take(host, lo, hi), chunk)
        device = k % len(devices)
        rollout = rollout_batch_unchecked(jax.device_put(part, devices[device]), gains_on[device],
                                          sharing=Sharing.detect(part))
        in_flight.append((lo, hi, rollout))
        if len(in_flight) >= len(devices):
            collect()
    while in_flight:
        collect()
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
