"""A parameterisation of the gains in which the static parts of (26) hold by construction.

    λ, P, K₁ = softplus(raw) + floor                       (positive)
    K₄       = softplus(raw)                               (≥ 0)
    K₃,i     = ½ + ½ max(K₄)² + m₃ + softplus(raw_i)        ⇒ κ₃ = λ_min(K₃) − ½λ_max(K₄)² − ½ ≥ m₃
    K₂,i     = (½ max(P)² + m₁ + softplus(raw_i)) / P_i     ⇒ λ_min(P K₂) − ½ λ_max(P)² ≥ m₁
The trajectory-dependent parts of κ₁ (−½λ⁺_max(PẆ)) and κ₂ = λ_min(K₁R) − 1/(2μ₂) are
penalties of the objective, checked after training on every held-out rollout.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from uasnn_jax import Gains, pytree_dataclass

FLOOR = 1e-3  # smallest λ, P, K₁


@pytree_dataclass
class Margins:
    kappa1_static: float = 0.02
    kappa3: float = 0.02


@pytree_dataclass
class RawParams:
    """Unconstrained parameters (each (6,)); optional envelope rate k and t_f (log scale)."""

    lam: jnp.ndarray
    P: jnp.ndarray
    K1: jnp.ndarray
    K2: jnp.ndarray
    K3: jnp.ndarray
    K4: jnp.ndarray
    log_k: jnp.ndarray | None = None
    log_tf: jnp.ndarray | None = None


def _softplus_inv(y):
    return jnp.log(jnp.expm1(y))


def to_gains(raw: RawParams, margins: Margins = Margins()) -> Gains:
    sp = jax.nn.softplus
    lam, P, K1 = sp(raw.lam) + FLOOR, sp(raw.P) + FLOOR, sp(raw.K1) + FLOOR
    K4 = sp(raw.K4)
    K3 = 0.5 + 0.5 * jnp.max(K4) ** 2 + margins.kappa3 + sp(raw.K3)
    K2 = (0.5 * jnp.max(P) ** 2 + margins.kappa1_static + sp(raw.K2)) / P
    return Gains(lam=lam, P=P, K1=K1, K2=K2, K3=K3, K4=K4)


def from_gains(gains: Gains, margins: Margins = Margins()) -> RawParams:
    """The inverse of ``to_gains`` (raises if the gains violate the margins)."""
    lam, P, K1, K2, K3, K4 = (jnp.asarray(getattr(gains, k)) for k in ("lam", "P", "K1", "K2", "K3", "K4"))
    r3 = K3 - 0.5 - 0.5 * jnp.max(K4) ** 2 - margins.kappa3
    r2 = P * K2 - 0.5 * jnp.max(P) ** 2 - margins.kappa1_static
    if bool(jnp.any(r3 <= 0)) or bool(jnp.any(r2 <= 0)) or bool(jnp.any(jnp.stack([lam, P, K1]) <= FLOOR)):
        raise ValueError("from_gains: the gains do not satisfy the static conditions with these margins "
                         f"(κ₃ slack {r3}, κ₁-static slack {r2})")
    inv = _softplus_inv
    return RawParams(lam=inv(lam - FLOOR), P=inv(P - FLOOR), K1=inv(K1 - FLOOR), K2=inv(r2), K3=inv(r3),
                     K4=inv(jnp.maximum(K4, 1e-12)))


def initial_raw(gains: Gains, margins: Margins = Margins(), envelope=None) -> RawParams:
    """Raw parameters of ``gains``; with ``envelope`` (k, t_f), those become trainable too."""
    raw = from_gains(gains, margins)
    if envelope is None:
        return raw
    k, tf = envelope
    return RawParams(**{f: getattr(raw, f) for f in ("lam", "P", "K1", "K2", "K3", "K4")},
                     log_k=jnp.log(jnp.asarray(k)), log_tf=jnp.log(jnp.asarray(tf)))
