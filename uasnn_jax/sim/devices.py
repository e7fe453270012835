"""Spreading a batch over the local devices (one per core on a CPU with ``configure_cpu``)."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


def batch_sharding(devices=None):
    """NamedSharding of the leading (scenario) axis over a 1-D mesh of ``devices`` (default all)."""
    devices = np.asarray(devices if devices is not None else jax.devices())
    return NamedSharding(Mesh(devices, ("batch",)), PartitionSpec("batch"))


def spread(tree, devices=None):
    """``tree`` (leading batch axis) placed across the local devices when there are several, the
    batch divides evenly among them and the leaves are concrete and not yet spread; otherwise
    ``tree`` unchanged. The rollout is batch-parallel, so the results do not depend on it."""
    devices = list(devices if devices is not None else jax.local_devices())
    leaves = jax.tree_util.tree_leaves(tree)
    if len(devices) < 2 or not leaves or any(isinstance(x, jax.core.Tracer) for x in leaves):
        return tree
    n = np.shape(leaves[0])[0]
    if n % len(devices):
        return tree
    if all(isinstance(x, jax.Array) and len(x.sharding.device_set) > 1 for x in leaves):
        return tree
    return jax.device_put(tree, batch_sharding(devices))
