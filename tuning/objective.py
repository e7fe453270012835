"""The tuning objective over a batch of scenarios (each term normalised by its value under
the paper's gains, so the weights are dimensionless).

Per scenario j:
  L_j = w_track ∫‖ε‖²/ref + w_effort ∫‖u_c‖²/ref + w_sat min(log(1 + ∫‖u − u_c‖²/ref), cap)
        + w_barrier (−log(1 − x)),  x = (max|e|/ρ − r₀)₊/(1 − r₀)     the envelope barrier
        + w_fault (−log(1 − y/(1 + 10⁻³))),  y = max|e|/ρ from the first fault's onset on
                                                                  the fault-tolerance barrier
        + w_band (−log(1 − q/(1 + 10⁻³))),   q = max band ratio from the onset on  the falsifier's 1 − R
        + w_settle ∫_{t ≥ 20 s} Σ_i (|e_i| − 0.01)₊² dt/ref           settled within the paper's 20 s
        + w_kappa [relu(m − κ₁,min)² + relu(m − κ₂,min)²]      the dynamic parts of (26)
        + w_stiff relu(dt · (2/ρ_∞) · max(K₁, K₂, λ) − s_max)²     keeps RK4 at dt stable
Aggregation: mean_j L_j + w_cvar · CVaR_α(L)  (the mean of the worst α share).

The two after-onset barriers differ on a one-sided band (Table 3's δ = 0, the band (0, 1) of z = e/ρ):
y = |e|/ρ on the bound's side falls to 0 as z → 0, so its barrier rewards an error that heads for the
bound z = 0; q = |2z − (lo + hi)|/(hi − lo) (``sim.metrics.band_ratio``) is the distance to the nearer
bound, the robustness R = 1 − q the falsifier minimises (docs/falsify.md). With δ = 1 they coincide.

r₀ = |e(0)|/ρ(0) is where the error starts: the barrier measures how much of the remaining
margin 1 − r₀ the rollout uses up, so it is 0 for a rollout that never comes closer to the
envelope than its start and → ∞ as max|e|/ρ → 1. (A barrier on max|e|/ρ itself is floored
by r₀, up to 0.85 for the sampled starts, whatever the gains.)
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from uasnn_jax import Gains, simulate_batch
from uasnn_jax.sim import initial_envelope_ratio, with_envelope as scenario_with_envelope


@dataclasses.dataclass(frozen=True)
class ObjectiveWeights:
    track: float = 1.0  # ∫‖ε‖² dt (the transformed error: what the controller sees)
    effort: float = 0.3  # ∫‖u_c‖² dt
    saturation: float = 0.1  # ∫‖u − u_c‖² dt
    saturation_cap: float | None = None  # the saturation term's ceiling before its weight (None: none)
    barrier: float = 0.5  # −log(1 − excess of max|e|/ρ over its start)
    fault: float = 1.0  # −log(1 − max|e|/ρ after the first fault's onset): keep the envelope after a fault
    band: float = 0.0  # −log(1 − max band ratio after the onset): keep z inside both bounds of (4) after a fault
    settle: float = 0.0  # ∫ after 20 s of the error above 0.01 (the "settling" objective, with --tune-envelope)
    kappa: float = 100.0  # dynamic parts of (26)
    kappa_margin: float = 0.01
    stiffness: float = 100.0
    stiffness_max: float = 1.8  # docs/model.md §4: keep below about 2
    cvar: float = 0.5
    cvar_alpha: float = 0.25
    mu2: float = 10.0


FAULT_EPS = 1e-3  # the fault barrier is −log(10⁻³/(1 + 10⁻³)) ≈ 6.9 at the band
BARRIER_CEILING = math.log((1.0 + FAULT_EPS) / FAULT_EPS)  # that value: an after-onset barrier's largest

OBJECTIVES = {
    "fault_tolerance": ObjectiveWeights(),  # issue 13: the envelope kept after a fault's onset counts
    "tracking": ObjectiveWeights(fault=0.0),  # the earlier objective: tracking, effort and the barrier only
    # fault tolerance and the paper's "settles within 20 s": for envelope co-tuning (--tune-envelope),
    # where without it nothing asks for a faster envelope and a wider, slower one only lowers ∫‖ε‖²
    "settling": ObjectiveWeights(settle=1.0),
    # the falsifier's robustness after the onset in place of max|e|/ρ: what min–max gains minimise, the
    # quantity their adversary maximises (tuning/minimax.py). The saturation term is capped at the
    # barrier's ceiling: on a draw at the band's edge the command of ε → ∞ makes ∫‖u − u_c‖² reach
    # 10¹⁰³ and its log 226, which would outweigh every other term of the adversary's draws
    "band_tolerance": ObjectiveWeights(fault=0.0, band=1.0, saturation_cap=BARRIER_CEILING),
}


def with_envelope(scenarios, raw):
    """Scenarios with the envelope's k and t_f from ``raw`` when those are trained (a baseline's raw
    parameters have none)."""
    if getattr(raw, "log_k", None) is None:
        return scenarios
    return scenario_with_envelope(scenarios, jnp.exp(raw.log_k), jnp.exp(raw.log_tf))


def batch_metrics(scenarios, gains, checkpoint_every=None, mu2=10.0):
    """Metrics of the batch; with ``checkpoint_every`` through the discrete adjoint (reverse mode with
    memory bounded in the horizon, chunks of that many steps), otherwise JAX's own differentiation."""
    adjoint = "autodiff" if checkpoint_every is None else "discrete"
    return simulate_batch(scenarios, gains, metrics_only=True, adjoint=adjoint, checkpoint_every=checkpoint_every,
                          mu2=mu2).metrics


