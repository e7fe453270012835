"""Frozen dataclasses registered as JAX pytrees (the project's only container type)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


def static_field(**kwargs):
    """A dataclass field that is part of the pytree structure (hashed by jit), not a leaf."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls):
    """Make ``cls`` a frozen dataclass whose fields are pytree leaves (unless static)."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)
    return cls


def replace(obj, **changes):
    """``dataclasses.replace`` re-exported, so users need one import."""
    return dataclasses.replace(obj, **changes)


def is_concrete(tree) -> bool:
    """No leaf of ``tree`` is a tracer (the values are known: eager checks may read them)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(tree))


def stack_trees(trees):
    """One pytree with a new leading axis from a list of pytrees of one structure. Concrete leaves are
    stacked on the host and sent once: ``jnp.stack`` of n arrays is one XLA concatenate of n operands,
    compiled for each n, whose compilation grows with n (thousands of gain sets in ``best-of-many``).
    Traced leaves are stacked in the trace."""
    if is_concrete(trees):
        return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *trees)
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)
