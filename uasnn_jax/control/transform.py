"""Error transformation (12)–(18) and the error dynamics ṡ = V + R ë (docs/model.md §4).

With the band (lo, hi) of (4) — (−δ, 1) or (−1, δ) — the paper's (12) and (15) are
  S(ε) = (hi e^{ε} + lo e^{−ε}) / (e^{ε} + e^{−ε}),   ε = S⁻¹(z) = ½ ln((z − lo)/(hi − z)).
"""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..backend import log

CLAMP_MARGIN = 1e-3  # docs/model.md §4: z clamped into the band shrunk by 1e-3 of its width


def transform(epsilon, lo, hi):
    """(12) S(ε)."""
    return (hi * jnp.exp(epsilon) + lo * jnp.exp(-epsilon)) / (jnp.exp(epsilon) + jnp.exp(-epsilon))


def transform_inv(z, lo, hi):
    """(15) ε = S⁻¹(z) = ½ ln((z − lo)/(hi − z)), one logarithm per axis (``backend.log``: vectorised on
    XLA:CPU in float64)."""
    return 0.5 * log((z - lo) / (hi - z))


def clamp_to_band(z, lo, hi, margin=CLAMP_MARGIN):
    """z clipped into [lo + m(hi − lo), hi − m(hi − lo)]."""
    width = hi - lo
    return jnp.clip(z, lo + margin * width, hi - margin * width)


@pytree_dataclass
class ErrorState:
    """Transformed error and its dynamics on one stage (all (6,))."""

    epsilon: jnp.ndarray  # ε
    epsilon_dot: jnp.ndarray  # ε̇ (16)
    s: jnp.ndarray  # s = λ ε + ε̇ (18)
    r: jnp.ndarray  # r = (∂S⁻¹/∂z)/ρ (16)
    r_dot: jnp.ndarray  # ṙ
    V: jnp.ndarray  # ṡ = V + R ë (21), docs/model.md §4's corrected V


def error_state(e, e_dot, rho, rho_dot, rho_ddot, lo, hi, lam):
    """ε, ε̇, s, r, ṙ, V for an error e (already clamped into the band) and its rate ė.

    V_i = λ_i ε̇_i + ṙ_i (ė_i − e_i ρ̇_i/ρ_i) − r_i [(ė_i ρ̇_i + e_i ρ̈_i)/ρ_i − e_i ρ̇_i²/ρ_i²].
    """
    z = e / rho
    a, b = z - lo, hi - z
    dS_inv = 0.5 * (1.0 / a + 1.0 / b)  # ∂ε/∂z
    d2S_inv = 0.5 * (-1.0 / a**2 + 1.0 / b**2)  # ∂²ε/∂z²
    relative_rate = e_dot - e * rho_dot / rho  # ρ ż
    r = dS_inv / rho
    z_dot = relative_rate / rho
    r_dot = d2S_inv * z_dot / rho - dS_inv * rho_dot / rho**2
    epsilon = transform_inv(z, lo, hi)
    epsilon_dot = r * relative_rate
    s = lam * epsilon + epsilon_dot
    V = (
        lam * epsilon_dot
        + r_dot * relative_rate
        - r * ((e_dot * rho_dot + e * rho_ddot) / rho - e * rho_dot**2 / rho**2)
    )
    return ErrorState(epsilon, epsilon_dot, s, r, r_dot, V)
