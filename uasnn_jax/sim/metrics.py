"""The rollout's running reductions (``Metrics``): memory flat in the horizon, one update per step.

Each step's ``Observation`` (the first RK4 stage's outputs at the step's start) is folded into
``Metrics`` while the rollout is alive (docs/model.md §4, §9); ``analysis.Summary`` derives every
reported quantity from them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._pytree import pytree_dataclass
from ..control.envelope import band, envelope_value
from ..control.trajectory import desired_pose
from .stepping import RK4_STABILITY_LIMIT, is_substepped

SETTLE_TOL = 0.01  # the paper's steady-state requirement |e_i| < 0.01
SETTLE_BY = 20.0  # s: the paper's convergence requirement, every axis settled within 20 s
OBSERVER_T0 = 20.0  # s: observer error is measured after the transient
# β of the soft maximum ``soft_max_band_ratio_after_onset``: samples and axes within about 1/β of the
# largest ratio carry its gradient, so every moment after the onset steers a falsifier, not the arg-max alone
SOFT_MAX_SHARPNESS = 20.0
SOFT_MAX_CAP = 2.0  # ratios are clipped here inside the soft maximum (past the band: the rollout has ended)


@pytree_dataclass
class MetricsConfig:
    """The metrics' parameters: μ₂ of κ₂ (26), the settling threshold, the start of the observer's
    window, and the time by which the error should have settled (``int_unsettled2``)."""

    mu2: jnp.ndarray
    settle_tol: jnp.ndarray
    observer_t0: jnp.ndarray
    settle_by: jnp.ndarray


@pytree_dataclass
class Metrics:
    """Running reductions over the valid part of a rollout (memory flat in the horizon)."""

    n_valid: jnp.ndarray  # steps counted
    t_last: jnp.ndarray  # last valid time
    max_ratio: jnp.ndarray  # max_t,i |e_i|/ρ_i on the bound's side
    max_ratio_after_onset: jnp.ndarray  # the same from the first fault's onset on (0: no fault, or never reached)
    max_band_ratio_after_onset: jnp.ndarray  # max_{t ≥ onset, i} of ``band_ratio`` (0: no fault, or never reached)
    soft_max_band_ratio_after_onset: jnp.ndarray  # (1/β) log Σ_{t ≥ onset, i} exp(β band_ratio) (−inf: no sample)
    min_signed_ratio: jnp.ndarray  # (6,) min_t sgn(e_i(0)) e_i/ρ_i (> 0: never changed sign)
    last_unsettled: jnp.ndarray  # (6,) last t with |e_i| ≥ tol
    int_unsettled2: jnp.ndarray  # ∫_{t ≥ settle_by} Σ_i (|e_i| − tol)₊² dt: 0 iff settled by settle_by (smooth in the gains)
    final_abs_error: jnp.ndarray  # (6,)
    saturated_steps: jnp.ndarray  # steps with any |u_i| > u_max
    disturbance_sq: jnp.ndarray  # (6,) Σ D² after observer_t0 (the scale of D)
    observer_n: jnp.ndarray  # steps after observer_t0
    stiffness: jnp.ndarray  # max_t of the controller's stiffness estimate (TSPPC: dt r_i max(K₁ᵢ, K₂ᵢ, λᵢ))
    stiff_since: jnp.ndarray  # first t with stiffness > RK4_STABILITY_LIMIT (inf: never)
    substepped_steps: jnp.ndarray  # steps taken as several RK4 steps (``SUBSTEPPING``)
    ratio_when_stiff: jnp.ndarray  # max_i |e_i|/ρ_i at that time: how far inside the band (0: never)
    int_epsilon2: jnp.ndarray  # ∫ ‖ε‖² dt
    int_e2: jnp.ndarray  # ∫ ‖e‖² dt
    int_uc2: jnp.ndarray  # ∫ ‖u_c‖² dt
    int_du2: jnp.ndarray  # ∫ ‖u − u_c‖² dt
    law: object  # the controller's own reductions (``Controller.initial_metrics``; TSPPC: the κ's, D − D̂)


def envelope_ratio(z, lo, hi):
    """|e_i|/ρ_i relative to the bound on e's side: z/hi for z ≥ 0, z/lo for z < 0."""
    big = jnp.full_like(z, jnp.inf)
    up = jnp.where(hi > 0, z / jnp.where(hi > 0, hi, 1.0), big)
    down = jnp.where(lo < 0, z / jnp.where(lo < 0, lo, -1.0), big)
    return jnp.where(z >= 0, up, down)


def band_ratio(z, lo, hi):
    """|z − c|/h, the distance of z = e/ρ from the centre c of its band (lo, hi) of (4) in half-widths
    h: < 1 inside the band, 1 on either bound. 1 − band_ratio is the robustness of "z stays in the
    band" normalised to 1 at the centre; with δ = 1 (the band (−1, 1)) it is |e|/ρ, and with δ = 0
    it also sees the bound at e = 0 that ``envelope_ratio`` does not (its ratio falls to 0 there)."""
    return jnp.abs(2.0 * z - (hi + lo)) / (hi - lo)


def at_start(sc):
    """η_d(0) and ρ(0) of a scenario (one or a batch-last batch)."""
    t0 = jnp.zeros_like(sc.dt)
    return desired_pose(sc.trajectory, t0), envelope_value(sc.envelope, t0)


