"""A sliding-mode tracking baseline with a boundary layer, written only against ``control.interface``.

The classical law for a marine craft in the NED frame (Slotine & Li, ch. 7; Fossen, *Handbook of
Marine Craft Hydrodynamics and Motion Control*, §12.5 and §13.4), on the nominal model of (20),
ë = G + H u + D with G = J̇ν − J M₀⁻¹ (C₀ν + D₀ν + g₀) − η̈_d:

    s = ė + Λ e                                          (the sliding surface, per axis)
    u = H⁺ (−Λ ė − K_d s − K sat(s/φ) − G)               (H⁺ = B₀⁺ M₀ J⁻¹, as TSPPC's allocation)

so that on the nominal model ṡ = −K_d s − K sat(s/φ) + D: s reaches the boundary layer |s| ≤ φ while
K > |D| and stays within it; the error then decays at the rate Λ. sat is the unit clip; the boundary
layer trades the chattering of sign(s) for a residual error of order φ/Λ. All parameters per axis:
Λ and K_d in 1/s, K in m/s² (rad/s² on the angles), φ in m/s (rad/s).
"""

from __future__ import annotations

import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..physics.linalg import matvec
from .controller import nominal_drift
from .interface import Command, Controller, per_axis

SMC_DEFAULTS = dict(Lambda=2.0, Kd=4.0, K=1.0, phi=0.1)  # the start of tuning (docs/controllers.md)


@pytree_dataclass
class SMCRecord:
    s: jnp.ndarray  # the sliding variable ė + Λ e


@pytree_dataclass
class SlidingMode(Controller):
    """Sliding-mode tracking with a boundary layer; parameters per axis (6,)."""

    Lambda: jnp.ndarray
    Kd: jnp.ndarray
    K: jnp.ndarray
    phi: jnp.ndarray

    def command(self, plant, ref, state, model):
        att = plant.att
        e = plant.eta - ref.eta_d
        e_dot = plant.eta_dot - ref.eta_d_dot
        s = e_dot + self.Lambda * e
        G = nominal_drift(model.nominal, model.m0, att, plant.nu, plant.J_dot_nu, ref.eta_d_ddot)
        w = -self.Lambda * e_dot - self.Kd * s - self.K * jnp.clip(s / self.phi, -1.0, 1.0) - G
        u = matvec(model.B0_pinv, model.m0 * att.J_inv_apply(w))
        return Command(u=u, record=SMCRecord(s=s))

    def stiffness(self, dt, record):
        """dt times the fastest rate of ṡ: K_d, or K/φ inside the boundary layer, and Λ."""
        return dt * jnp.max(jnp.maximum(self.Kd + self.K / self.phi, self.Lambda), axis=0)


def smc_gains(dtype=None, **values) -> SlidingMode:
    """A SlidingMode from scalars or 6-vectors (missing ones from ``SMC_DEFAULTS``)."""
    return per_axis(SlidingMode, dtype, **{**SMC_DEFAULTS, **values})
