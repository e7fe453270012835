"""Controller and observer gains (Table 4), per-axis diagonals: the TSPPC/PPC controller."""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass, stack_trees
from .controller import PrescribedPerformance

# Table 4 (each times I₆)
PAPER_GAINS = dict(lam=0.125, P=0.1, K1=0.5, K2=0.8, K3=0.6, K4=0.1)


@pytree_dataclass
class Gains(PrescribedPerformance):
    """λ, P, K₁ … K₄ of (18), (23)–(25) as per-axis diagonals, each (6,): the parameters of the TSPPC/PPC
    law, and so that law itself (``control.interface.Controller``)."""

    lam: jnp.ndarray
    P: jnp.ndarray
    K1: jnp.ndarray
    K2: jnp.ndarray
    K3: jnp.ndarray
    K4: jnp.ndarray


def make_gains(dtype=None, **values) -> Gains:
    """Gains from scalars or 6-vectors (missing ones from Table 4)."""
    dtype = dtype or jnp.result_type(float)
    merged = {**PAPER_GAINS, **values}
    return Gains(**{k: jnp.broadcast_to(jnp.asarray(v, dtype=dtype), (6,)) for k, v in merged.items()})


def paper_gains(dtype=None) -> Gains:
    """Table 4: λ = 0.125 I, P = 0.1 I, K₁ = 0.5 I, K₂ = 0.8 I, K₃ = 0.6 I, K₄ = 0.1 I."""
    return make_gains(dtype=dtype)


def stack_gains(gain_sets) -> Gains:
    """Per-scenario gains (every field (n, 6)) from a list of n gain sets, for ``simulate_batch``
    and ``run_rollouts`` (scenario j flown with ``gain_sets[j]``)."""
    gain_sets = list(gain_sets)
    if not gain_sets or not all(isinstance(g, Gains) for g in gain_sets):
        raise ValueError("stack_gains: expects a non-empty list of Gains (one per scenario), got "
                         f"{[type(g).__name__ for g in gain_sets] or 'an empty list'}")
    return stack_trees(gain_sets)
