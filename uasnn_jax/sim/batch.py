"""Batches of scenarios: the structure-of-arrays layout and the split over devices.

A batched Scenario has a leading batch axis (``stack_scenarios``, ``sample_scenarios``). The scan runs
on the batch with that axis moved last (``rollout`` on a batch-last tree), which XLA:CPU vectorises
along the contiguous batch, where ``vmap`` would put it first and leave 3- and 6-long minor axes. A
large batch runs in blocks of ``BLOCK_SCENARIOS``, one after the other, so its working set stays in
cache; ``rollout_batch_on`` can split the batch evenly over devices with ``shard_map``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec as P

from .closed_loop import loop_constants
from .scan import RolloutOptions, rollout
from .signals import Sharing

# by default simulate_batch splits a batch over the local devices from this many scenario-steps on: below
# it the split's extra compilation outweighs what it saves in the handful of calls a test or a short study
# makes (docs/performance.md)
SPREAD_MIN_WORK = 50_000
# scenarios per structure-of-arrays block: a block's working set (state, metrics, a chunk of time signals)
# fits a core's L2 cache, and larger batches run block after block (docs/performance.md)
BLOCK_SCENARIOS = 64


def batch_last(tree):
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1), tree)


def batch_first(tree):
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0), tree)


def per_scenario_gains(gains) -> bool:
    """Whether a controller holds one parameter set per scenario (every field (B, 6)) rather than one
    shared set (every field (6,))."""
    return jnp.ndim(getattr(gains, gains.parameter_names()[0])) == 2


def pad_rows(tree, size):
    """The leading axis of every leaf padded to ``size`` by repeating its last row, so that shapes stay
    fixed (the padded rows are computed and dropped); numpy leaves stay on the host, traced ones in the
    trace."""
    def pad(a):
        extra = size - a.shape[0]
        xp = np if isinstance(a, np.ndarray) else jnp
        return a if extra == 0 else xp.concatenate([a, xp.broadcast_to(a[-1:], (extra,) + a.shape[1:])])
    return jax.tree_util.tree_map(pad, tree)


def _rollout_block(scenarios, gains, cfg, options: RolloutOptions, sharing):
    """One block of scenarios as one structure-of-arrays scan: the batch axis moved last (shared gains,
    (6,), get a trailing axis of 1; per-scenario gains, (B, 6), become (6, B)), and moved back."""
    const = jax.vmap(loop_constants)(scenarios)
    gains = batch_last(gains) if per_scenario_gains(gains) else jax.tree_util.tree_map(lambda g: g[..., None], gains)
    return batch_first(rollout(batch_last(scenarios), gains, batch_last(const), cfg, options, sharing))


def rollout_batch(scenarios, gains, cfg, options: RolloutOptions, sharing=Sharing(), block=BLOCK_SCENARIOS):
    """``scan.rollout`` over a batch (leading axis): blocks of ``block`` scenarios, one after the other
    (``lax.map``), each a structure-of-arrays scan over its whole horizon (``_rollout_block``; the last
    block padded). A block's state, metrics and time signals stay in a core's cache for all its steps,
    whatever the batch size; XLA:CPU runs a block's steps as one kernel (``backend.SMALL_WHILE_LOOP``).
    Per-scenario gains are cut with the scenarios. A scenario's numbers do not depend on ``block``
    beyond round-off (a test checks it)."""
    n = int(np.shape(scenarios.dt)[0])
    if n <= block:
        return _rollout_block(scenarios, gains, cfg, options, sharing)
    blocks = -(-n // block)
    cut = lambda tree: jax.tree_util.tree_map(lambda a: a.reshape((blocks, block) + a.shape[1:]),
                                              pad_rows(tree, blocks * block))
    per_scenario = per_scenario_gains(gains)
    run = lambda part: _rollout_block(part[0], part[1] if per_scenario else gains, cfg, options, sharing)
    out = jax.lax.map(run, (cut(scenarios), cut(gains) if per_scenario else None))
    return jax.tree_util.tree_map(lambda a: a.reshape((blocks * block,) + a.shape[2:])[:n], out)


def rollout_batch_on(scenarios, gains, cfg, options: RolloutOptions, sharing=Sharing(), mesh=None):
    """``rollout_batch`` on one device (``mesh`` None) or with the batch split evenly over the devices
    of ``mesh`` (``shard_map``): each device runs the same scan on its share, so a share's numbers are
    those of ``rollout_batch`` on that share alone up to round-off (the share is compiled as its own
    program, which XLA may fuse differently; a test checks 10⁻¹²). Per-scenario gains are split with
    the scenarios; shared gains and the options go to every device, and a gradient sums their
    cotangents across devices once."""
    run = lambda sc, g, c: rollout_batch(sc, g, c, options, sharing)
    if mesh is None:
        return run(scenarios, gains, cfg)
    batch = P(mesh.axis_names[0])
    in_specs = (batch, batch if per_scenario_gains(gains) else P(), P())
    return jax.shard_map(run, mesh=mesh, in_specs=in_specs, out_specs=batch, check_vma=False)(scenarios, gains, cfg)


def batch_mesh(batch_size, n_steps, devices=None):
    """The mesh ``simulate_batch`` spreads a batch of ``batch_size`` scenarios over: ``devices``, or
    by default every local device (one per core once ``configure_cpu`` has run) when the batch holds
    at least ``SPREAD_MIN_WORK`` scenario-steps. None (one device) when there is one device or the
    batch does not split evenly among them."""
    if devices is None:
        devices = jax.local_devices() if batch_size * n_steps >= SPREAD_MIN_WORK else ()
    devices = tuple(devices)
    if len(devices) < 2 or batch_size % len(devices):
        return None
    return Mesh(np.array(devices), ("batch",))
