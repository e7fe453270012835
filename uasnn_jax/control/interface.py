"""The controller interface: a control law as data (docs/controllers.md).

A controller is a pytree (``pytree_dataclass``) subclassing ``Controller``. Its leaves are its
parameters, each a per-axis (6,) array (or (B, 6) for one set per scenario of a batch); everything
else about it (a feed-forward switch, a structural choice) is a static field. The closed loop
(``sim.closed_loop``) calls its methods at every RK4 stage, so which law flies is the pytree's type:
static under ``jit``, one law per batch, and ``jax.grad`` with respect to the controller is the
gradient with respect to its gains.

A law sees what a controller on the vehicle has: the measured state (``Plant``), the reference and the
prescribed envelope (``Reference``) and the nominal design model (``DesignModel``). The true vehicle,
its faults and the current stay in the scenario, out of its reach.

Its own state (``LawState``) has two parts: ``flow``, integrated by RK4 with the vehicle (``command``
returns its derivative), and ``held``, constant within a step and advanced once per step
(``advance``), as the auxiliary system (23) is (docs/model.md §5). Either may be ``None``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from .._pytree import pytree_dataclass


@pytree_dataclass
class Plant:
    """The measured state at one stage and the kinematics every law needs (computed once per stage)."""

    t: jnp.ndarray
    eta: jnp.ndarray  # (6,) pose
    nu: jnp.ndarray  # (6,) body velocity
    att: Any  # physics.kinematics.Attitude of eta
    eta_dot: jnp.ndarray  # J(η) ν
    J_dot_nu: jnp.ndarray  # J̇(η) ν


@pytree_dataclass
class Reference:
    """The desired trajectory and the prescribed envelope at one stage (each (6,))."""

    eta_d: jnp.ndarray
    eta_d_dot: jnp.ndarray
    eta_d_ddot: jnp.ndarray
    rho: jnp.ndarray
    rho_dot: jnp.ndarray
    rho_ddot: jnp.ndarray


@pytree_dataclass
class DesignModel:
    """What the designer knows: the nominal vehicle, the allocation B₀ and its minimum-norm inverse,
    the thrust limit, the envelope's band (lo, hi) of (4), and the auxiliary system's σ and flags of
    (23) (scenario data: docs/model.md §5)."""

    nominal: Any  # physics.vehicle.VehicleParams
    m0: jnp.ndarray  # (6,) diagonal of M₀
    B0: jnp.ndarray  # (6, 8)
    B0_pinv: jnp.ndarray  # (8, 6) B₀ᵀ (B₀ B₀ᵀ)⁻¹
    u_max: jnp.ndarray  # (8,)
    lo: jnp.ndarray  # (6,)
    hi: jnp.ndarray
    sigma: jnp.ndarray
    aux_enabled: jnp.ndarray
    aux_variant: jnp.ndarray


@pytree_dataclass
class LawState:
    """A law's own state: ``flow`` integrated with the vehicle, ``held`` advanced once per step."""

    flow: Any = None
    held: Any = None


@pytree_dataclass
class Command:
    """A law's output at one stage: the commanded thrusts ``u`` (8,), before saturation; the derivative
    of its ``flow`` state (same structure); and ``record``, whatever it reports at a step's start (the
    rollout keeps it in the trace: ``Observation.law``)."""

    u: jnp.ndarray
    flow_dot: Any = None
    record: Any = None


class Controller:
    """The base of every control law. Subclasses are ``pytree_dataclass``es of per-axis parameters.

    Required: ``command``. The defaults of the rest suit a law with no state of its own.
    ``NONNEGATIVE`` names the parameters that may be 0; every other one must be > 0 (checked before a
    rollout, and inside the trace, where a bad set ends the rollout at t = 0 as invalid).
    """

    NONNEGATIVE: ClassVar[tuple] = ()

    def init(self, plant: Plant, ref: Reference, model: DesignModel) -> LawState:
        """The law's state at t = 0."""
        return LawState()

    def command(self, plant: Plant, ref: Reference, state: LawState, model: DesignModel) -> Command:
        raise NotImplementedError(f"{type(self).__name__}.command")

    def advance(self, state: LawState, plant: Plant, command: Command, model: DesignModel, dt):
        """``held`` after one step of dt, from the step's start (``plant``) and its first stage's command."""
        return state.held

    def stiffness(self, dt, command: Command):
        """The step policy's stiffness indicator (``sim.stepping``): dt times the loop's fastest rate,
        per scenario. Default: dt times the largest parameter, exact when the largest one is a rate in
        1/s (a derivative or damping gain) and conservative for a squared rate (a proportional gain in
        1/s²) above 1 1/s²."""
        leaves = [jnp.max(leaf, axis=0) for leaf in jax.tree_util.tree_leaves(self)]
        return dt * jnp.max(jnp.stack(leaves), axis=0)

    def initial_metrics(self, like):
        """The law's own running reductions (``Metrics.law``), zeroed; ``like`` carries the batch shape."""
        return None

    def accumulate(self, metrics, obs, cfg, valid):
        """One step of the law's reductions from the step's ``Observation`` (its record in ``obs.law``)."""
        return metrics

    @classmethod
    def parameter_names(cls) -> tuple:
        """The law's parameters (its fields that are leaves, not static)."""
        return tuple(f.name for f in dataclasses.fields(cls) if not f.metadata.get("static", False))

    def invalid(self):
        """Per scenario, inside the trace: a parameter non-finite, or outside its bound (> 0; ≥ 0 for
        ``NONNEGATIVE``)."""
        bad = False
        for name in self.parameter_names():
            g = getattr(self, name)
            ok = jnp.isfinite(g) & ((g >= 0) if name in self.NONNEGATIVE else (g > 0))
            bad = bad | ~jnp.all(ok, axis=0)
        return bad


def per_axis(cls, dtype=None, **values):
    """A controller of class ``cls`` from scalars or 6-vectors per parameter (each broadcast to (6,))."""
    dtype = dtype or jnp.result_type(float)
    params = cls.parameter_names()
    return cls(**{k: (jnp.broadcast_to(jnp.asarray(v, dtype=dtype), (6,)) if k in params else v)
                  for k, v in values.items()})
