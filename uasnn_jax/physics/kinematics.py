"""Kinematics of the 6-DOF vehicle: η̇ = J(η) ν (Fossen 2021, eqs 2.18, 2.41).

η = [x, y, z, φ, θ, ψ] (NED position, ZYX Euler angles), ν = [u, v, w, p, q, r].
T(Θ) is singular at θ = ±π/2, so its inverse is the closed form, never a numerical inverse.

``Attitude`` holds the six sines and cosines of Θ, computed once per RK4 stage, and applies
J, J⁻¹, J̇ and R from them: every consumer of the attitude in a stage shares one evaluation
of each transcendental.
"""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..backend import sin_cos
from .linalg import cross, matmul, matvec, transpose

AXES = ("x", "y", "z", "phi", "theta", "psi")  # names of the six components of η


def skew(a):
    """S(a) with S(a) b = a × b."""
    a1, a2, a3 = a[0], a[1], a[2]
    z = jnp.zeros_like(a1)
    return jnp.stack(
        [jnp.stack([z, -a3, a2]), jnp.stack([a3, z, -a1]), jnp.stack([-a2, a1, z])]
    )


def rotation_matrix(theta_euler):
    """R(Θ) = Rz(ψ) Ry(θ) Rx(φ), body → NED (Fossen 2021, eq 2.18)."""
    return euler_attitude(theta_euler).R


def attitude_transform(theta_euler):
    """T(Θ), Θ̇ = T(Θ) ω_b (Fossen 2021, eq 2.41). Singular at θ = ±π/2."""
    return euler_attitude(theta_euler).T


def attitude_transform_inv(theta_euler):
    """T(Θ)⁻¹ in closed form (finite at every θ, unlike T itself)."""
    return euler_attitude(theta_euler).T_inv


def _blockdiag(a, b):
    z = jnp.zeros_like(a)
    return jnp.concatenate(
        [jnp.concatenate([a, z], axis=1), jnp.concatenate([z, b], axis=1)], axis=0
    )


def kinematics(eta):
    """J(η) = blockdiag(R(Θ), T(Θ)) (6×6)."""
    att = eta[3:6]
    return _blockdiag(rotation_matrix(att), attitude_transform(att))


def kinematics_apply(eta, x):
    """J(η) x block by block, for a 6-vector x."""
    return attitude(eta).J_apply(x)


def kinematics_inv_apply(eta, x):
    """J(η)⁻¹ x block by block (closed-form T⁻¹), for a 6-vector x."""
    return attitude(eta).J_inv_apply(x)


def kinematics_inv(eta):
    """J(η)⁻¹ = blockdiag(R(Θ)ᵀ, T(Θ)⁻¹), closed form."""
    att = eta[3:6]
    return _blockdiag(transpose(rotation_matrix(att)), attitude_transform_inv(att))



@pytree_dataclass
class Attitude:
    """cos and sin of φ, θ, ψ (each () or a batch), and the kinematic maps built from them."""

    cphi: jnp.ndarray
    sphi: jnp.ndarray
    cth: jnp.ndarray
    sth: jnp.ndarray
    cpsi: jnp.ndarray
    spsi: jnp.ndarray

    @property
    def R(self):
        """R(Θ), body → NED (3×3)."""
        cphi, sphi, cth, sth, cpsi, spsi = self.cphi, self.sphi, self.cth, self.sth, self.cpsi, self.spsi
        return jnp.stack([
            jnp.stack([cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth]),
            jnp.stack([spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi]),
            jnp.stack([-sth, cth * sphi, cth * cphi]),
        ])

    @property
    def T(self):
        """T(Θ), Θ̇ = T ω_b (3×3; singular at θ = ±π/2)."""
        cphi, sphi, cth = self.cphi, self.sphi, self.cth
        tth = self.sth / cth
        one, zero = jnp.ones_like(cphi), jnp.zeros_like(cphi)
        return jnp.stack([jnp.stack([one, sphi * tth, cphi * tth]), jnp.stack([zero, cphi, -sphi]),
                          jnp.stack([zero, sphi / cth, cphi / cth])])

    @property
    def T_inv(self):
        """T(Θ)⁻¹ in closed form."""
        cphi, sphi, cth, sth = self.cphi, self.sphi, self.cth, self.sth
        one, zero = jnp.ones_like(cphi), jnp.zeros_like(cphi)
        return jnp.stack([jnp.stack([one, zero, -sth]), jnp.stack([zero, cphi, cth * sphi]),
                          jnp.stack([zero, -sphi, cth * cphi])])

    def J_apply(self, x):
        """J(η) x for a 6-vector x."""
        return jnp.concatenate([matvec(self.R, x[:3]), matvec(self.T, x[3:])])

    def J_apply_matrix(self, X):
        """J(η) X for a 6×k matrix X."""
        return jnp.concatenate([matmul(self.R, X[:3]), matmul(self.T, X[3:])])

    def J_inv_apply(self, x):
        """J(η)⁻¹ x = [Rᵀ x₁; T⁻¹ x₂]."""
        return jnp.concatenate([matvec(transpose(self.R), x[:3]), matvec(self.T_inv, x[3:])])

    def J_dot_apply(self, nu):
        """J̇ ν along η̇ = J ν, in closed form: [R (ω × ν₁); φ̇ ∂T/∂φ ω + θ̇ ∂T/∂θ ω] with
        ω = ν₂ and (φ̇, θ̇, ψ̇) = T ω (Ṙ = R S(ω) for body → NED)."""
        cphi, sphi, cth = self.cphi, self.sphi, self.cth
        tth = self.sth / cth
        omega = nu[3:]
        q, r = omega[1], omega[2]
        euler_rate = matvec(self.T, omega)
        phi_dot, theta_dot = euler_rate[0], euler_rate[1]
        a = sphi * q + cphi * r
        b = cphi * q - sphi * r
        dT_dphi = jnp.stack([b * tth, -sphi * q - cphi * r, b / cth])
        dT_dth = jnp.stack([a / cth**2, jnp.zeros_like(a), a * tth / cth])
        return jnp.concatenate([matvec(self.R, cross(omega, nu[:3])), phi_dot * dT_dphi + theta_dot * dT_dth])


def euler_attitude(theta_euler) -> Attitude:
    """The Attitude of Euler angles Θ = (φ, θ, ψ): one cos and one sin per angle (``backend.sin_cos``:
    vectorised on XLA:CPU in float64)."""
    sin, cos = sin_cos(theta_euler[:3])
    return Attitude(cos[0], sin[0], cos[1], sin[1], cos[2], sin[2])


def attitude(eta) -> Attitude:
    """The Attitude of a pose η (6,) or (6, B)."""
    return euler_attitude(eta[3:6])
