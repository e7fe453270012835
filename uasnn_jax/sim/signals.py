"""Time-only signals, tabulated outside the RK4 loop (docs/model.md §8).

The desired trajectory (η_d, η̇_d, η̈_d), the envelope (ρ, ρ̇, ρ̈), the fault slots' levels k_j(t) and
the current's inertial velocity depend on time and on the scenario's parameters only, never on the
state. The rollout evaluates them once per chunk of steps, vectorised over the chunk's stage times
(t, t + dt/2, t + dt of every step), and feeds them to the steps as the scan's inputs. When every
scenario of a batch shares a group of parameters (detected on concrete inputs, never assumed),
that group is evaluated once for the whole batch and broadcast.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._pytree import pytree_dataclass
from ..control.envelope import envelope
from ..control.trajectory import desired
from ..physics.current import inertial_current
from ..physics.thrusters import slot_levels

GROUPS = ("trajectory", "envelope", "fault", "current")  # the scenario fields the signals depend on


@pytree_dataclass
class TimeSignals:
    """The time-only inputs of one RK4 stage (components first, batch last)."""

    eta_d: jnp.ndarray
    eta_d_dot: jnp.ndarray
    eta_d_ddot: jnp.ndarray
    rho: jnp.ndarray
    rho_dot: jnp.ndarray
    rho_ddot: jnp.ndarray
    k_slot: jnp.ndarray  # (slots,) the fault slots' levels (``physics.thrusters.slot_levels``)
    v_c: jnp.ndarray  # (3,) inertial current velocity (NED)
    v_c_dot: jnp.ndarray  # (3,)


def signals_at(sc, t) -> TimeSignals:
    """The signals of scenario ``sc`` at time ``t`` (() or the batch shape)."""
    eta_d, eta_d_dot, eta_d_ddot = desired(sc.trajectory, t)
    rho, rho_dot, rho_ddot = envelope(sc.envelope, t)
    v_c, v_c_dot = inertial_current(sc.current, t)
    return TimeSignals(eta_d, eta_d_dot, eta_d_ddot, rho, rho_dot, rho_ddot, slot_levels(sc.fault, t),
                       v_c, v_c_dot)


@dataclasses.dataclass(frozen=True)
class Sharing:
    """Which parameter groups (and dt) every scenario of a batch shares: static, hashable."""

    trajectory: bool = False
    envelope: bool = False
    fault: bool = False
    current: bool = False
    dt: bool = False

    @staticmethod
    def detect(scenarios) -> "Sharing":
        """On a concrete batched Scenario (leading batch axis): groups whose leaves are equal in
        every scenario. Traced inputs share nothing (it cannot be known)."""
        leaves = jax.tree_util.tree_leaves(scenarios)
        if any(isinstance(x, jax.core.Tracer) for x in leaves) or np.ndim(scenarios.dt) != 1:
            return Sharing()

        def same(tree):
            return all(bool(np.all(np.asarray(x) == np.asarray(x)[:1])) for x in jax.tree_util.tree_leaves(tree))

        return Sharing(**{g: same(getattr(scenarios, g)) for g in GROUPS}, dt=same(scenarios.dt))


def _first(tree):
    """The first scenario of a batch-last tree, keeping a trailing axis of 1 (broadcasts)."""
    return jax.tree_util.tree_map(lambda x: x[..., :1], tree)


def tabulate(sc, steps, sharing: Sharing = Sharing()) -> tuple:
    """The signals at the three stage times of every step in ``steps`` ((c,) int): a triple
    (at t, at t + dt/2, at t + dt) of TimeSignals with a leading axis c. ``sc`` is one scenario
    or a batch-last batch; shared groups are evaluated once (trailing batch axis 1)."""
    batched = np.ndim(sc.dt) > 0
    pick = lambda name: _first(getattr(sc, name)) if batched and getattr(sharing, name) else getattr(sc, name)
    dt = _first(sc.dt) if batched and sharing.dt else sc.dt
    t0 = steps.reshape((-1,) + (1,) * np.ndim(dt)).astype(dt.dtype) * dt  # the same arithmetic as the step
    times = (t0, t0 + 0.5 * dt, t0 + dt)

    def at(t):
        eta_d, eta_d_dot, eta_d_ddot = jax.vmap(lambda tt: desired(pick("trajectory"), tt))(t)
        rho, rho_dot, rho_ddot = jax.vmap(lambda tt: envelope(pick("envelope"), tt))(t)
        k = jax.vmap(lambda tt: slot_levels(pick("fault"), tt))(t)
        v_c, v_c_dot = jax.vmap(lambda tt: inertial_current(pick("current"), tt))(t)
        return TimeSignals(eta_d, eta_d_dot, eta_d_ddot, rho, rho_dot, rho_ddot, k, v_c, v_c_dot)

    return tuple(at(t) for t in times)
