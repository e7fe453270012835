"""Ocean current (the paper's (34), docs/model.md §2).

Inertial velocity v_c = V_c(t) [cos β, sin β, 0], V_c = A sin(ω t + φ_c) + A; the paper has
A = 2 m/s, ω = 0.1 rad/s, φ_c = −π/2, β = 0 (along +x). In the body frame
ν_c = [R(Θ)ᵀ v_c; 0, 0, 0] and, exactly, ν̇_c = [Rᵀ v̇_c − S(ω_b) Rᵀ v_c; 0, 0, 0].
"""

from __future__ import annotations

import math

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from .kinematics import attitude
from .linalg import cross, matvec, transpose

PAPER_AMPLITUDE = 2.0  # m/s, the paper's literal (infeasible) current
FEASIBLE_AMPLITUDE = 0.25  # m/s, docs/model.md §2
PAPER_OMEGA = 0.1  # rad/s
PAPER_PHASE = -math.pi / 2.0


@pytree_dataclass
class OceanCurrent:
    amplitude: jnp.ndarray  # A, m/s (speed ranges over [0, 2A])
    omega: jnp.ndarray  # rad/s
    phase: jnp.ndarray  # rad
    heading: jnp.ndarray  # β, rad, direction in the horizontal NED plane


def paper_current(amplitude=PAPER_AMPLITUDE, dtype=None) -> OceanCurrent:
    f = lambda x: jnp.asarray(x, dtype=dtype or jnp.result_type(float))
    return OceanCurrent(f(amplitude), f(PAPER_OMEGA), f(PAPER_PHASE), f(0.0))


def inertial_current(current: OceanCurrent, t):
    """v_c(t) and v̇_c(t) in NED (3-vectors)."""
    A, w = current.amplitude, current.omega
    speed = A * jnp.sin(w * t + current.phase) + A
    accel = A * w * jnp.cos(w * t + current.phase)
    direction = jnp.stack(
        [jnp.cos(current.heading), jnp.sin(current.heading), jnp.zeros_like(current.heading)]
    )
    return speed * direction, accel * direction


def body_current(current: OceanCurrent, t, eta, nu):
    """ν_c and ν̇_c (6-vectors) at the vehicle's attitude and angular rate."""
    return body_frame_current(*inertial_current(current, t), attitude(eta), nu)


def body_frame_current(v_c, v_c_dot, att, nu):
    """ν_c = [Rᵀ v_c; 0] and ν̇_c = [Rᵀ v̇_c − S(ω_b) Rᵀ v_c; 0] from the inertial current
    (``att``: the pose's ``kinematics.attitude``)."""
    Rt = transpose(att.R)
    lin = matvec(Rt, v_c)
    lin_dot = matvec(Rt, v_c_dot) - cross(nu[3:6], lin)
    zero = jnp.zeros_like(lin)
    return jnp.concatenate([lin, zero]), jnp.concatenate([lin_dot, zero])
