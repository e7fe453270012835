"""TSPPC (the paper's (20), (23)–(25), docs/model.md §5) and the PPC baseline (docs/model.md §6),
as the ``Controller`` whose parameters are the ``Gains`` of Table 4.

The baseline is the same law with the exponential envelope (3) and the auxiliary system
switched off (``aux_enabled`` false: K₄ z_a dropped, z_a ≡ 0); both are scenario data, not branches.
``CONTROLLERS`` names the four variants a scenario can be built for. A law without an envelope of its
own (``control.pid``, ``control.sliding_mode``) flies a ``"tsppc"`` scenario, whose envelope (5) is then
its specification only.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..physics.linalg import matvec
from ..physics.thrusters import saturate
from ..physics.vehicle import passive_force
from .interface import Command, Controller, DesignModel, LawState, Plant, Reference
from .lyapunov import kappa1, kappa2, kappa3
from .transform import clamp_to_band, error_state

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


def input_matrix_norm2(B0, m0, att):
    """‖H‖²_F without forming H: with X = M₀⁻¹B₀ split into its force rows X₁ and moment rows X₂,
    ‖H‖²_F = ‖R X₁‖²_F + ‖T X₂‖²_F = ‖X₁‖²_F + Σ_kl (TᵀT)_kl (X₂X₂ᵀ)_kl (R is orthogonal). One number
    per scenario from the attitude's six sines and cosines, where the 6×8 H repeats them 48 times."""
    X = B0 / m0[:, None]
    X1, X2 = X[:3], X[3:]
    T = att.T
    TtT = jnp.sum(T[:, :, None] * T[:, None, :], axis=0)  # (3, 3, *batch)
    G = jnp.sum(X2[:, None] * X2[None, :], axis=2)  # X₂X₂ᵀ, (3, 3, *batch)
    return jnp.sum(X1**2, axis=(0, 1)) + jnp.sum(TtT * G, axis=(0, 1))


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
    return auxiliary_step(z_a, matvec(H, delta_u), jnp.sum(H**2, axis=(0, 1)), delta_u, K3, sigma, dt, aux_enabled,
                          aux_variant)


def auxiliary_step(z_a, H_du, H_norm2, delta_u, K3, sigma, dt, aux_enabled, aux_variant):
    """``auxiliary_update`` from H Δu and ‖H‖²_F (``apply_input_matrix``, ``input_matrix_norm2``)."""
    norm2 = jnp.sum(z_a**2, axis=0)
    active = norm2 >= sigma**2
    safe_norm2 = jnp.where(active, norm2, 1.0)
    c = H_norm2 * jnp.sum(delta_u**2, axis=0) / (2.0 * safe_norm2)
    implicit = (z_a - dt * H_du) / (1.0 + dt * (K3 + c))
    below = jnp.where(aux_variant, z_a - dt * H_du, z_a)
    updated = jnp.where(active, implicit, below)
    return jnp.where(aux_enabled, updated, z_a)


def initial_aux_state(sigma, aux_enabled, like):
    """z_a(0) = (2σ/√6)(1, …, 1) (Remark 7), or 0 without the auxiliary system."""
    return jnp.where(aux_enabled, jnp.ones_like(like) * (2.0 * sigma / jnp.sqrt(6.0)), 0.0)


def stiffness_indicator(dt, r, gains):
    """dt · max_i r_i max(K₁ᵢ, K₂ᵢ, λᵢ): the fastest rate of the observer and s-loops times dt
    (docs/model.md §4), per scenario."""
    return dt * jnp.max(r * jnp.maximum(jnp.maximum(gains.K1, gains.K2), gains.lam), axis=0)


@pytree_dataclass
class ObserverState:
    """TSPPC's integrated state: the observer's z_D of (24) and ∫ s dt."""

    z_D: jnp.ndarray
    I_s: jnp.ndarray


@pytree_dataclass
class TSPPCRecord:
    """What TSPPC reports at a step's start: s, r, ṙ of (16)–(18), the estimate D̂ of (24), z_a."""

    s: jnp.ndarray
    r: jnp.ndarray
    r_dot: jnp.ndarray
    D_hat: jnp.ndarray
    z_a: jnp.ndarray