def nominal_stiffness(gains, scenarios):
    """dt · r_ss · max(K₁, K₂, λ) with r_ss = 2/ρ_∞, the value of r at the band's centre once the
    envelope has converged: the steady-state stiffness of docs/model.md §4. (The rollout's own maximum is
    dominated by the moments before a violation, where r → ∞ whatever the gains.)"""
    r_ss = 2.0 / jnp.min(scenarios.envelope.rho_inf)
    return jnp.max(scenarios.dt) * r_ss * jnp.max(jnp.maximum(jnp.maximum(gains.K1, gains.K2), gains.lam))


def envelope_excess(max_ratio, start_ratio):
    """x = (max|e|/ρ − r₀)₊ / (1 − r₀) ∈ [0, 1]: the share of the start's margin used up."""
    return jax.nn.relu(max_ratio - start_ratio) / (1.0 - start_ratio)


def _kappa_penalty(metrics, w: ObjectiveWeights):
    """relu(m − κ₁,min)² + relu(m − κ₂,min)² for TSPPC; 0 for a law (26) says nothing about."""
    law = metrics.law
    if not hasattr(law, "kappa1_min"):
        return jnp.zeros_like(metrics.max_ratio)
    return jax.nn.relu(w.kappa_margin - law.kappa1_min) ** 2 + jax.nn.relu(w.kappa_margin - law.kappa2_min) ** 2


def _saturation(share, cap):
    """log(1 + ∫‖u − u_c‖²/ref), at most ``cap`` when one is given: the log because the integral is
    unbounded when a rollout nears RK4's stability limit or the band (a command of ε → ∞)."""
    value = jnp.log1p(share)
    return value if cap is None else jnp.minimum(value, cap)


def _after_onset_barrier(ratio):
    """−log(1 − y/(1 + 10⁻³)) of an after-onset ratio y (0 without a fault): smooth up to y = 1 (a
    rollout ends at the band, so its valid part has y < 1), so its gradient reaches the draws lost after
    a fault, where a barrier clipped short of the band would be flat."""
    return -jnp.log1p(-jnp.clip(ratio, 0.0, 1.0) / (1.0 + FAULT_EPS))


def scenario_losses(metrics, reference, start_ratio, w: ObjectiveWeights = ObjectiveWeights(), stiffness=None):
    """Per-scenario loss terms (a dict of (n,) arrays) and their weighted sum.

    ``start_ratio``: r₀ of each scenario (``initial_envelope_ratio``).
    ``stiffness``: the nominal stiffness of the gains (default: each rollout's own maximum)."""
    stiffness = metrics.stiffness if stiffness is None else stiffness * jnp.ones_like(metrics.stiffness)
    excess = jnp.clip(envelope_excess(metrics.max_ratio, start_ratio), 0.0, 0.999)
    terms = {
        "track": metrics.int_epsilon2 / reference["int_epsilon2"],
        "effort": metrics.int_uc2 / reference["int_uc2"],
        "saturation": _saturation(metrics.int_du2 / reference["int_uc2"], w.saturation_cap),
        "barrier": -jnp.log1p(-excess),
        "fault": _after_onset_barrier(metrics.max_ratio_after_onset),
        "band": _after_onset_barrier(metrics.max_band_ratio_after_onset),
        "settle": metrics.int_unsettled2 / reference["int_unsettled2"],
        "kappa": _kappa_penalty(metrics, w),
        "stiffness": jax.nn.relu(stiffness - w.stiffness_max) ** 2,
    }
    total = (w.track * terms["track"] + w.effort * terms["effort"] + w.saturation * terms["saturation"]
             + w.barrier * terms["barrier"] + w.fault * terms["fault"] + w.band * terms["band"]
             + w.settle * terms["settle"] + w.kappa * terms["kappa"] + w.stiffness * terms["stiffness"])
    return terms, total


def aggregate(losses, w: ObjectiveWeights = ObjectiveWeights()):
    n = losses.shape[0]
    k = max(1, int(round(w.cvar_alpha * n)))
    worst = jax.lax.top_k(losses, k)[0]
    return jnp.mean(losses) + w.cvar * jnp.mean(worst)


def objective(raw, scenarios, reference, to_gains, w: ObjectiveWeights = ObjectiveWeights(),
              checkpoint_every=None):
    """The scalar objective and its per-scenario terms (aux)."""
    gains = to_gains(raw)
    scenarios = with_envelope(scenarios, raw)
    metrics = batch_metrics(scenarios, gains, checkpoint_every, w.mu2)
    start = jax.vmap(initial_envelope_ratio)(scenarios)
    stiffness = nominal_stiffness(gains, scenarios) if isinstance(gains, Gains) else None  # else the rollout's own
    terms, total = scenario_losses(metrics, reference, start, w, stiffness)
    return aggregate(total, w), (terms, total, metrics)


def reference_values(metrics):
    """Per-scenario normalisers from a rollout under the reference (paper) gains."""
    return {name: jnp.maximum(getattr(metrics, name), 1e-9) for name in REFERENCED}


REFERENCED = ("int_epsilon2", "int_uc2", "int_unsettled2")  # the metrics the terms are normalised by
