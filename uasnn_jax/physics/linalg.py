"""Small dense products written as broadcast-multiply-and-sum, batch axes trailing.

Every array in the closed loop is "components first, batch last": a 6-vector is (6,) for
one scenario and (6, B) for a batch of B, a 6×8 matrix (6, 8) or (6, 8, B). These products
contract over the leading (component) axes and broadcast over any trailing ones, so the
same code runs one scenario or a structure-of-arrays batch whose contiguous axis is the
batch (what XLA:CPU vectorises well). Same numbers as ``@``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def matvec(A, x):
    """A @ x for A (m, n, *batch), x (n, *batch)."""
    return jnp.sum(A * x[None], axis=1)


def matmul(A, B):
    """A @ B for A (m, k, *batch), B (k, n, *batch)."""
    return jnp.sum(A[:, :, None] * B[None], axis=1)


def transpose(A):
    """Aᵀ of a matrix A (m, n, *batch)."""
    return jnp.swapaxes(A, 0, 1)


def cross(a, b):
    """a × b for 3-vectors a, b (3, *batch)."""
    return jnp.cross(a, b, axis=0)


def carries_batch(a, size):
    """Whether an array carries the batch of ``size`` scenarios on its last axis (an array shared by
    the batch has 1 there, or no batch axis)."""
    return jnp.ndim(a) > 0 and a.shape[-1] == size


def take_scenarios(tree, index, size):
    """Scenarios ``index`` (an index array) of every leaf of ``tree`` that carries the batch of
    ``size``; shared leaves as they are."""
    return jax.tree_util.tree_map(lambda a: jnp.take(a, index, axis=-1) if carries_batch(a, size) else a, tree)
