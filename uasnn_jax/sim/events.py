"""How a rollout ends (docs/model.md §4): the checks on each step's result, and the inputs that
make a rollout meaningless, both inside the trace (``Status``).

The first step whose result leaves the open band, reaches the Euler singularity or is non-finite
ends the rollout; later steps hold the last valid state (``hold``), so no NaN ever enters the carry.
Invalid inputs (checked per scenario, also under ``jit``/``vmap``/``grad``) end it at t = 0, flown
with harmless stand-ins.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .._pytree import pytree_dataclass, replace
from .closed_loop import LoopState
from .metrics import at_start
from .signals import TimeSignals
from .validation import SINGULAR_MARGIN


@pytree_dataclass
class Status:
    alive: jnp.ndarray  # bool: no end-of-rollout event yet
    invalid: jnp.ndarray  # bool: the inputs make the rollout meaningless (checked in the trace); ended at t = 0
    violated: jnp.ndarray  # bool: z left the open band
    singular: jnp.ndarray  # bool: |θ| ≥ π/2 − 0.01
    diverged: jnp.ndarray  # bool: a non-finite state
    t_end: jnp.ndarray  # time of the first event (inf if none)
    axis_out: jnp.ndarray  # (6,) bool: the axes whose z left the band at the end


def _all_finite(x: LoopState):
    """Per scenario: every number of the state is finite."""
    leaves = jax.tree_util.tree_leaves(x)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf), axis=0) for leaf in leaves]), axis=0)


def end_of_rollout(status: Status, x_new: LoopState, t_new, sig_new: TimeSignals, sc, const):
    """Checks on a step's result (docs/model.md §4); returns the new status. ``sig_new``: the
    signals at ``t_new``."""
    eta = x_new.eta
    finite = _all_finite(x_new)
    eta_safe = jnp.where(finite, eta, sc.eta0)
    z = (eta_safe - sig_new.eta_d) / sig_new.rho
    inside = (z > const.lo) & (z < const.hi)
    in_band = jnp.all(inside, axis=0)
    regular = jnp.abs(eta_safe[4]) < (math.pi / 2 - SINGULAR_MARGIN)
    ok = finite & in_band & regular
    ends = status.alive & ~ok
    return Status(
        alive=status.alive & ok,
        invalid=status.invalid,
        violated=status.violated | (status.alive & finite & ~in_band),
        singular=status.singular | (status.alive & finite & ~regular),
        diverged=status.diverged | (status.alive & ~finite),
        t_end=jnp.where(ends, t_new, status.t_end),
        axis_out=status.axis_out | (status.alive & finite & ~inside),
    )


SAFE_DT = 0.01  # what an invalid scenario is flown with (never recorded as valid: it ends at t = 0)


def invalid_inputs(sc, controller, const):
    """Per scenario, inside the trace (under ``jit``/``vmap``/``grad`` the eager checks cannot run):
    dt ≤ 0 or non-finite; a controller parameter non-finite or outside its bound
    (``Controller.invalid``); a non-finite start; e(0) outside or on the open band of (4), which
    includes e(0) = 0 with δ = 0."""
    bad = ~(jnp.isfinite(sc.dt) & (sc.dt > 0))
    bad = bad | controller.invalid()
    bad = bad | ~jnp.all(jnp.isfinite(sc.eta0) & jnp.isfinite(sc.nu0), axis=0)
    eta_d0, rho0 = at_start(sc)
    z0 = (sc.eta0 - eta_d0) / rho0
    return bad | ~jnp.all((z0 > const.lo) & (z0 < const.hi), axis=0)


def made_safe(sc, controller, const, invalid):
    """Scenario and controller with the inputs of invalid scenarios replaced by harmless ones (dt 0.01,
    unit parameters, the band's centre as start), so that an invalid rollout holds a finite state."""
    eta_d0, rho0 = at_start(sc)
    centre = eta_d0 + rho0 * 0.5 * (const.lo + const.hi)
    sc = replace(sc, dt=jnp.where(invalid, SAFE_DT, sc.dt), eta0=jnp.where(invalid, centre, sc.eta0),
                 nu0=jnp.where(invalid, 0.0, sc.nu0))
    return sc, jax.tree_util.tree_map(lambda g: jnp.where(invalid, 1.0, g), controller)


def hold(alive, new, old):
    """``new`` where the rollout is alive, ``old`` after it ended (leaf by leaf)."""
    return jax.tree_util.tree_map(lambda n, o: jnp.where(alive, n, o), new, old)
