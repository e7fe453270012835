"""TSPPC (the paper's (20), (23)–(25), docs/model.md §5) and the PPC baseline (docs/model.md §6).

The baseline is the same law with the exponential envelope (3) and the auxiliary system
switched off (``aux_enabled`` false: K₄ z_a dropped, z_a ≡ 0); both are data, not branches.
``CONTROLLERS`` names the four variants a scenario can fly.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from ..physics.linalg import matvec
from ..physics.vehicle import passive_force

SIGMA = 1e-3  # σ of (23), docs/model.md §5 default


@dataclasses.dataclass(frozen=True)
class ControllerKind:
    """Which envelope and which auxiliary system a controller uses (scenario data flags)."""

    finite_time: bool  # envelope (5)–(6); else the traditional (3)
    aux_enabled: bool  # the auxiliary system (23) and the K₄ z_a term of (25)
    aux_variant: bool  # below σ, ż_a = −HΔu instead of 0 (docs/model.md §5's documented variant)
    description: str


CONTROLLERS = {
    "tsppc": ControllerKind(True, True, False, "TSPPC: envelope (5), auxiliary system (23)"),
    "tsppc_no_aux": ControllerKind(True, False, False, "TSPPC without (23) (the ablation)"),
    "tsppc_variant": ControllerKind(True, True, True, "TSPPC with the below-σ variant of (23)"),
    "ppc": ControllerKind(False, False, False, "traditional PPC: envelope (3), no auxiliary system"),
}


def nominal_drift(nominal, m0, att, nu, J_dot_nu, eta_d_ddot):
    """G of (20): G = J̇ ν − J M₀⁻¹ (C₀(ν)ν + D₀(ν)ν + g₀(η)) − η̈_d (M₀ = diag(m0)); ``att`` is the
    pose's ``kinematics.attitude``."""
    zero = jnp.zeros_like(nu)
    return J_dot_nu + att.J_apply(passive_force(nominal, att, nu, zero, zero) / m0) - eta_d_ddot


def input_matrix(B0, m0, att):
    """H of (20): H = J M₀⁻¹ B₀ (6×8)."""
    return att.J_apply_matrix(B0 / m0[:, None])


def apply_input_matrix(B0, m0, att, u):
    """H u without forming H."""
    return att.J_apply(matvec(B0, u) / m0)


def observer_estimate(gains, z_D, s, I_s):
    """(24) D̂ = z_D + K₁ s + P ∫s."""
    return z_D + gains.K1 * s + gains.P * I_s


def observer_rhs(gains, err, z_D, I_s, G, H_u_c):
    """(24) ż_D = −L z_D − L (G + H u_c + R⁻¹V + K₁ s + P ∫s), L = K₁ R."""
    L = gains.K1 * err.r
    return -L * z_D - L * (G + H_u_c + err.V / err.r + gains.K1 * err.s + gains.P * I_s)


def control_law(gains, err, G, D_hat, z_a, aux_enabled, B0_pinv, m0, att):
    """(25) u = H⁺ (−R⁻¹V − G − K₂ s − K₄ z_a − D̂), H⁺ = B₀⁺ M₀ J⁻¹ (minimum-norm)."""
    w = -err.V / err.r - G - gains.K2 * err.s - jnp.where(aux_enabled, gains.K4 * z_a, 0.0) - D_hat
    return matvec(B0_pinv, m0 * att.J_inv_apply(w))


def auxiliary_update(z_a, H, delta_u, K3, sigma, dt, aux_enabled, aux_variant):
    """One step of the auxiliary system (23), linearly implicit (docs/model.md §5).

    ‖z_a‖ ≥ σ:  z_a,i ← (z_a,i − dt (HΔu)_i) / (1 + dt (K₃,i + c)),  c = ‖H‖²‖Δu‖²/(2‖z_a‖²)
    ‖z_a‖ < σ:  unchanged (the paper), or z_a ← z_a − dt HΔu (the documented variant).
    ‖H‖ is the Frobenius norm. H, Δu, z_a are taken at the start of the step.
    """
    norm2 = jnp.sum(z_a**2, axis=0)
    active = norm2 >= sigma**2
    safe_norm2 = jnp.where(active, norm2, 1.0)
    H_du = matvec(H, delta_u)
    c = jnp.sum(H**2, axis=(0, 1)) * jnp.sum(delta_u**2, axis=0) / (2.0 * safe_norm2)
    implicit = (z_a - dt * H_du) / (1.0 + dt * (K3 + c))
    below = jnp.where(aux_variant, z_a - dt * H_du, z_a)
    updated = jnp.where(active, implicit, below)
    return jnp.where(aux_enabled, updated, z_a)


def initial_aux_state(sigma, aux_enabled, like):
    """z_a(0) = (2σ/√6)(1, …, 1) (Remark 7), or 0 without the auxiliary system."""
    return jnp.where(aux_enabled, jnp.ones_like(like) * (2.0 * sigma / jnp.sqrt(6.0)), 0.0)
