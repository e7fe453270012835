"""Kinematics of the 6-DOF vehicle: η̇ = J(η) ν (Fossen 2021, eqs 2.18, 2.41).

η = [x, y, z, φ, θ, ψ] (NED position, ZYX Euler angles), ν = [u, v, w, p, q, r].
T(Θ) is singular at θ = ±π/2, so its inverse is the closed form, never a numerical inverse.
"""

from __future__ import annotations

import jax.numpy as jnp

from .linalg import matmul, matvec, transpose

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
    phi, theta, psi = theta_euler[0], theta_euler[1], theta_euler[2]
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    cth, sth = jnp.cos(theta), jnp.sin(theta)
    cpsi, spsi = jnp.cos(psi), jnp.sin(psi)
    return jnp.stack(
        [
            jnp.stack([cpsi * cth, -spsi * cphi + cpsi * sth * sphi, spsi * sphi + cpsi * cphi * sth]),
            jnp.stack([spsi * cth, cpsi * cphi + sphi * sth * spsi, -cpsi * sphi + sth * spsi * cphi]),
            jnp.stack([-sth, cth * sphi, cth * cphi]),
        ]
    )


def attitude_transform(theta_euler):
    """T(Θ), Θ̇ = T(Θ) ω_b (Fossen 2021, eq 2.41). Singular at θ = ±π/2."""
    phi, theta = theta_euler[0], theta_euler[1]
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    cth, tth = jnp.cos(theta), jnp.tan(theta)
    one, zero = jnp.ones_like(phi), jnp.zeros_like(phi)
    return jnp.stack(
        [
            jnp.stack([one, sphi * tth, cphi * tth]),
            jnp.stack([zero, cphi, -sphi]),
            jnp.stack([zero, sphi / cth, cphi / cth]),
        ]
    )


def attitude_transform_inv(theta_euler):
    """T(Θ)⁻¹ in closed form (finite at every θ, unlike T itself)."""
    phi, theta = theta_euler[0], theta_euler[1]
    cphi, sphi = jnp.cos(phi), jnp.sin(phi)
    cth, sth = jnp.cos(theta), jnp.sin(theta)
    one, zero = jnp.ones_like(phi), jnp.zeros_like(phi)
    return jnp.stack(
        [
            jnp.stack([one, zero, -sth]),
            jnp.stack([zero, cphi, cth * sphi]),
            jnp.stack([zero, -sphi, cth * cphi]),
        ]
    )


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
    att = eta[3:6]
    return jnp.concatenate([matvec(rotation_matrix(att), x[:3]), matvec(attitude_transform(att), x[3:])])


def kinematics_apply_matrix(eta, X):
    """J(η) X block by block, for a 6×k matrix X."""
    att = eta[3:6]
    return jnp.concatenate([matmul(rotation_matrix(att), X[:3]), matmul(attitude_transform(att), X[3:])])


def kinematics_inv_apply(eta, x):
    """J(η)⁻¹ x block by block (closed-form T⁻¹), for a 6-vector x."""
    att = eta[3:6]
    return jnp.concatenate([matvec(transpose(rotation_matrix(att)), x[:3]), matvec(attitude_transform_inv(att), x[3:])])


def kinematics_inv(eta):
    """J(η)⁻¹ = blockdiag(R(Θ)ᵀ, T(Θ)⁻¹), closed form."""
    att = eta[3:6]
    return _blockdiag(transpose(rotation_matrix(att)), attitude_transform_inv(att))

