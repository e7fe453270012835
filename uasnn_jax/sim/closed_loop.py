"""The closed-loop vector field: vehicle + TSPPC/PPC, one RK4 stage (docs/model.md §5, §8).

Integrated state ``LoopState`` (η, ν, z_D, I_s: 24 numbers); z_a is held constant within a
step and advanced once per step by the rollout (docs/model.md §5).
"""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..control.controller import (apply_input_matrix, control_law, input_matrix, nominal_drift,
                                  observer_estimate, observer_rhs)
from ..control.envelope import band, branch
from ..control.trajectory import desired_pose
from ..control.transform import clamp_to_band, error_state
from ..physics.current import body_frame_current
from ..physics.kinematics import attitude
from ..physics.linalg import matvec
from ..physics.thrusters import saturate
from ..physics.vehicle import acceleration, mass_diagonal
from .signals import TimeSignals, signals_at


@pytree_dataclass
class LoopConstants:
    """What a rollout computes once from its scenario."""

    m0: jnp.ndarray  # (6,) diagonal of the nominal M₀
    B0_pinv: jnp.ndarray  # B₀ᵀ (B₀ B₀ᵀ)⁻¹
    lo: jnp.ndarray  # (6,) band of z = e/ρ, (4)
    hi: jnp.ndarray
    sign0: jnp.ndarray  # (6,) branch of (4): the sign of e(0)
    first_onset: jnp.ndarray  # () the earliest onset of a fault with severity > 0 (inf: no fault)


def loop_constants(sc) -> LoopConstants:
    B0 = sc.B0
    t0 = jnp.zeros_like(sc.dt)
    e0 = sc.eta0 - desired_pose(sc.trajectory, t0)
    lo, hi = band(sc.envelope, e0)
    return LoopConstants(
        m0=mass_diagonal(sc.nominal),
        B0_pinv=B0.T @ jnp.linalg.inv(B0 @ B0.T),
        lo=lo,
        hi=hi,
        sign0=branch(e0),
        first_onset=jnp.min(jnp.where(sc.fault.severity > 0, sc.fault.onset, jnp.inf), axis=0),
    )


@pytree_dataclass
class LoopState:
    """The state RK4 integrates (each (6,), or (6, B) for a batch); its time derivative has
    the same type."""

    eta: jnp.ndarray  # pose η
    nu: jnp.ndarray  # body velocity ν
    z_D: jnp.ndarray  # observer state of (24)
    I_s: jnp.ndarray  # ∫ s dt


@pytree_dataclass
class StageOutput:
    """Everything the loop computes at one (t, state) besides the state's derivative."""

    eta_d: jnp.ndarray
    e: jnp.ndarray  # η − η_d (unclamped)
    rho: jnp.ndarray
    epsilon: jnp.ndarray
    s: jnp.ndarray
    r: jnp.ndarray
    r_dot: jnp.ndarray
    u: jnp.ndarray  # (8,) commanded
    u_c: jnp.ndarray  # (8,) saturated
    D: jnp.ndarray  # true lumped uncertainty, ë − G − H u_c
    D_hat: jnp.ndarray
    k_fault: jnp.ndarray  # (8,)


def closed_loop_rhs(t, x: LoopState, z_a, sc, gains, const: LoopConstants, sig: TimeSignals | None = None):
    """The state's derivative (η̇, ν̇, ż_D, s) and the stage's outputs. ``sig``: the time-only
    signals at ``t`` (``signals.tabulate``), evaluated here when not given."""
    sig = signals_at(sc, t) if sig is None else sig
    eta, nu, z_D, I_s = x.eta, x.nu, x.z_D, x.I_s
    full = lambda a, like: jnp.broadcast_to(a, like.shape)  # a signal shared by the batch has batch axis 1
    eta_d, eta_d_dot, eta_d_ddot = full(sig.eta_d, eta), sig.eta_d_dot, sig.eta_d_ddot
    rho, rho_dot, rho_ddot = full(sig.rho, eta), sig.rho_dot, sig.rho_ddot
    att = attitude(eta)  # every sin/cos of the stage, once
    eta_dot = att.J_apply(nu)
    J_dot_nu = att.J_dot_apply(nu)
    e = eta - eta_d
    e_dot = eta_dot - eta_d_dot
    e_c = clamp_to_band(e / rho, const.lo, const.hi) * rho
    err = error_state(e_c, e_dot, rho, rho_dot, rho_ddot, const.lo, const.hi, gains.lam)

    G = nominal_drift(sc.nominal, const.m0, att, nu, J_dot_nu, eta_d_ddot)
    D_hat = observer_estimate(gains, z_D, err.s, I_s)
    u = control_law(gains, err, G, D_hat, z_a, sc.aux_enabled, const.B0_pinv, const.m0, att)
    u_c = saturate(u, sc.u_max)
    H_u_c = apply_input_matrix(sc.B0, const.m0, att, u_c)
    z_D_dot = observer_rhs(gains, err, z_D, I_s, G, H_u_c)

    k_fault = full(sig.k_fault, u_c)
    tau = matvec(sc.B0, (1.0 - k_fault) * u_c)
    nu_c, nu_c_dot = body_frame_current(sig.v_c, sig.v_c_dot, att, nu)
    nu_dot = acceleration(sc.truth, att, nu, tau, nu_c, nu_c_dot)
    D = att.J_apply(nu_dot) + J_dot_nu - eta_d_ddot - G - H_u_c

    x_dot = LoopState(eta=eta_dot, nu=nu_dot, z_D=z_D_dot, I_s=err.s)
    out = StageOutput(eta_d, e, rho, err.epsilon, err.s, err.r, err.r_dot, u, u_c, D, D_hat, k_fault)
    return x_dot, out


def aux_input_matrix(sc, const: LoopConstants, x: LoopState):
    """H = J M₀⁻¹ B₀ at a step's start: the z_a update of (23) needs it once per step."""
    return input_matrix(sc.B0, const.m0, attitude(x.eta))


def initial_state(sc, gains, const: LoopConstants) -> LoopState:
    """(η₀, ν₀, z_D(0) = −K₁ s(0), I_s = 0) so that D̂(0) = 0 (docs/model.md §5)."""
    zero = jnp.zeros_like(sc.eta0)
    x = LoopState(sc.eta0, sc.nu0, zero, zero)
    _, out = closed_loop_rhs(jnp.zeros_like(sc.dt), x, zero, sc, gains, const)
    return LoopState(sc.eta0, sc.nu0, -gains.K1 * out.s, zero)
