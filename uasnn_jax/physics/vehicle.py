"""The vehicle: Fossen's 6-DOF model with ocean current (docs/model.md §2, the paper's (1)–(2)).

    M_RB ν̇ + M_A ν̇_r + C_RB(ν) ν + C_A(ν_r) ν_r + D(ν_r) ν_r + g(η) = τ,   ν_r = ν − ν_c.

The same functions serve the truth model (perturbed parameters, current) and the
controller's nominal model (nominal parameters, no current).
"""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass, replace
from .kinematics import Attitude, skew
from .linalg import cross, matvec, transpose

# Table 1 and Table 2 of the paper, rows mapped to (u, v, w, p, q, r) as docs/model.md §2 says:
# the table lists surge, lateral, heave, yaw, roll, pitch.
ADDED_MASS = (22.1, 31.2, 36.2, 37.9, 43.5, 35.4)  # X_u̇, Y_v̇, Z_ẇ, K_ṗ, M_q̇, N_ṙ
LINEAR_DAMPING = (36.5, 74.1, 103.1, 50.1, 68.9, 53.2)
QUADRATIC_DAMPING = (19.7, 42.7, 48.2, 64.7, 87.6, 78.2)
INERTIA = (44.0, 76.0, 71.0)  # I_x, I_y, I_z about the CG, products of inertia 0
MASS = 200.0  # kg: not in the paper, docs/model.md §2 default
METACENTRIC_HEIGHT = 0.02  # BG in m: not in the paper, docs/model.md §2 default
GRAVITY = 9.81  # m/s²


@pytree_dataclass
class VehicleParams:
    """Rigid-body and hydrodynamic coefficients (all positive; W = B = m g, r_g = 0)."""

    mass: jnp.ndarray  # ()
    inertia: jnp.ndarray  # (3,) I_x, I_y, I_z
    added_mass: jnp.ndarray  # (6,) diagonal of M_A (positive numbers, Fossen's −X_u̇ …)
    damping_linear: jnp.ndarray  # (6,) diagonal of D_L
    damping_quadratic: jnp.ndarray  # (6,) diagonal of D_Q
    bg: jnp.ndarray  # () metacentric height BG, r_b = (0, 0, −BG)
    gravity: jnp.ndarray  # ()


def nominal_vehicle(dtype=None) -> VehicleParams:
    """The paper's vehicle (Tables 1–2) with this project's defaults for m and BG (docs/model.md §2)."""
    f = lambda x: jnp.asarray(x, dtype=dtype or jnp.result_type(float))
    return VehicleParams(
        mass=f(MASS),
        inertia=f(INERTIA),
        added_mass=f(ADDED_MASS),
        damping_linear=f(LINEAR_DAMPING),
        damping_quadratic=f(QUADRATIC_DAMPING),
        bg=f(METACENTRIC_HEIGHT),
        gravity=f(GRAVITY),
    )


def perturb(vehicle: VehicleParams, delta) -> VehicleParams:
    """Truth model: every coefficient times (1 + Δ) (docs/model.md §2; the paper's case is Δ = +0.2).

    ``delta`` is a scalar or a VehicleParams-shaped pytree of relative errors (its
    ``gravity`` entry is ignored: g is not a model coefficient).
    """
    if not isinstance(delta, VehicleParams):
        delta = VehicleParams(*([delta] * 7))
    scale = lambda p, d: p * (1.0 + d)
    return replace(
        vehicle,
        mass=scale(vehicle.mass, delta.mass),
        inertia=scale(vehicle.inertia, delta.inertia),
        added_mass=scale(vehicle.added_mass, delta.added_mass),
        damping_linear=scale(vehicle.damping_linear, delta.damping_linear),
        damping_quadratic=scale(vehicle.damping_quadratic, delta.damping_quadratic),
        bg=scale(vehicle.bg, delta.bg),
    )


def rigid_body_mass_diagonal(vehicle: VehicleParams):
    """Diagonal of M_RB = diag(m, m, m, I_x, I_y, I_z) (about the CG, products of inertia 0)."""
    m = vehicle.mass
    return jnp.concatenate([jnp.stack([m, m, m]), vehicle.inertia])