def initial_envelope_ratio(sc):
    """max_i |e_i(0)|/ρ_i(0) on the bound's side, for one scenario: the floor of the rollout's
    ``max_ratio`` that no gain can lower (the error starts there)."""
    eta_d0, rho0 = at_start(sc)
    e0 = sc.eta0 - eta_d0
    lo, hi = band(sc.envelope, e0)
    return jnp.max(envelope_ratio(e0 / rho0, lo, hi), axis=0)


def initial_metrics(like, controller):
    """Zeroed reductions; ``like`` (the scenario's dt) carries the batch shape, () or (B,)."""
    zero = jnp.zeros(like.shape, like.dtype)
    vec = lambda value: jnp.full((6,) + like.shape, value, like.dtype)
    return Metrics(
        n_valid=zero, t_last=zero, max_ratio=zero, max_ratio_after_onset=zero, max_band_ratio_after_onset=zero,
        soft_max_band_ratio_after_onset=jnp.full(like.shape, -jnp.inf, like.dtype),
        min_signed_ratio=vec(jnp.inf), last_unsettled=vec(0.0), int_unsettled2=zero, final_abs_error=vec(0.0),
        saturated_steps=zero, disturbance_sq=vec(0.0), observer_n=zero,
        stiffness=zero, stiff_since=jnp.full(like.shape, jnp.inf, like.dtype),
        ratio_when_stiff=zero, substepped_steps=zero,
        int_epsilon2=zero, int_e2=zero, int_uc2=zero, int_du2=zero, law=controller.initial_metrics(like),
    )


def accumulate(m: Metrics, obs, sc, cfg: MetricsConfig, const, valid, stiff, controller) -> Metrics:
    """One step's reductions; ``stiff``: the step's stiffness indicator (computed once, in the step);
    the controller folds in its own (``Controller.accumulate``)."""
    dt = sc.dt
    z = obs.e / obs.rho
    ratio = envelope_ratio(z, const.lo, const.hi)
    to_bound = band_ratio(z, const.lo, const.hi)
    abs_e = jnp.abs(obs.e)
    saturated = jnp.any(jnp.abs(obs.u) > sc.u_max, axis=0)
    past_t0 = obs.t >= cfg.observer_t0
    first_stiff = valid & (stiff > RK4_STABILITY_LIMIT) & jnp.isinf(m.stiff_since)
    after_onset = valid & (obs.t >= const.first_onset)
    beta = jnp.asarray(SOFT_MAX_SHARPNESS, dt.dtype)
    soft_step = jax.nn.logsumexp(beta * jnp.minimum(to_bound, SOFT_MAX_CAP), axis=0)
    w = jnp.where(valid, 1.0, 0.0).astype(dt.dtype)
    keep = lambda new, old: jnp.where(valid, new, old)
    return Metrics(
        n_valid=m.n_valid + w,
        t_last=keep(obs.t, m.t_last),
        max_ratio=keep(jnp.maximum(m.max_ratio, jnp.max(ratio, axis=0)), m.max_ratio),
        max_ratio_after_onset=jnp.where(after_onset, jnp.maximum(m.max_ratio_after_onset, jnp.max(ratio, axis=0)),
                                        m.max_ratio_after_onset),
        max_band_ratio_after_onset=jnp.where(after_onset, jnp.maximum(m.max_band_ratio_after_onset,
                                                                      jnp.max(to_bound, axis=0)),
                                             m.max_band_ratio_after_onset),
        soft_max_band_ratio_after_onset=jnp.where(
            after_onset, jnp.logaddexp(beta * m.soft_max_band_ratio_after_onset, soft_step) / beta,
            m.soft_max_band_ratio_after_onset),
        min_signed_ratio=keep(jnp.minimum(m.min_signed_ratio, const.sign0 * z), m.min_signed_ratio),
        last_unsettled=jnp.where(valid & (abs_e >= cfg.settle_tol), obs.t, m.last_unsettled),
        int_unsettled2=m.int_unsettled2 + w * dt * (obs.t >= cfg.settle_by)
        * jnp.sum(jax.nn.relu(abs_e - cfg.settle_tol) ** 2, axis=0),
        final_abs_error=keep(abs_e, m.final_abs_error),
        saturated_steps=m.saturated_steps + w * saturated,
        disturbance_sq=m.disturbance_sq + jnp.where(valid & past_t0, obs.D**2, 0.0),
        observer_n=m.observer_n + w * past_t0,
        stiffness=keep(jnp.maximum(m.stiffness, stiff), m.stiffness),
        stiff_since=jnp.where(first_stiff, obs.t, m.stiff_since),
        ratio_when_stiff=jnp.where(first_stiff, jnp.max(ratio, axis=0), m.ratio_when_stiff),
        substepped_steps=m.substepped_steps + w * is_substepped(stiff),
        int_epsilon2=m.int_epsilon2 + w * dt * jnp.sum(obs.epsilon**2, axis=0),
        int_e2=m.int_e2 + w * dt * jnp.sum(obs.e**2, axis=0),
        int_uc2=m.int_uc2 + w * dt * jnp.sum(obs.u_c**2, axis=0),
        int_du2=m.int_du2 + w * dt * jnp.sum((obs.u - obs.u_c) ** 2, axis=0),
        law=controller.accumulate(m.law, obs, cfg, valid),
    )
