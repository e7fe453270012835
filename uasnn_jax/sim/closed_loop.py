"""The closed-loop vector field: the vehicle under any ``Controller``, one RK4 stage (docs/model.md §5, §8).

Integrated state ``LoopState``: the vehicle's η, ν and the controller's flow state (TSPPC: z_D, ∫s, so
24 numbers); the controller's held state (TSPPC: z_a) is constant within a step and advanced once per
step by the rollout (``advance_held``, docs/model.md §5). The controller sees ``Plant``, ``Reference``
and ``DesignModel`` (``control.interface``); the true vehicle, the faults and the current act here.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..control.controller import apply_input_matrix, nominal_drift
from ..control.envelope import band, branch
from ..control.interface import Command, DesignModel, LawState, Plant, Reference
from ..control.trajectory import desired_pose
from ..control.transform import clamp_to_band, transform_inv
from ..physics.current import body_frame_current
from ..physics.kinematics import attitude
from ..physics.linalg import matvec
from ..physics.thrusters import on_thrusters, saturate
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
    """The state RK4 integrates (each (6,), or (6, B) for a batch): the vehicle's η and ν and the
    controller's ``flow`` state (``LawState.flow``); its time derivative has the same type."""

    eta: jnp.ndarray  # pose η
    nu: jnp.ndarray  # body velocity ν
    law: Any = None  # the controller's integrated state (TSPPC: z_D of (24) and ∫ s dt)


@pytree_dataclass
class StageOutput:
    """Everything the loop computes at one (t, state) besides the state's derivative: the reference, the
    error against the prescribed envelope (the specification every controller is scored by), the
    thrusts, the lumped uncertainty and the faults, and the law's own ``record``."""

    eta_d: jnp.ndarray
    e: jnp.ndarray  # η − η_d (unclamped)
    rho: jnp.ndarray
    u: jnp.ndarray  # (8,) commanded
    u_c: jnp.ndarray  # (8,) saturated
    D: jnp.ndarray  # the lumped uncertainty of (20) the nominal model leaves: ë − G − H u_c
    k_fault: jnp.ndarray  # (8,)
    law: Any  # the controller's ``Command.record``


def design_model(sc, const: LoopConstants) -> DesignModel:
    """What the scenario lets a controller know (``control.interface.DesignModel``)."""
    return DesignModel(nominal=sc.nominal, m0=const.m0, B0=sc.B0, B0_pinv=const.B0_pinv, u_max=sc.u_max,
                       lo=const.lo, hi=const.hi, sigma=sc.sigma, aux_enabled=sc.aux_enabled,
                       aux_variant=sc.aux_variant)


def measure(t, eta, nu) -> Plant:
    """The measured state and its kinematics (every sin/cos of the stage, once)."""
    att = attitude(eta)
    return Plant(t=t, eta=eta, nu=nu, att=att, eta_dot=att.J_apply(nu), J_dot_nu=att.J_dot_apply(nu))


def reference(sig: TimeSignals, like) -> Reference:
    """The time signals a controller may see; a signal shared by the batch (batch axis 1) is
    broadcast to ``like``."""
    full = lambda a: jnp.broadcast_to(a, like.shape)
    return Reference(eta_d=full(sig.eta_d), eta_d_dot=sig.eta_d_dot, eta_d_ddot=sig.eta_d_ddot, rho=full(sig.rho),
                     rho_dot=sig.rho_dot, rho_ddot=sig.rho_ddot)


def closed_loop_rhs(t, x: LoopState, held, sc, controller, const: LoopConstants, sig: TimeSignals | None = None):
    """The state's derivative (η̇, ν̇, the law's flow) and the stage's outputs under ``controller``
    (``held``: its held state). ``sig``: the time-only signals at ``t`` (``signals.tabulate``),
    evaluated here when not given."""
    sig = signals_at(sc, t) if sig is None else sig
    plant = measure(t, x.eta, x.nu)
    ref = reference(sig, x.eta)
    model = design_model(sc, const)
    cmd = controller.command(plant, ref, LawState(flow=x.law, held=held), model)
    u_c = saturate(cmd.u, sc.u_max)

    att, nu = plant.att, x.nu
    k_fault = jnp.broadcast_to(on_thrusters(sc.fault, sig.k_slot), u_c.shape)
    tau = matvec(sc.B0, (1.0 - k_fault) * u_c)
    nu_c, nu_c_dot = body_frame_current(sig.v_c, sig.v_c_dot, att, nu)
    nu_dot = acceleration(sc.truth, att, nu, tau, nu_c, nu_c_dot)
    G = nominal_drift(sc.nominal, const.m0, att, nu, plant.J_dot_nu, ref.eta_d_ddot)
    H_u_c = apply_input_matrix(sc.B0, const.m0, att, u_c)
    D = att.J_apply(nu_dot) + plant.J_dot_nu - ref.eta_d_ddot - G - H_u_c

    x_dot = LoopState(eta=plant.eta_dot, nu=nu_dot, law=cmd.flow_dot)
    out = StageOutput(eta_d=ref.eta_d, e=x.eta - ref.eta_d, rho=ref.rho, u=cmd.u, u_c=u_c, D=D, k_fault=k_fault,
                      law=cmd.record)
    return x_dot, out


def transformed_error(out: StageOutput, const: LoopConstants):
    """ε = S⁻¹(z) of (15) at a stage, z = e/ρ clamped into the band (the arithmetic of TSPPC's
    ``_error``): the specification's transformed error, whatever the controller. Evaluated once per step
    from the first stage's outputs, not in the vector field, whose four stages would each pay its
    logarithms."""
    z = clamp_to_band(out.e / out.rho, const.lo, const.hi) * out.rho / out.rho
    return transform_inv(z, const.lo, const.hi)


def initial_state(sc, controller, const: LoopConstants):
    """(the integrated state at t = 0, the controller's held state): η₀, ν₀ and ``controller.init``."""
    t0 = jnp.zeros_like(sc.dt)
    plant = measure(t0, sc.eta0, sc.nu0)
    law = controller.init(plant, reference(signals_at(sc, t0), sc.eta0), design_model(sc, const))
    return LoopState(sc.eta0, sc.nu0, law.flow), law.held


def advance_held(controller, held, sc, const: LoopConstants, x: LoopState, t, out: StageOutput, dt):
    """The controller's held state after the step from ``x`` at ``t`` (its first stage's ``out``)."""
    cmd = Command(u=out.u, record=out.law)
    return controller.advance(LawState(flow=x.law, held=held), measure(t, x.eta, x.nu), cmd,
                              design_model(sc, const), dt)
