"""The chunked, sharded runner for large batches (Monte Carlo, held-out evaluation).

``run_rollouts(scenarios, gains)`` rolls a batched Scenario out in fixed-size chunks (metrics
only, memory flat in n; the last chunk padded so one compilation serves all), each chunk
split across ``devices`` with a NamedSharding over a 1-D mesh, and returns the metrics-only
Rollout of every scenario, concatenated on the host.
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np
from .devices import batch_sharding
from .rollout import simulate_batch
from .validation import check_gains, check_scenario


def take(tree, start, stop):
    """Rows [start, stop) of a batched pytree."""
    return jax.tree_util.tree_map(lambda x: x[start:stop], tree)


def _pad(tree, size):
    """Pad the leading axis to ``size`` by repeating the last row (shapes stay fixed)."""
    def pad(x):
        extra = size - x.shape[0]
        return x if extra == 0 else jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])
    return jax.tree_util.tree_map(pad, tree)


def run_rollouts(scenarios, gains, *, chunk_size=512, devices=None, progress=None):
    """The metrics-only rollouts of a batched Scenario, concatenated on the host (numpy leaves).

    The batch runs in chunks of ``chunk_size`` (the last one padded), each chunk sharded
    across ``devices`` (default all). ``progress(done, total, seconds)`` is called per chunk.
    """
    check_scenario(scenarios)
    check_gains(gains, shared=True)
    n = int(np.shape(scenarios.eta0)[0])
    devices = list(devices if devices is not None else jax.devices())
    chunk = min(chunk_size, n)
    chunk = int(math.ceil(chunk / len(devices)) * len(devices))  # divisible by the mesh
    sharding = batch_sharding(devices)
    parts = []
    start = time.perf_counter()
    for lo in range(0, n, chunk):
        hi = min(lo + chunk, n)
        part = jax.device_put(_pad(take(scenarios, lo, hi), chunk), sharding)
        rollout = jax.device_get(simulate_batch(part, gains, metrics_only=True))  # one compilation for all chunks
        parts.append(take(rollout, 0, hi - lo))
        if progress is not None:
            progress(hi, n, time.perf_counter() - start)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *parts)
