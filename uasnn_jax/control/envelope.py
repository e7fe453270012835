"""Performance envelopes: the traditional (3) and the paper's finite-time (5)–(6).

(3)  ρ(t) = (ρ₀ − ρ_∞) e^{−kt} + ρ_∞.
(5)  ρ(t) = a₁ + a₂ sin(πt/2t_f) + a₃ cos(πt/2t_f) + a₄ e^{−kt} for t ≤ t_f, ρ_∞ after,
(6)  a₀ = 2 t_f k/π, a₄ = (ρ₀ − ρ_∞)/(1 − (a₀² + a₀ + 1) e^{−k t_f}),
     a₁ = ρ₀ + (a₀ e^{−k t_f} − 1) a₄, a₂ = a₀² a₄ e^{−k t_f}, a₃ = −a₀ a₄ e^{−k t_f}.
ρ̇ and ρ̈ are the autodiff derivatives of the same functions.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .._pytree import pytree_dataclass

# Table 3
RHO0, RHO_INF, RATE, TF_TABLE3, DELTA = 1.8, 0.011, 0.08, 80.0, 0.0
TF_FAST = 20.0  # the `tf20` preset: the text's "converge within 20 s"
ENVELOPE_PRESETS = {"table3": TF_TABLE3, "tf20": TF_FAST}


def exponential_envelope(t, rho0, rho_inf, k):
    """(3)."""
    return (rho0 - rho_inf) * jnp.exp(-k * t) + rho_inf


def finite_time_coefficients(rho0, rho_inf, k, tf):
    """(6): (a₁, a₂, a₃, a₄)."""
    a0 = 2.0 * tf * k / math.pi
    decay = jnp.exp(-k * tf)
    a4 = (rho0 - rho_inf) / (1.0 - (a0**2 + a0 + 1.0) * decay)
    return rho0 + (a0 * decay - 1.0) * a4, a0**2 * a4 * decay, -a0 * a4 * decay, a4


def finite_time_envelope(t, rho0, rho_inf, k, tf):
    """(5), C² at t_f, equal to ρ_∞ after t_f."""
    a1, a2, a3, a4 = finite_time_coefficients(rho0, rho_inf, k, tf)
    tc = jnp.minimum(t, tf)  # keeps the unused branch tame for gradients
    x = math.pi * tc / (2.0 * tf)
    inside = a1 + a2 * jnp.sin(x) + a3 * jnp.cos(x) + a4 * jnp.exp(-k * tc)
    return jnp.where(t <= tf, inside, rho_inf * jnp.ones_like(inside))


@pytree_dataclass
class Envelope:
    """Per-axis envelope parameters (each (6,)) and the kind, as data.

    ``finite_time`` (bool) selects (5), else (3); ``delta`` is δ of (4).
    """

    rho0: jnp.ndarray
    rho_inf: jnp.ndarray
    k: jnp.ndarray
    tf: jnp.ndarray
    delta: jnp.ndarray
    finite_time: jnp.ndarray  # () bool


def paper_envelope(preset="table3", finite_time=True, dtype=None, delta=DELTA) -> Envelope:
    """Table 3 (``table3``: t_f = 80 s) or the ``tf20`` preset; ``finite_time=False`` gives (3); ``delta``:
    δ of (4) (Table 3's 0 unless given)."""
    if preset not in ENVELOPE_PRESETS:
        raise ValueError(f"envelope: unknown preset {preset!r}; choose one of {sorted(ENVELOPE_PRESETS)}")
    f = lambda x: jnp.full((6,), x, dtype=dtype or jnp.result_type(float))
    return Envelope(f(RHO0), f(RHO_INF), f(RATE), f(ENVELOPE_PRESETS[preset]), f(delta),
                    jnp.asarray(finite_time, dtype=bool))


def envelope_value(env: Envelope, t):
    """ρ(t) (6,)."""
    ft = finite_time_envelope(t, env.rho0, env.rho_inf, env.k, env.tf)
    ex = exponential_envelope(t, env.rho0, env.rho_inf, env.k)
    return jnp.where(env.finite_time, ft, ex)


def envelope(env: Envelope, t):
    """(ρ, ρ̇, ρ̈) at time t, by nested jvp of ``envelope_value``."""
    one = jnp.ones_like(t)
    value = lambda tt: envelope_value(env, tt)
    (rho, rho_dot), (_, rho_ddot) = jax.jvp(lambda tt: jax.jvp(value, (tt,), (one,)), (t,), (one,))
    return rho, rho_dot, rho_ddot


def branch(e0):
    """The branch of (4) for each axis: +1 if e_i(0) ≥ 0, −1 otherwise."""
    return jnp.where(e0 >= 0, 1.0, -1.0)


def band(env: Envelope, e0):
    """Bounds (lo, hi) of z = e/ρ from (4), the branch fixed by the sign of e(0):
    (−δ, 1) if e_i(0) ≥ 0, (−1, δ) otherwise."""
    positive = branch(e0) > 0
    one = jnp.ones_like(env.delta)
    return jnp.where(positive, -env.delta, -one), jnp.where(positive, one, env.delta)
