"""Small dense products written as broadcast-multiply-and-sum.

Under ``vmap`` XLA on CPU lowers batched 6×6 ``dot``s to slow per-element calls; the
elementwise forms below fuse with their neighbours instead. Same numbers as ``@``.
"""

from __future__ import annotations

import jax.numpy as jnp


def matvec(A, x):
    """A @ x for A (m, n), x (n,)."""
    return jnp.sum(A * x[None, :], axis=-1)


def matmul(A, B):
    """A @ B for A (m, k), B (k, n)."""
    return jnp.sum(A[:, :, None] * B[None, :, :], axis=1)
