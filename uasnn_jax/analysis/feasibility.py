"""Feasibility of a scenario: could any controller fly it? (docs/model.md §10)

For every scenario of a batch, the thrust that *perfect tracking* needs,
    τ_d(t) = M ν̇_d − (M_A ν̇_c − C_RB(ν_d) ν_d − C_A(ν_r) ν_r − D(ν_r) ν_r − g(η_d)),
    ν_d = J(η_d)⁻¹ η̇_d,  ν̇_d = J⁻¹ (η̈_d − J̇ ν_d),  ν_r = ν_d − ν_c(t)
(the truth model's own inverse dynamics along η_d, with its model error and current: drag of the
relative velocity, added-mass and Munk coupling, the trajectory's acceleration), is compared on a
time grid with what the thrusters deliver when every faulty thruster sits at its *worst*
effectiveness over the run, k_i = max_t k_i(t) (the simulator's own k(t) at every step), by the
minimax allocation LP of ``analysis.budget``:
    budget_margin = 1 − max_t t*(τ_d(t))   (≥ 0: a thrust exists at every grid time).
The margin does not see the initial transient, the error dynamics, or the rotation a real
tracking error causes; it is conservative about faults (the worst k at every time). docs/model.md
§10 says what follows from it and what does not.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ..control.trajectory import desired
from ..physics.current import body_frame_current, inertial_current
from ..physics.kinematics import attitude
from ..physics.thrusters import fault_effectiveness
from ..physics.vehicle import mass_diagonal, passive_force
from .budget import effective_allocation, minimax_thrust

GRID_STEP = 1.0  # s between the times at which the demand is checked (the current's period is ≥ 30 s)
CHUNK = 128  # scenarios per LP batch (memory ≈ 0.3 GB at 101 grid times)


def tracking_demand(sc, t):
    """τ_d(t) (6,): the thrust the truth model needs to follow η_d exactly at time t (one scenario)."""
    eta_d, eta_d_dot, eta_d_ddot = desired(sc.trajectory, t)
    att = attitude(eta_d)
    nu_d = att.J_inv_apply(eta_d_dot)
    nu_d_dot = att.J_inv_apply(eta_d_ddot - att.J_dot_apply(nu_d))
    v_c, v_c_dot = inertial_current(sc.current, t)
    nu_c, nu_c_dot = body_frame_current(v_c, v_c_dot, att, nu_d)
    return mass_diagonal(sc.truth) * nu_d_dot - passive_force(sc.truth, att, nu_d, nu_c, nu_c_dot)


def worst_effectiveness_loss(sc):
    """max over the run's step times of k_i(t) (8,), one scenario."""
    steps = jnp.arange(sc.n_steps + 1, dtype=sc.dt.dtype) * sc.dt
    return jnp.max(jax.vmap(lambda t: fault_effectiveness(sc.fault, t))(steps), axis=0)


@functools.partial(jax.jit, static_argnums=1)
def _demand_and_loss(scenarios, n_grid):
    def one(sc):
        grid = jnp.linspace(0.0, sc.n_steps * sc.dt, n_grid)
        tau = jax.vmap(lambda t: tracking_demand(sc, t))(grid)
        k = worst_effectiveness_loss(sc)
        return tau, k, effective_allocation(sc.B0, sc.u_max, k)
    return jax.vmap(one)(scenarios)


def feasibility(scenarios, grid_step=GRID_STEP, chunk=CHUNK) -> dict:
    """Per scenario of a batched Scenario (numpy, batch first):
    ``budget_margin`` (n,), 1 − the peak share of the thrust limits that perfect tracking needs
    (≥ 0 within budget; −∞ where no thrust delivers the demand); ``budget_peak_time`` (n,), when
    the peak occurs; ``worst_k`` (n, 8), the effectiveness loss assumed for each thruster."""
    n = int(np.shape(scenarios.dt)[0])
    duration = float(np.max(np.asarray(scenarios.dt)) * scenarios.n_steps)
    n_grid = int(np.ceil(duration / grid_step)) + 1
    host = jax.tree_util.tree_map(np.asarray, scenarios)  # one transfer; each chunk is gathered in numpy
    chunk = min(chunk, -(-n // 8) * 8)  # a small batch (a training batch's candidates) pads to a multiple of 8
    margin, peak_time, worst = [], [], []
    for lo in range(0, n, chunk):
        idx = np.minimum(np.arange(lo, lo + chunk), n - 1)  # the last chunk padded: one compilation
        part = jax.tree_util.tree_map(lambda x: x[idx], host)
        tau, k, B_eff = jax.device_get(_demand_and_loss(part, n_grid))
        t_star, _ = minimax_thrust(np.asarray(B_eff, float), np.asarray(tau, float))
        keep = slice(0, min(chunk, n - lo))
        peak = np.argmax(t_star, axis=1)
        margin.append((1.0 - np.max(t_star, axis=1))[keep])
        dt = np.asarray(part.dt, float)
        peak_time.append((peak * (part.n_steps * dt) / (n_grid - 1))[keep])
        worst.append(np.asarray(k, float)[keep])
    return {"budget_margin": np.concatenate(margin), "budget_peak_time": np.concatenate(peak_time),
            "worst_k": np.concatenate(worst)}


__all__ = ["tracking_demand", "worst_effectiveness_loss", "feasibility", "feasible_draws", "sample_feasible", "GRID_STEP"]


def feasible_draws(key, n, spec, controller="tsppc", dtype=None, oversample=1.25):
    """``sample_feasible`` with the kept draws' whole ``feasibility`` record as a third value
    (scenarios, params, feasibility), so that a study needs not compute it again."""
    from ..sim.sampling import sample_scenarios

    kept, params, feas, round_ = [], [], [], 0
    while sum(len(f["budget_margin"]) for f in feas) < n:
        m = int(np.ceil(oversample * n)) + 8
        sc, p = sample_scenarios(jax.random.fold_in(key, round_) if round_ else key, m, spec, controller, dtype)
        f = feasibility(sc)
        idx = np.flatnonzero(f["budget_margin"] >= 0)
        kept.append(jax.tree_util.tree_map(lambda x: np.asarray(x)[idx], sc))
        params.append({k: np.asarray(v)[idx] for k, v in p.items()})
        feas.append({k: v[idx] for k, v in f.items()})
        round_ += 1
        if round_ > 20:
            raise ValueError(f"sample_feasible: fewer than {n} draws within the budget after 20 rounds; the spec's "
                             "ranges are mostly beyond the thrust budget")
    cat = lambda *xs: np.concatenate(xs)[:n]
    scenarios = jax.tree_util.tree_map(lambda *xs: jnp.asarray(cat(*xs)), *kept)
    record = {k: cat(*[f[k] for f in feas]) for k in feas[0]}
    draws = {k: cat(*[p[k] for p in params]) for k in params[0]}
    return scenarios, {**draws, "budget_margin": record["budget_margin"]}, record


def sample_feasible(key, n, spec, controller="tsppc", dtype=None, oversample=1.25):
    """n draws of ``spec`` within the thrust budget (``budget_margin`` ≥ 0), for studies that ask
    what the controller loses (training and held-out sets of the tuning). Draws
    ``ceil(oversample·n) + 8`` candidates from ``key`` (then from ``fold_in(key, 1)``, … while
    too few are feasible) and keeps the first n feasible ones in order: deterministic for a key.
    Returns (scenarios, params), params with ``budget_margin`` added."""
    scenarios, params, _ = feasible_draws(key, n, spec, controller, dtype, oversample)
    return scenarios, params
