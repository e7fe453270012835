"""The gain conditions (26) of Theorem 1 (docs/model.md §7). All matrices are diagonal here.

κ₁ = λ_min(P K₂) − ½ λ_max(P)² − ½ λ⁺_max(P Ẇ),  Ẇ = diag(−ṙ_i / r_i²)
κ₂ = λ_min(K₁ R) − 1/(2 μ₂)
κ₃ = λ_min(K₃) − ½ λ_max(K₄)² − ½
"""

from __future__ import annotations

import jax.numpy as jnp

MU2 = 10.0  # μ₂ default (docs/model.md §7, a user constant)


def kappa1(gains, r, r_dot):
    W_dot = -r_dot / r**2
    return kappa1_static(gains) - 0.5 * jnp.maximum(jnp.max(gains.P * W_dot, axis=0), 0.0)


def kappa2(gains, r, mu2=MU2):
    return jnp.min(gains.K1 * r, axis=0) - 1.0 / (2.0 * mu2)


def kappa3(gains):
    return jnp.min(gains.K3, axis=0) - 0.5 * jnp.max(gains.K4, axis=0) ** 2 - 0.5


def kappa1_static(gains):
    """The trajectory-independent part of κ₁: λ_min(P K₂) − ½ λ_max(P)²."""
    return jnp.min(gains.P * gains.K2, axis=0) - 0.5 * jnp.max(gains.P, axis=0) ** 2