def mass_diagonal(vehicle: VehicleParams):
    """Diagonal of M = M_RB + M_A. With r_g = 0 and a diagonal M_A (docs/model.md §2), M is diagonal,
    so the simulator stores it as a 6-vector and divides instead of inverting."""
    return rigid_body_mass_diagonal(vehicle) + vehicle.added_mass


def coriolis(M, nu):
    """C(ν) from a 6×6 mass matrix M (Fossen 2021, eq 3.63; PythonVehicleSimulator m2c).

    C = [[0, −S(M₁₁ν₁ + M₁₂ν₂)], [−S(M₁₁ν₁ + M₁₂ν₂), −S(M₂₁ν₁ + M₂₂ν₂)]] with M
    symmetrised first; C is skew-symmetric, so νᵀ C(ν) ν = 0.
    """
    a, b = _momenta(M, nu)
    Sa, Sb = skew(a), skew(b)
    Z = jnp.zeros_like(Sa)
    return jnp.concatenate(
        [jnp.concatenate([Z, -Sa], axis=1), jnp.concatenate([-Sa, -Sb], axis=1)], axis=0
    )


def _momenta(M, nu):
    """a = M₁₁ν₁ + M₁₂ν₂, b = M₂₁ν₁ + M₂₂ν₂ of the symmetrised 6×6 M."""
    p = matvec(0.5 * (M + transpose(M)), nu)
    return p[:3], p[3:]


def coriolis_force(m_diag, nu):
    """C(ν) ν without forming C, for a diagonal mass matrix diag(m_diag):
    [ν₂ × a; ν₁ × a + ν₂ × b] with a, b the momenta of ``coriolis``."""
    p = m_diag * nu
    a, b = p[:3], p[3:]
    nu1, nu2 = nu[:3], nu[3:]
    return jnp.concatenate([cross(nu2, a), cross(nu1, a) + cross(nu2, b)])


def damping_force(vehicle: VehicleParams, nu_r):
    """D(ν_r) ν_r with D(ν_r) = D_L + D_Q |ν_r| (diagonal)."""
    return (vehicle.damping_linear + vehicle.damping_quadratic * jnp.abs(nu_r)) * nu_r


def restoring_force(vehicle: VehicleParams, att: Attitude):
    """g(η) for W = B = m g, r_g = 0, r_b = (0, 0, −BG) (Fossen 2021, eq 4.6); ``att`` is the
    pose's ``kinematics.attitude``."""
    moment = vehicle.bg * vehicle.mass * vehicle.gravity  # (z_g W − z_b B)
    zero = jnp.zeros_like(att.sphi)
    return jnp.stack([zero, zero, zero, moment * att.cth * att.sphi, moment * att.sth, zero])


def passive_force(vehicle: VehicleParams, att: Attitude, nu, nu_c, nu_c_dot):
    """Every force but the thrust: M_A ν̇_c − C_RB(ν) ν − C_A(ν_r) ν_r − D(ν_r) ν_r − g(η).

    With ν_c = ν̇_c = 0 this is −(C₀(ν) ν + D₀(ν) ν + g₀(η)), the nominal model's (1).
    """
    M_RB, M_A = rigid_body_mass_diagonal(vehicle), vehicle.added_mass
    nu_r = nu - nu_c
    return (
        M_A * nu_c_dot
        - coriolis_force(M_RB, nu)
        - coriolis_force(M_A, nu_r)
        - damping_force(vehicle, nu_r)
        - restoring_force(vehicle, att)
    )


def acceleration(vehicle: VehicleParams, att: Attitude, nu, tau, nu_c, nu_c_dot):
    """ν̇ of the model with current (docs/model.md §2): (M_RB + M_A) ν̇ = τ + passive force."""
    return (tau + passive_force(vehicle, att, nu, nu_c, nu_c_dot)) / mass_diagonal(vehicle)


def mass_matrix(vehicle: VehicleParams):
    """M = M_RB + M_A as a 6×6 matrix."""
    return jnp.diag(mass_diagonal(vehicle))
