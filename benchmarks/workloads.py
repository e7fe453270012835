"""The batches the benchmarks fly: the work users run, never one scenario copied.

- ``default_spec``: draws of the Monte Carlo's default ``SamplerSpec`` (100 s, both trajectories, one or
  two faults of every type, currents up to 0.7 m/s, model error, its stiff draws): what ``uasnn
  montecarlo`` flies.
- ``paper_grid``: the paper's straight line with the fault types cycling through all four, five
  currents 0.25–0.33 m/s and the faulty thruster i mod 8 (scenario i), every neighbour distinct, so no
  time signal is shared by the batch.
- ``copied``: one paper scenario copied B times (every time signal shared, tabulated once): the labelled
  best case, never the headline.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import uasnn_jax as u
from uasnn_jax.physics.thrusters import FAULT_TYPES

CURRENTS = (0.25, 0.27, 0.29, 0.31, 0.33)  # m/s, the paper grid's five currents
WORKLOADS = ("default_spec", "paper_grid", "copied")


def default_spec(batch, steps=None, dtype=None, seed=0):
    """``batch`` draws of the default ``SamplerSpec`` (its 100 s unless ``steps`` is given)."""
    spec = u.SamplerSpec() if steps is None else u.SamplerSpec(duration=steps * u.SamplerSpec().dt)
    scenarios, _ = u.sample_scenarios(jax.random.PRNGKey(seed), batch, spec, dtype=dtype)
    return scenarios


def paper_grid(batch, steps=1000, dtype=None):
    """Scenario i: the straight line, fault FAULT_TYPES[i mod 4] on thruster i mod 8, current
    CURRENTS[i mod 5]; the pattern repeats every 40 scenarios."""
    period = 40
    cases = [u.paper_scenario("straight", FAULT_TYPES[i % 4], current_amplitude=CURRENTS[i % 5],
                              faulty_thruster=i % 8, duration=steps * 0.01, dtype=dtype)
             for i in range(min(batch, period))]
    stacked = u.stack_scenarios(cases)
    index = jnp.arange(batch) % len(cases)
    return jax.tree_util.tree_map(lambda a: a[index], stacked)


def copied(batch, steps=1000, dtype=None):
    """The abrupt fault (37) at A = 0.25 m/s, copied ``batch`` times."""
    sc = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=steps * 0.01, dtype=dtype)
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (batch,) + jnp.shape(a)), sc)


def build(name, batch, steps=None, dtype=None):
    if name == "default_spec":
        return default_spec(batch, steps, dtype)
    if name == "paper_grid":
        return paper_grid(batch, steps or 1000, dtype)
    if name == "copied":
        return copied(batch, steps or 1000, dtype)
    raise ValueError(f"workload: unknown {name!r}; choose one of {WORKLOADS}")


def sharing_of(scenarios):
    """What the batch shares (``Sharing.detect``): the copied batch shares every group."""
    from uasnn_jax.sim.signals import Sharing

    return Sharing.detect(jax.device_get(scenarios))


def host(scenarios):
    return jax.tree_util.tree_map(np.asarray, jax.device_get(scenarios))