@pytree_dataclass
class TSPPCMetrics:
    """TSPPC's running reductions: Σ (D − D̂)² after the observer window's start, the minima of the
    κ's of (26) (κ₃ is constant), and max ‖z_a‖."""

    observer_sq: jnp.ndarray  # (6,)
    kappa1_min: jnp.ndarray
    kappa2_min: jnp.ndarray
    kappa3: jnp.ndarray
    za_norm_max: jnp.ndarray


def _error(gains, plant: Plant, ref: Reference, model: DesignModel):
    """The transformed error (16)–(18) of the error clamped into the band (docs/model.md §4)."""
    e = plant.eta - ref.eta_d
    e_dot = plant.eta_dot - ref.eta_d_dot
    e_c = clamp_to_band(e / ref.rho, model.lo, model.hi) * ref.rho
    return error_state(e_c, e_dot, ref.rho, ref.rho_dot, ref.rho_ddot, model.lo, model.hi, gains.lam)


class PrescribedPerformance(Controller):
    """TSPPC and PPC (which of them is the scenario's envelope kind and flags): the law (25) with the
    observer (24), integrated with the vehicle, and the auxiliary system (23), advanced once per step."""

    NONNEGATIVE = ("K4",)

    def init(self, plant, ref, model):
        """z_D(0) = −K₁ s(0), ∫s = 0, so that D̂(0) = 0; z_a(0) of Remark 7 (docs/model.md §5)."""
        err = _error(self, plant, ref, model)
        zero = jnp.zeros_like(plant.eta)
        return LawState(flow=ObserverState(z_D=-self.K1 * err.s, I_s=zero),
                        held=initial_aux_state(model.sigma, model.aux_enabled, plant.eta))

    def command(self, plant, ref, state, model):
        err = _error(self, plant, ref, model)
        z_D, I_s = state.flow.z_D, state.flow.I_s
        G = nominal_drift(model.nominal, model.m0, plant.att, plant.nu, plant.J_dot_nu, ref.eta_d_ddot)
        D_hat = observer_estimate(self, z_D, err.s, I_s)
        u = control_law(self, err, G, D_hat, state.held, model.aux_enabled, model.B0_pinv, model.m0, plant.att)
        H_u_c = apply_input_matrix(model.B0, model.m0, plant.att, saturate(u, model.u_max))
        z_D_dot = observer_rhs(self, err, z_D, I_s, G, H_u_c)
        return Command(u=u, flow_dot=ObserverState(z_D=z_D_dot, I_s=err.s),
                       record=TSPPCRecord(s=err.s, r=err.r, r_dot=err.r_dot, D_hat=D_hat, z_a=state.held))

    def advance(self, state, plant, command, model, dt):
        """(23) with H, Δu = u − u_c and z_a at the step's start."""
        delta_u = command.u - saturate(command.u, model.u_max)
        return auxiliary_step(state.held, apply_input_matrix(model.B0, model.m0, plant.att, delta_u),
                              input_matrix_norm2(model.B0, model.m0, plant.att), delta_u, self.K3, model.sigma, dt,
                              model.aux_enabled, model.aux_variant)

    def stiffness(self, dt, record):
        return stiffness_indicator(dt, record.r, self)

    def initial_metrics(self, like):
        zero = jnp.zeros(like.shape, like.dtype)
        inf = jnp.full(like.shape, jnp.inf, like.dtype)
        return TSPPCMetrics(observer_sq=jnp.zeros((6,) + like.shape, like.dtype), kappa1_min=inf, kappa2_min=inf,
                            kappa3=kappa3(self) + zero, za_norm_max=zero)

    def accumulate(self, m, obs, cfg, valid):
        rec = obs.law
        keep = lambda new, old: jnp.where(valid, new, old)
        return TSPPCMetrics(
            observer_sq=m.observer_sq + jnp.where(valid & (obs.t >= cfg.observer_t0), (obs.D - rec.D_hat) ** 2, 0.0),
            kappa1_min=keep(jnp.minimum(m.kappa1_min, kappa1(self, rec.r, rec.r_dot)), m.kappa1_min),
            kappa2_min=keep(jnp.minimum(m.kappa2_min, kappa2(self, rec.r, cfg.mu2)), m.kappa2_min),
            kappa3=m.kappa3,
            za_norm_max=keep(jnp.maximum(m.za_norm_max, jnp.sqrt(jnp.sum(rec.z_a**2, axis=0))), m.za_norm_max),
        )
