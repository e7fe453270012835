"""A PID baseline on the body-frame pose error, written only against ``control.interface``
(docs/controllers.md walks through it).

With e_b = J(η)⁻¹ (η − η_d) (the position error in the body frame and T(Θ)⁻¹ times the Euler-angle
error) and ė_b = ν − J(η)⁻¹ η̇_d (the body-velocity error), the commanded body acceleration is

    a = −K_p e_b − K_d ė_b − K_i ξ  [+ J⁻¹ (η̈_d − J̇ ν)  with ``feedforward``],

the thrusts u = B₀⁺ M₀ a (the minimum-norm allocation TSPPC uses), and the integral ξ is integrated
with the vehicle with back-calculation anti-windup (Åström & Hägglund):

    ξ̇ = e_b − k_aw M₀⁻¹ B₀ (u_c − u) / K_i,   u_c = sat(u),

so that while a thruster saturates, ξ moves to make K_i ξ follow what the thrusters deliver. The gains
are accelerations per unit error (K_p in 1/s², K_d in 1/s, K_i in 1/s³), the nominal mass turning them
into forces, so one set suits every axis's inertia.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass, static_field
from ..physics.linalg import matvec
from ..physics.thrusters import saturate
from .interface import Command, Controller, LawState, per_axis

PID_DEFAULTS = dict(Kp=1.0, Ki=0.05, Kd=2.0, k_aw=1.0)  # the start of tuning: ζ = 1, ω = 1 rad/s per axis


@pytree_dataclass
class PIDRecord:
    e_body: jnp.ndarray  # e_b
    xi: jnp.ndarray  # ∫ e_b (with anti-windup)


@pytree_dataclass
class PID(Controller):
    """PID with back-calculation anti-windup; parameters per axis (6,)."""

    Kp: jnp.ndarray  # 1/s²
    Ki: jnp.ndarray  # 1/s³
    Kd: jnp.ndarray  # 1/s
    k_aw: jnp.ndarray  # anti-windup gain (dimensionless)
    feedforward: bool = static_field(default=True)

    NONNEGATIVE = ("k_aw",)

    def init(self, plant, ref, model):
        return LawState(flow=jnp.zeros_like(plant.eta))

    def command(self, plant, ref, state, model):
        att, xi = plant.att, state.flow
        e_body = att.J_inv_apply(plant.eta - ref.eta_d)
        e_body_dot = plant.nu - att.J_inv_apply(ref.eta_d_dot)
        a = -self.Kp * e_body - self.Kd * e_body_dot - self.Ki * xi
        if self.feedforward:  # static: part of the controller's type, not a traced branch
            a = a + att.J_inv_apply(ref.eta_d_ddot - plant.J_dot_nu)
        u = matvec(model.B0_pinv, model.m0 * a)
        excess = matvec(model.B0, saturate(u, model.u_max) - u) / model.m0
        xi_dot = e_body - self.k_aw * excess / self.Ki  # K_i ξ moves towards what the thrusters deliver
        return Command(u=u, flow_dot=xi_dot, record=PIDRecord(e_body=e_body, xi=xi))


def pid_gains(dtype=None, **values) -> PID:
    """A PID from scalars or 6-vectors (missing ones from ``PID_DEFAULTS``)."""
    return per_axis(PID, dtype, **{**PID_DEFAULTS, **values})
