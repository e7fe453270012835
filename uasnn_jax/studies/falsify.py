"""Falsification: search the sampler's space for a fault that breaks a controller within the thrust
budget (docs/falsify.md).

The requirement is the paper's specification as a signal-temporal-logic formula: always, from the
first fault's onset on, z_i = e_i/ρ_i stays in its band (lo_i, hi_i) of (4) on every axis (with δ = 1,
|e_i(t)| < ρ_i(t)). Its robustness, the distance to the nearer bound in half-widths of the band, is
    R = 1 − max_{t ≥ onset, i} |2 z_i − (hi_i + lo_i)| / (hi_i − lo_i)
                                                   (``Metrics.max_band_ratio_after_onset``),
1 at the band's centre and ≤ 0 exactly where the rollout leaves the envelope after the onset, by either
bound (it ends at the band: the recorded R, taken at the steps' starts, is then small and positive,
the step that left the band being the end event). With Table 3's δ = 0 the band is one-sided,
(0, 1) for e_i(0) ≥ 0, and a loss through z_i = 0 counts as one through z_i = 1.

A *counterexample* is a draw whose rollout leaves the envelope at or after the first fault's onset,
whose budget margin (the numpy LP, docs/model.md §10) is at least the required margin, whose
fault-free twin keeps the envelope (so the fault caused the loss), and whose verdict holds at dt / 5.

``gradient_search``, the gradient method, follows two gradients in turn. Each start, the discrete
choices of a sampler draw (fault types, thrusters, trajectory, signs) with its continuous parameters in
the spec's box (x = lo + (hi − lo) sigmoid(z), so the box holds by construction), first moves down the
budget margin, the differentiable LP of ``analysis.budget.minimax_share`` in JAX, to the lowest margin
still ≥ m (``_floor_descent``): counterexamples live at the floor, where the envelope has the least
thrust to spare, and the margin's gradient flies no rollout. Every start is then flown once; its
nearest misses move up R̃ (the smooth surrogate of R, ``soft_robustness``) by Adam (``ascend``), each
step cut back along its own line (``BACKTRACK``) to the longest one whose margin is still ≥ m, or, where
none is, taken along the floor's tangent; every iterate is a candidate.
``random_search``: the Monte Carlo sampler's draws with a fault and a margin ≥ m; ``cmaes_search``:
CMA-ES around starts of the same kind. Starts (and, for the ``random-floor`` ablation, random draws)
may be screened from a ``pool`` of draws for the smallest margin ≥ m (``floor_draws``).
All are charged in forward-rollout equivalents: a gradient costs its measured ratio to the forward
pass; the margin work (screening, descent) computes no rollout, and ``summarise`` charges it beside at
its measured cost (``charge_rates``).
``frontier`` bisects over the required margin m for one fault type; ``cross_flights`` flies every
counterexample by every controller; ``random_search_paired`` flies the same screened draws by several
controllers or gain sets, so that their counterexamples pair draw by draw.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._pytree import pytree_dataclass
from ..analysis import Summary
from ..analysis.budget import effective_allocation, minimax_share
from ..analysis.feasibility import GRID_STEP, feasibility, tracking_demand, worst_effectiveness_loss
from ..control.envelope import paper_envelope
from ..physics.thrusters import FAULT_TYPES
from ..sim.rollout import simulate_batch
from ..sim.metrics import SOFT_MAX_SHARPNESS
from ..sim.runner import run_rollouts
from ..sim.sampling import SamplerSpec, draw_parameters, scenario_of_draw
from .montecarlo import RESOLVE_FACTOR, Flight, fault_free, first_onset

# a step that would leave the budget is cut to the longest of these fractions of it that stays within
# (none: the iterate stays where it is)
BACKTRACK = (1.0, 0.5, 0.25, 0.125, 0.0625)
# lengths (in z, the logit of the box) tried by a step down the margin's gradient towards the floor
FLOOR_STEPS = (32.0, 16.0, 8.0, 4.0, 2.0, 1.0, 0.5, 0.25)
INFEASIBLE_RANK = 10.0  # CMA-ES ranks a candidate below the margin at this + its shortfall (R̃ ≤ 1 within)
ONSET_WINDOW = 10.0  # s: counterexamples are distinct by fault type, thruster and onset window


def search_box(spec: SamplerSpec) -> dict:
    """{draw key: (lo, hi)} of the continuous parameters the search moves (the spec's ranges)."""
    ranges = {"onset": spec.onset, "severity": spec.severity, "ramp": spec.ramp, "ripple": spec.ripple,
              "on_time": spec.on_time, "off_time": spec.off_time}
    box = {f"{p}{k}": ranges[k] for p in ("fault_", "second_fault_") for k in ranges}
    box.update({f"current_{k}": getattr(spec, f"current_{k}") for k in ("amplitude", "period", "phase", "heading")})
    box["initial_fraction"] = spec.initial_error
    for name in ("mass", "inertia", "added_mass", "damping_linear", "damping_quadratic", "bg"):
        box[f"model_error_{name}"] = (-spec.model_error, spec.model_error)
    return box


def _used(params) -> dict:
    """{key: mask}: which continuous parameters a start's discrete choices use (``fault_slot``'s rule)."""
    kind = lambda p: np.asarray(params[f"{p}type"])
    mask = {}
    for p in ("fault_", "second_fault_"):
        on = kind(p) != FAULT_TYPES.index("none")
        inc, inter = kind(p) == FAULT_TYPES.index("incipient"), kind(p) == FAULT_TYPES.index("intermittent")
        mask.update({f"{p}onset": on, f"{p}severity": on, f"{p}ramp": inc, f"{p}ripple": inc,
                     f"{p}on_time": inter, f"{p}off_time": inter})
    return mask


@pytree_dataclass
class Starts:
    """The discrete part of the starts (a draw dict without the searched keys), the signs of e(0) and
    which continuous parameters each start's choices use."""

    fixed: dict
    sign: jnp.ndarray  # (n, 6)
    rho0: jnp.ndarray  # (6,)
    max_pitch: jnp.ndarray
    mask: dict  # {key: (n,) bool} the fault parameters the start's types use
    recorded: dict  # {key: (n,)} what the sampler recorded for them (kept where unused)


def starts_of(params, spec: SamplerSpec):
    """The starts and the initial unconstrained z (the draws' own continuous values) of sampler draws."""
    box = search_box(spec)
    rho0 = np.asarray(paper_envelope(spec.envelope).rho0)
    e0 = np.asarray(params["initial_error"])
    values = {k: np.asarray(params[k], float) for k in box if k != "initial_fraction"}
    values["initial_fraction"] = np.clip(np.abs(e0) / rho0, *spec.initial_error)
    mask = _used(params)
    for k, m in mask.items():  # an unused parameter starts mid-box (it has no effect until its type uses it)
        lo, hi = box[k]
        values[k] = np.where(m, values[k], 0.5 * (lo + hi))
    z = {k: _logit((np.clip(v, *box[k]) - box[k][0]) / max(box[k][1] - box[k][0], 1e-12)) for k, v in values.items()}
    fixed = {k: jnp.asarray(v) for k, v in params.items() if k not in box and k != "initial_error"}
    starts = Starts(fixed, jnp.asarray(np.where(e0 >= 0, 1.0, -1.0)), jnp.asarray(rho0),
                    jnp.asarray(spec.max_initial_pitch), {k: jnp.asarray(m) for k, m in mask.items()},
                    {k: jnp.asarray(params[k]) for k in mask})
    return starts, {k: jnp.asarray(v) for k, v in z.items()}


def _logit(u):
    u = np.clip(u, 1e-4, 1 - 1e-4)
    return np.log(u) - np.log1p(-u)


def draws_of(z, starts: Starts, spec: SamplerSpec):
    """The draw dict (jnp) of unconstrained z: every searched value inside its box; a fault parameter
    the start's type does not use keeps the value the sampler recorded."""
    box = search_box(spec)
    x = {k: box[k][0] + (box[k][1] - box[k][0]) * jax.nn.sigmoid(v) for k, v in z.items()}
    for k, m in starts.mask.items():
        x[k] = jnp.where(m, x[k], starts.recorded[k])
    magnitude = x.pop("initial_fraction") * starts.rho0
    magnitude = magnitude.at[..., 4].set(jnp.minimum(magnitude[..., 4], starts.max_pitch))
    return {**starts.fixed, **x, "initial_error": starts.sign * magnitude}


def budget_margin(sc, n_grid):
    """1 − max_t t*(τ_d(t)) of one scenario in JAX (``analysis.feasibility``'s margin, differentiable)."""
    grid = jnp.linspace(0.0, sc.n_steps * sc.dt, n_grid)
    tau = jax.vmap(lambda t: tracking_demand(sc, t))(grid)
    B = effective_allocation(sc.B0, sc.u_max, worst_effectiveness_loss(sc))
    return 1.0 - jnp.max(minimax_share(B, tau))


def soft_robustness(metrics, onset, dt):
    """The search's smooth surrogate of R: 1 − the log-mean-exp of the band ratios q_i (``band_ratio``:
    1 − q_i is the distance to the nearer bound of (4)) after the onset,
        R̃ = 1 − (1/β) log( (1 / 6N) Σ_{t ≥ onset, i} exp(β q_i) ),   N the samples after the onset,
    from ``Metrics.soft_max_band_ratio_after_onset`` (β = ``SOFT_MAX_SHARPNESS``). R̃ ≥ R, and R̃ → R as β grows;
    its gradient is a softmax-weighted sum over every sample after the onset, so the fault's severity
    steers it even when the hard maximum is taken at the onset itself (where R does not depend on it).
    1 for a draw without a fault (nothing to falsify)."""
    soft = metrics.soft_max_band_ratio_after_onset
    after = jnp.isfinite(soft)
    samples = 6.0 * jnp.maximum((metrics.t_last - jnp.where(after, onset, 0.0)) / dt + 1.0, 1.0)
    mean_max = jnp.where(after, soft, 0.0) - jnp.log(samples) / SOFT_MAX_SHARPNESS
    return jnp.where(after, 1.0 - mean_max, 1.0)


def _losses(z, starts, gains, spec, kind, n_grid):
    """Per start: R̃ (``soft_robustness``), with (R, the JAX margin, lost after the onset)."""
    draws = draws_of(z, starts, spec)
    scenarios = jax.vmap(functools.partial(scenario_of_draw, spec=spec, controller=kind))(draws)
    # on one device: the search's batch is one program (split over devices, a traced batch's shard_map
    # under the discrete adjoint stalled on this 2-device CPU host)
    r = simulate_batch(scenarios, gains, metrics_only=True, adjoint="discrete", devices=jax.devices()[:1])
    onset = jnp.min(jnp.where(scenarios.fault.severity > 0, scenarios.fault.onset, jnp.inf), axis=-1)
    robustness = 1.0 - r.metrics.max_band_ratio_after_onset
    budget = _budget_margins(n_grid)(scenarios)
    surrogate = soft_robustness(r.metrics, onset, scenarios.dt)
    return surrogate, (robustness, budget, r.status.violated & (r.status.t_end >= onset))


def _margins_of(z, starts, spec, n_grid):
    """The JAX budget margin of every start's draw (no rollout)."""
    return _budget_margins(n_grid)(jax.vmap(functools.partial(scenario_of_draw, spec=spec))(draws_of(z, starts, spec)))


def _program_spec(spec: SamplerSpec) -> SamplerSpec:
    """The spec with its discrete choices (fault types, the second fault's probability, trajectories) at
    their defaults: those enter a search through its starts, never its program, so the frontier's
    per-fault-type specs share one compiled search."""
    default = SamplerSpec()
    return dataclasses.replace(spec, fault_types=default.fault_types, trajectories=default.trajectories,
                               second_fault_probability=default.second_fault_probability)


@functools.lru_cache(maxsize=8)
def _objective(spec: SamplerSpec, kind: str, n_grid: int):
    """The gradient method's step ``f(z, starts, gains)``: value and gradient of the summed per-start
    surrogates (``_losses``; the starts are independent, so each start's gradient is its own)."""
    def loss(z, starts, gains):
        per_start, aux = _losses(z, starts, gains, spec, kind, n_grid)
        return jnp.sum(per_start), aux
    return jax.jit(jax.value_and_grad(loss, has_aux=True))


@functools.lru_cache(maxsize=8)
def _forward(spec: SamplerSpec, kind: str, n_grid: int):
    """The losses alone (``_losses``), the forward pass the gradient's cost is measured against."""
    return jax.jit(lambda z, starts, gains: _losses(z, starts, gains, spec, kind, n_grid))


@functools.lru_cache(maxsize=8)
def _projection(spec: SamplerSpec, n_grid: int):
    """``f(z, update, starts, margin)``: per start, z + α·update for the largest α of ``BACKTRACK`` whose
    JAX margin is ≥ ``margin``. Where none is (the start sits on the margin's floor and the update
    lowers it), the update's component down the margin's gradient g is removed,
        update_t = update − min(g·update, 0) g / ‖g‖²
    (the step along the floor's tangent plane: onsets, ramps, phases and trades between the faults'
    severities and the current move, the margin to first order does not), and that is backtracked the
    same way; z is kept when neither fits. Returns (z moved, α of the update, α of the tangent step:
    0 where it was not needed or did not fit). The required margin is an argument, so a bisection over
    it compiles once."""
    alphas = jnp.asarray(BACKTRACK)

    def longest(z, update, starts, margin):
        ok = _margins_along(z, update, alphas, starts, spec, n_grid) >= margin  # (A, n)
        return jnp.where(ok.any(axis=0), alphas[jnp.argmax(ok, axis=0)], 0.0)

    def project(z, update, starts, margin):
        alpha = longest(z, update, starts, margin)
        g = jax.grad(lambda z: jnp.sum(_margins_of(z, starts, spec, n_grid)))(z)
        g = _finite(g)
        dot = _per_start(jax.tree_util.tree_map(jnp.multiply, g, update))
        norm2 = _per_start(jax.tree_util.tree_map(jnp.square, g))
        c = jnp.where(norm2 > 0, jnp.minimum(dot, 0.0) / jnp.maximum(norm2, 1e-300), 0.0)
        tangent = jax.tree_util.tree_map(lambda u, x: u - jnp.reshape(c, c.shape + (1,) * (u.ndim - 1)) * x, update, g)
        beta = jnp.where(alpha > 0, 0.0, longest(z, tangent, starts, margin))
        return _along(_along(z, update, alpha), tangent, beta), alpha, beta
    return jax.jit(project)


def _per_start(tree):
    """Σ over every axis but the first (the starts) of each leaf, summed over the leaves."""
    return sum(jnp.sum(jnp.reshape(x, (x.shape[0], -1)), axis=1) for x in jax.tree_util.tree_leaves(tree))


def _along(z, direction, s):
    """z + s·direction, ``s`` (n,) one length per start."""
    return jax.tree_util.tree_map(lambda x, d: x + jnp.reshape(s, s.shape + (1,) * (d.ndim - 1)) * d, z, direction)


def _margins_along(z, direction, lengths, starts, spec, n_grid):
    """(S, n): the JAX margin of every start at z + s·direction, for each of the S ``lengths``."""
    n = starts.sign.shape[0]
    return jax.vmap(lambda s: _margins_of(_along(z, direction, jnp.full((n,), s)), starts, spec, n_grid))(lengths)


def _finite(g):
    """``g`` with every non-finite entry 0: a start whose rollout or margin has no finite gradient (a
    rollout held at an event, a margin at infinity) is not moved by it."""
    return jax.tree_util.tree_map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), g)


def flown_verdicts(s, onset, duration):
    """(lost after the first onset, R to either bound of (4)) of flown draws (``Summary`` ``s``, their
    first onsets): R is ∞ for a draw whose fault never began within ``duration`` (nothing to judge)."""
    lost = ~np.asarray(s.success) & (np.asarray(s.status.t_end, float) >= onset)
    robustness = 1.0 - np.asarray(s.metrics.max_band_ratio_after_onset, float)
    return lost, np.where(onset <= duration, robustness, np.inf)


@functools.lru_cache(maxsize=8)
def _floor_descent(spec: SamplerSpec, n_grid: int):
    """``f(z, starts, margin)``: per start, one step down the JAX margin m(z) towards the required
    ``margin``: along the unit direction of steepest descent d = −∇m/‖∇m‖ (in z), the length of
    ``FLOOR_STEPS`` whose margin is the smallest still ≥ ``margin`` (none below the start's: z kept).
    Returns (z moved, the length taken, the margin there). No rollout: the margin is the budget LP's,
    differentiable almost everywhere (``analysis.budget.minimax_share``)."""
    def descend(z, starts, margin):
        def total(z):
            m = _margins_of(z, starts, spec, n_grid)
            return jnp.sum(m), m
        (_, m0), g = jax.value_and_grad(total, has_aux=True)(z)
        g = _finite(g)
        norm = jnp.sqrt(_per_start(jax.tree_util.tree_map(jnp.square, g)))
        d = jax.tree_util.tree_map(lambda x: -x / jnp.reshape(jnp.maximum(norm, 1e-30), (-1,) + (1,) * (x.ndim - 1)), g)
        lengths = jnp.asarray(FLOOR_STEPS)
        m = _margins_along(z, d, lengths, starts, spec, n_grid)  # (S, n)
        # the length of the lowest margin still ≥ the required one (the margin need not fall monotonically
        # along d: a long step may land higher); none lower than where the start is: it stays
        m = jnp.where((m >= margin) & (norm > 0) & (m < m0), m, jnp.inf)
        pick = jnp.argmin(m, axis=0)
        better = jnp.isfinite(jnp.min(m, axis=0))
        s = jnp.where(better, lengths[pick], 0.0)
        return _along(z, d, s), s, jnp.where(better, jnp.min(m, axis=0), m0)
    return jax.jit(descend)


def _n_grid(spec: SamplerSpec) -> int:
    """Samples of the budget margin's time grid (``analysis.feasibility``'s step)."""
    return int(np.ceil(spec.duration / GRID_STEP)) + 1


def _flight_scenarios(flight: Flight, spec: SamplerSpec, draws):
    """The batched scenarios ``flight`` flies for a dict of draws (its kind and envelope)."""
    build = functools.partial(scenario_of_draw, spec=spec, controller=flight.controller)
    return flight.scenarios(jax.vmap(build)({k: jnp.asarray(v) for k, v in draws.items()}))


def fly_draws(flight: Flight, spec: SamplerSpec, draws) -> Summary:
    """The metrics of ``flight`` on a dict of draws (``run_rollouts``)."""
    return Summary.of(run_rollouts(_flight_scenarios(flight, spec, draws), flight.gains))


def _programs(spec: SamplerSpec, kind: str):
    shared, n_grid = _program_spec(spec), _n_grid(spec)
    return _objective(shared, kind, n_grid), _forward(shared, kind, n_grid), _projection(shared, n_grid)


def _verify(params, flight: Flight, spec: SamplerSpec, margin: float, candidates):
    """Which ``candidates`` (indices into the host draw dict ``params``) are counterexamples for
    ``flight``: lost after the first onset at dt, the numpy LP's margin ≥ ``margin``, the fault-free
    twin kept, the verdict held at dt / 5. Returns a list of records."""
    if not len(candidates):
        return []
    pick = lambda d, idx: {k: jnp.asarray(np.asarray(v)[idx]) for k, v in d.items()}
    sc = jax.vmap(functools.partial(scenario_of_draw, spec=spec))(pick(params, candidates))
    lp = feasibility(sc)["budget_margin"]
    twins = fly_draws(flight, spec, fault_free(params, candidates))
    fine = fly_draws(flight, dataclasses.replace(spec, dt=spec.dt / RESOLVE_FACTOR), pick(params, candidates))
    coarse = fly_draws(flight, spec, pick(params, candidates))
    onset = first_onset({k: np.asarray(v)[candidates] for k, v in params.items()})
    out = []
    for j, i in enumerate(candidates):
        after = lambda s: (not s.success[j]) and float(s.status.t_end[j]) >= onset[j]
        if after(coarse) and after(fine) and lp[j] >= margin and twins.success[j]:
            axes = np.flatnonzero(np.asarray(coarse.status.axis_out[j]))
            out.append({"index": int(i), "budget_margin": float(lp[j]), "t_end": float(coarse.status.t_end[j]),
                        "t_end_fine": float(fine.status.t_end[j]), "axes_out": axes.tolist(),
                        "twin_max_ratio": float(twins.metrics.max_ratio[j]),
                        "draw": {k: np.asarray(v)[i].tolist() for k, v in params.items()}})
    return out


def distinct(records) -> int:
    """Counterexamples distinct by (fault type, thruster, onset window of ``ONSET_WINDOW`` s)."""
    return len({(r["draw"]["fault_type"], r["draw"]["fault_thruster"], int(r["draw"]["fault_onset"] // ONSET_WINDOW))
                for r in records})


def floor_draws(key, n, spec: SamplerSpec, margin=0.0, pool=1, chunk=4096):
    """``n`` host sampler draws of ``key`` with a fault and a budget margin ≥ ``margin``: among the first
    ``pool · n`` such draws, the ``n`` of the smallest margin (``pool`` = 1: the first ``n``), in the
    sampler's order (a random search's cost to its first counterexample counts draws in that order).
    Screened by the JAX margin (equal to the numpy LP, docs/model.md §10), no rollout flown.
    Returns (draws, their margins, the seconds the screening took, the draws it examined: the
    sampler's draws up to the last of the pool, the margins a search is charged for)."""
    if pool < 1:
        raise ValueError(f"pool: must be ≥ 1, got {pool}")
    margins_of = _budget_margins(_n_grid(spec))
    t0, kept, margins, position, part = time.perf_counter(), [], [], [], 0
    while sum(len(m) for m in margins) < pool * n:
        params = jax.device_get(draw_parameters(jax.random.fold_in(key, part), chunk, spec))
        sc = jax.vmap(functools.partial(scenario_of_draw, spec=spec))({k: jnp.asarray(v) for k, v in params.items()})
        m = np.asarray(margins_of(sc), float)
        ok = np.flatnonzero((m >= margin) & (np.asarray(params["fault_type"]) != FAULT_TYPES.index("none")))
        kept.append({k: np.asarray(v)[ok] for k, v in params.items()})
        margins.append(m[ok])
        position.append(part * chunk + ok)
        part += 1
        if part > 64:
            raise ValueError(f"margin: fewer than {pool * n} draws with a fault and a margin ≥ {margin} in "
                             f"{part * chunk} draws of the spec")
    m = np.concatenate(margins)[:pool * n]
    examined = int(np.concatenate(position)[pool * n - 1]) + 1
    order = np.sort(np.argsort(m, kind="stable")[:n])
    draws = {k: np.concatenate([d[k] for d in kept])[:pool * n][order] for k in kept[0]}
    return draws, m[order], time.perf_counter() - t0, examined


def gradient_search(flight: Flight, spec: SamplerSpec, key, starts=256, descent=3, refine=16, iterations=4,
                    margin=0.0, learning_rate=0.1, pool=1, cost_ratio=None, log=print):
    """The gradient method, two gradients in turn (docs/falsify.md):

    1. *down the margin*: ``starts`` draws of ``floor_draws(key, starts, spec, margin, pool)``, each moved
       ``descent`` times down the JAX budget margin's gradient to the lowest margin still ≥ ``margin``
       (``_floor_descent``): no rollout, the draw pushed to where the thrust budget is tightest;
    2. *fly*: every start flown forward once (``starts`` forward rollouts), its losses verified;
    3. *up R̃*: the ``refine`` nearest misses (the smallest R among the starts kept) moved by ``ascend``
       for ``iterations`` Adam steps on R̃, each costing ``refine`` gradients.

    Returns a record with the counterexamples (each with the cost, in forward equivalents, at which it
    was first seen and the ``phase`` that found it), the history (the cost and the smallest R so far
    after the flight and after each ascent iteration), the gradient's cost ratio, and what the margin
    work took: ``screening_seconds``, ``examined`` (draws the screening examined) and
    ``descent_seconds`` (charged by ``summarise`` against a rollout's measured seconds)."""
    if refine < 0 or refine > starts:
        raise ValueError(f"refine: must be in [0, starts = {starts}], got {refine}")
    if (refine == 0) != (iterations == 0):
        raise ValueError(f"refine {refine}, iterations {iterations}: the ascent needs both or neither")
    if descent < 0:
        raise ValueError(f"descent: must be ≥ 0, got {descent}")
    if flight.envelope is not None:
        raise ValueError(f"flight {flight.label}: the search flies the spec's envelope, not a tuned one")
    params, _, screening, examined = floor_draws(key, starts, spec, margin, pool)
    draws, descent_seconds = _descended(params, spec, descent, margin)
    s = fly_draws(flight, spec, draws)
    onset = first_onset(draws)
    lost, robustness = flown_verdicts(s, onset, spec.duration)
    found = [{**r, "cost": float(starts), "phase": "descent", "iteration": -1}
             for r in _verify(draws, flight, spec, margin, np.flatnonzero(lost))]
    best = float(np.min(robustness))
    history = [{"iteration": -1, "cost": float(starts), "min_robustness": best, "counterexamples": len(found)}]
    log(f"  gradient: {starts} starts down the margin ({descent_seconds:.0f} s) and flown: min R {best:.4f}, "
        f"{len(found)} counterexamples")
    record = {"method": "gradient", "cost_ratio": cost_ratio, "screening_seconds": screening, "examined": examined,
              "descent_seconds": descent_seconds, "history": history, "counterexamples": found}
    if refine == 0:
        return record
    kept = np.flatnonzero(~lost & np.isfinite(robustness))
    near = kept[np.argsort(robustness[kept], kind="stable")[:refine]]
    if len(near) < refine:  # fewer misses than asked: the nearest are repeated (each its own start)
        near = np.resize(near, refine) if len(near) else np.resize(np.arange(starts), refine)
    up = ascend(flight, spec, {k: v[near] for k, v in draws.items()}, iterations, margin, learning_rate, cost_ratio,
                log)
    offset = float(starts)
    for c in up["counterexamples"]:
        found.append({**c, "index": int(near[c["index"]]), "cost": offset + c["cost"], "phase": "ascent"})
    for h in up["history"]:
        history.append({**h, "cost": offset + h["cost"], "min_robustness": min(best, h["min_robustness"]),
                        "counterexamples": sum(1 for c in found if c["cost"] <= offset + h["cost"])})
    record.update(cost_ratio=up["cost_ratio"], refined=near.tolist(), final_draws=up["final_draws"],
                  final_robustness=up["final_robustness"])
    return record


def _descended(params, spec: SamplerSpec, descent, margin):
    """(the host draws ``params`` moved ``descent`` times by ``_floor_descent``, the seconds it took,
    its compilation excluded)."""
    start, z = starts_of(params, spec)
    m = jnp.asarray(float(margin))
    down = _floor_descent(_program_spec(spec), _n_grid(spec)).lower(z, start, m).compile()
    t0 = time.perf_counter()
    for _ in range(descent):
        z, _, _ = down(z, start, m)
    jax.block_until_ready(z)
    seconds = time.perf_counter() - t0
    return {k: np.asarray(v) for k, v in jax.device_get(draws_of(z, start, spec)).items()}, seconds


def ascend(flight: Flight, spec: SamplerSpec, initial: dict, iterations=8, margin=0.0, learning_rate=0.1,
           cost_ratio=None, log=print):
    """R̃'s ascent alone, the gradient method's third phase: from the host draw dict ``initial`` (each
    draw within the margin), ``iterations`` Adam steps on R̃ with every iterate projected into the
    margin (``_projection``). Returns a record with every candidate's verification, the history (per
    iteration: the cost in forward equivalents, the smallest R so far and how the margin constrained
    the steps), the counterexamples (with the cost at which each was first seen) and the final draws
    with their R."""
    if flight.envelope is not None:
        raise ValueError(f"flight {flight.label}: the search flies the spec's envelope, not a tuned one")
    params = {k: np.asarray(v) for k, v in initial.items() if k != "budget_margin"}
    starts = len(params["fault_type"])
    start, z = starts_of(params, spec)
    step, forward, project = _programs(spec, flight.controller)
    gains, m = flight.gains, jnp.asarray(float(margin))
    opt = optax.adam(learning_rate)
    state = opt.init(z)
    ratio = cost_ratio if cost_ratio is not None else gradient_cost_ratio(step, forward, z, start, gains)
    history, found, seen, best, t0 = [], [], set(), np.inf, time.perf_counter()
    for it in range(iterations):
        (value, (robustness, budget, lost_after)), g = step(z, start, gains)
        # a start whose surrogate has no finite gradient (a rollout held at an event) stays where it is
        g = _finite(g)
        draws = jax.device_get(draws_of(z, start, spec))
        cost = (it + 1) * starts * ratio
        within = np.asarray(budget) >= margin
        hits = [i for i in np.flatnonzero(np.asarray(lost_after) & within) if i not in seen]
        for record in _verify(draws, flight, spec, margin, hits):
            seen.add(record["index"])
            found.append({**record, "cost": cost, "iteration": it})
        best = min(best, float(np.min(np.asarray(robustness)[within], initial=np.inf)))
        updates, state = opt.update(g, state, z)
        z, alpha, beta = project(z, updates, start, m)
        # how the margin constrained the step: starts held where they were (neither the step nor its
        # tangent part fitted), starts whose step was shortened, starts moved along the floor's tangent
        alpha, beta = np.asarray(alpha), np.asarray(beta)
        history.append({"iteration": it, "cost": cost, "min_robustness": best, "counterexamples": len(found),
                        "held_by_budget": int(np.sum((alpha == 0.0) & (beta == 0.0))),
                        "along_the_floor": int(np.sum(beta > 0.0)),
                        "shortened_by_budget": int(np.sum((alpha > 0.0) & (alpha < 1.0))),
                        "seconds": time.perf_counter() - t0})
        log(f"  ascent [{it + 1}/{iterations}] min R {best:.4f}, {len(found)} counterexamples, "
            f"{cost:.0f} forward-equivalents; the margin held {history[-1]['held_by_budget']} of {starts} starts")
    final = jax.device_get(draws_of(z, start, spec))
    return {"method": "ascent", "cost_ratio": ratio, "history": history,
            "counterexamples": found, "final_draws": {k: np.asarray(v).tolist() for k, v in final.items()},
            "final_robustness": np.asarray(robustness).tolist()}


def gradient_cost_ratio(step, forward, z, start, gains, repeats=2):
    """The gradient's wall time over the forward pass's (the same losses, ``_forward``), on the same
    batch, both compiled first."""
    jax.block_until_ready(forward(z, start, gains))
    jax.block_until_ready(step(z, start, gains))
    timed = lambda f: min(_seconds(f) for _ in range(repeats))
    return timed(lambda: step(z, start, gains)) / timed(lambda: forward(z, start, gains))


def _seconds(f):
    t = time.perf_counter()
    jax.block_until_ready(f())
    return time.perf_counter() - t


@functools.lru_cache(maxsize=4)
def _budget_margins(n_grid: int):
    return jax.jit(jax.vmap(lambda sc: budget_margin(sc, n_grid)))


def random_search(flight: Flight, spec: SamplerSpec, key, budget, margin=0.0, pool=1, chunk=512, log=print):
    """Random search: ``budget`` forward rollouts of ``floor_draws`` (chunks of ``chunk`` from
    ``fold_in(key, chunk index)``): ``pool`` = 1, the sampler's draws with a fault and a margin ≥
    ``margin`` (uniform random search under the constraint); ``pool`` > 1, the lowest-margin share of
    them (the ``random-floor`` ablation: the gradient's start screening without the gradient). Each
    candidate is verified as the gradient's are. Its history: after each chunk, the smallest R so far
    among the draws whose fault began."""
    return random_search_paired([flight], spec, key, budget, margin, pool, chunk, log)["runs"][flight.label]


def random_search_paired(flights, spec: SamplerSpec, key, budget, margin=0.0, pool=1, chunk=512, log=print):
    """``random_search`` for several flights on the same draws: each chunk of ``floor_draws`` is screened
    once and flown by every flight, so the flights' counterexamples are paired draw by draw. Returns per
    flight label its ``random_search`` record, and per label whether each draw is a verified
    counterexample."""
    labels = [f.label for f in flights]
    if len(set(labels)) != len(labels):
        raise ValueError(f"flights: labels must be distinct, got {labels}")
    found, history = {label: [] for label in labels}, {label: [] for label in labels}
    best = {label: np.inf for label in labels}
    falsified = {label: np.zeros(int(budget), bool) for label in labels}
    done, part, screening, examined = 0, 0, 0.0, 0
    while done < budget:
        n = int(min(chunk, budget - done))
        params, _, seconds, looked = floor_draws(jax.random.fold_in(key, part), n, spec, margin, pool)
        screening, examined = screening + seconds, examined + looked
        onset = first_onset(params)
        for f in flights:
            lost, robustness = flown_verdicts(fly_draws(f, spec, params), onset, spec.duration)
            records = _verify(params, f, spec, margin, np.flatnonzero(lost))
            found[f.label] += [{**r, "cost": done + r["index"] + 1} for r in records]
            falsified[f.label][[done + r["index"] for r in records]] = True
            best[f.label] = min(best[f.label], float(np.min(robustness, initial=np.inf)))
            history[f.label].append({"cost": done + n, "min_robustness": best[f.label],
                                     "counterexamples": len(found[f.label])})
        done, part = done + n, part + 1
        log(f"  random {done}/{budget}: " + ", ".join(f"{k} {len(v)} counterexamples" for k, v in found.items()))
    method = "random" if pool == 1 else "random-floor"
    runs = {label: {"method": method, "cost_ratio": 1.0, "pool": pool, "screening_seconds": screening,
                    "examined": examined,
                    "history": history[label], "counterexamples": found[label]} for label in labels}
    return {"runs": runs, "falsified": falsified}


def _flat(z):
    keys = sorted(z)
    shapes = {k: np.shape(z[k])[1:] for k in keys}
    flat = np.concatenate([np.reshape(np.asarray(z[k]), (np.shape(z[k])[0], -1)) for k in keys], axis=1)

    def unflat(x):
        out, i = {}, 0
        for k in keys:
            size = int(np.prod(shapes[k]))
            out[k] = jnp.asarray(x[:, i:i + size].reshape((len(x),) + shapes[k]))
            i += size
        return out
    return flat, unflat


def _repeat(starts: Starts, times) -> Starts:
    """Every start ``times`` times in a row (the per-start fields; ρ₀ and the pitch cap are shared)."""
    rep = lambda tree: jax.tree_util.tree_map(lambda x: jnp.repeat(x, times, axis=0), tree)
    return dataclasses.replace(starts, fixed=rep(starts.fixed), sign=rep(starts.sign), mask=rep(starts.mask),
                               recorded=rep(starts.recorded))


def cmaes_search(flight: Flight, spec: SamplerSpec, key, budget, starts=32, population=8, sigma=1.0, margin=0.0,
                 pool=1, log=print):
    """CMA-ES (the ``cmaes`` package) from the same kind of starts as the gradient method
    (``floor_draws``): one independent CMA-ES per start on its unconstrained z, every generation's
    ``starts × population`` candidates flown in one batch, until ``budget`` forward rollouts are spent.
    Candidates are ranked by R̃, every one below the margin after every one within it
    (``INFEASIBLE_RANK`` + its shortfall)."""
    from cmaes import CMA

    params, _, screening, examined = floor_draws(key, starts, spec, margin, pool)
    start, z = starts_of(params, spec)
    flat, unflat = _flat(z)
    _, forward, _ = _programs(spec, flight.controller)
    many = _repeat(start, population)
    seed = int(jax.random.randint(key, (), 0, 2**31 - 1))
    es = [CMA(mean=flat[i], sigma=sigma, population_size=population, seed=seed + i) for i in range(starts)]
    found, seen, cost, generation, history, best = [], set(), 0, 0, [], np.inf
    while cost + starts * population <= budget:
        x = np.stack([np.stack([e.ask() for _ in range(population)]) for e in es])  # (starts, population, D)
        per, (robustness, lp, lost_after) = forward(unflat(x.reshape(starts * population, -1)), many, flight.gains)
        cost += starts * population
        shortfall = np.minimum(margin - np.asarray(lp, float), INFEASIBLE_RANK)  # -inf margins rank last, finitely
        per = np.where(shortfall > 0, INFEASIBLE_RANK + shortfall, np.asarray(per, float)).reshape(starts, population)
        for i, e in enumerate(es):
            e.tell([(x[i, j], float(per[i, j])) for j in range(population)])
        hits = np.flatnonzero(np.asarray(lost_after) & (np.asarray(lp) >= margin))
        hits = [h for h in hits if h // population not in seen]
        if hits:
            draws = jax.device_get(draws_of(unflat(x.reshape(starts * population, -1)), many, spec))
            for record in _verify(draws, flight, spec, margin, hits):
                seen.add(record["index"] // population)
                found.append({**record, "cost": cost, "iteration": generation})
        generation += 1
        within = np.asarray(lp) >= margin
        best = min(best, float(np.min(np.asarray(robustness)[within], initial=np.inf)))
        history.append({"iteration": generation - 1, "cost": cost, "min_robustness": best,
                        "counterexamples": len(found)})
        log(f"  cma-es generation {generation}: min R {best:.4f}, {len(found)} counterexamples, {cost} forward rollouts")
    return {"method": "cma-es", "cost_ratio": 1.0, "screening_seconds": screening, "examined": examined,
            "history": history,
            "counterexamples": found}


def summarise(runs: dict, budget: float, margin_ratio=None, rollout_seconds=None) -> dict:
    """Per method (``runs``: {method: [one search record per seed]}, each seed at ``budget`` forward
    equivalents of rollouts and gradients): the falsification rate over seeds with its Wilson interval,
    the median cost to the first counterexample, the counterexamples, the distinct ones, and the forward
    equivalents per counterexample. With ``margin_ratio`` (a JAX margin's seconds over a forward
    rollout's) and ``rollout_seconds``, the margin work is charged too: the screening's examined draws at
    ``margin_ratio`` each and the gradient's descent at its seconds over ``rollout_seconds``."""
    from ..analysis.statistics import wilson_interval

    summary = {}
    for method, results in runs.items():
        firsts = [min(c["cost"] for c in r["counterexamples"]) for r in results if r["counterexamples"]]
        every = [c for r in results for c in r["counterexamples"]]
        spent = budget * len(results)
        row = {"seeds": len(results), "falsified": len(firsts),
               "falsified_interval_95": list(wilson_interval(len(firsts), len(results))),
               "median_cost_to_first": float(np.median(firsts)) if firsts else None,
               "counterexamples": len(every), "distinct": distinct(every), "forward_equivalents": spent,
               "per_counterexample": spent / len(every) if every else None}
        if margin_ratio is not None:
            margins = sum(r.get("examined", 0) * margin_ratio + r.get("descent_seconds", 0.0) / rollout_seconds
                          for r in results)
            row.update(margin_forward_equivalents=margins,
                       per_counterexample_charged=(spent + margins) / len(every) if every else None)
        summary[method] = row
    return summary


def charge_rates(flight: Flight, spec: SamplerSpec, seed=0, rollouts=512, margins=4096, repeats=2):
    """(seconds of one forward rollout, seconds of one JAX margin), each the best of ``repeats`` warm
    timings on sampler draws: ``rollouts`` flown by ``fly_draws`` (how every method flies its draws) and
    ``margins`` screened by ``floor_draws``'s program (the chunk it screens in), drawn from ``seed``."""
    params = jax.device_get(draw_parameters(jax.random.PRNGKey(seed), margins, spec))
    sc = jax.vmap(functools.partial(scenario_of_draw, spec=spec))({k: jnp.asarray(v) for k, v in params.items()})
    margins_of = _budget_margins(_n_grid(spec))
    fly = {k: np.asarray(v)[:rollouts] for k, v in params.items()}
    fly_draws(flight, spec, fly)
    jax.block_until_ready(margins_of(sc))
    timed = lambda f: min(_seconds(f) for _ in range(repeats))
    return (timed(lambda: fly_draws(flight, spec, fly).success) / rollouts, timed(lambda: margins_of(sc)) / margins)


def run_falsification(flight: Flight, spec: SamplerSpec, seeds=3, starts=256, descent=3, refine=16, iterations=4,
                      margin=0.0, cmaes=False, cmaes_starts=16, pool=1, cost_ratio=None, first_seed=0, charge=True,
                      log=print):
    """Every method for each seed at the same cost in forward equivalents of rollouts and gradients (the
    gradient method's, ``starts`` + ``refine`` · ``iterations`` · its measured gradient ratio;
    ``cost_ratio`` fixes the ratio instead): per method, ``summarise``'s numbers. ``charge`` measures
    what a rollout and a margin cost (``charge_rates``) and charges the margin work as well. ``pool`` > 1
    screens the gradient's and CMA-ES's starts for the floor (``floor_draws``) and adds ``random-floor``,
    random search over the same screening."""
    if pool < 1:
        raise ValueError(f"pool: must be ≥ 1, got {pool}")
    runs = {"gradient": [], "random": [], **({"random-floor": []} if pool > 1 else {})}
    ratio = cost_ratio
    for seed in range(first_seed, first_seed + seeds):
        key = jax.random.PRNGKey(seed)
        log(f"seed {seed}: gradient search, {starts} starts down the margin, the {refine} nearest misses × "
            f"{iterations} ascent iterations")
        g = gradient_search(flight, spec, jax.random.fold_in(key, 0), starts, descent, refine, iterations, margin,
                            pool=pool, cost_ratio=ratio, log=log)
        ratio = g["cost_ratio"] if g["cost_ratio"] is not None else ratio  # measured once, on the first ascent
        budget = int(round(starts + refine * iterations * (ratio or 0.0)))
        log(f"seed {seed}: random search, {budget} draws (the gradient run's cost)")
        runs["gradient"].append(g)
        runs["random"].append(random_search(flight, spec, jax.random.fold_in(key, 1), budget, margin, log=log))
        if pool > 1:
            log(f"seed {seed}: random search over the floor screening (pool {pool}), {budget} draws")
            runs["random-floor"].append(random_search(flight, spec, jax.random.fold_in(key, 3), budget, margin, pool,
                                                      log=log))
        if cmaes:
            log(f"seed {seed}: CMA-ES from {cmaes_starts} starts, {budget} forward rollouts")
            runs.setdefault("cma-es", []).append(cmaes_search(flight, spec, jax.random.fold_in(key, 2), budget,
                                                              cmaes_starts, margin=margin, pool=pool, log=log))
    budget = starts + refine * iterations * (ratio or 0.0)
    rates = charge_rates(flight, spec) if charge else (None, None)
    return {"spec": spec.to_dict(), "margin": margin, "starts": starts, "descent": descent, "refine": refine,
            "iterations": iterations, "cmaes_starts": cmaes_starts, "pool": pool, "cost_ratio": ratio,
            "rollout_seconds": rates[0], "margin_seconds": rates[1],
            "margin_ratio": None if rates[1] is None else rates[1] / rates[0],
            "budget_forward_equivalents": budget,
            "summary": summarise(runs, budget, None if rates[1] is None else rates[1] / rates[0], rates[0]),
            "runs": runs}


def fault_type_spec(spec: SamplerSpec, fault_type: str) -> SamplerSpec:
    """``spec`` with every draw's fault of ``fault_type`` and no second fault: the frontier's search space
    for one fault type."""
    if fault_type not in FAULT_TYPES[1:]:
        raise ValueError(f"fault_type: must be one of {FAULT_TYPES[1:]}, got {fault_type!r}")
    return dataclasses.replace(spec, fault_types=(fault_type,), second_fault_probability=0.0)


def frontier(flight: Flight, spec: SamplerSpec, fault_type: str, low=-0.4, high=0.1, probes=5, tolerance=0.02,
             seeds=1, starts=64, descent=3, refine=8, iterations=2, pool=1, cost_ratio=None, log=print):
    """The fault-tolerance frontier of ``flight`` for one fault type: the largest budget margin at which a
    search (gradient and random at the same cost, ``run_falsification``) finds a counterexample, by
    bisection over the required margin in [``low``, ``high``]; ``pool`` screens the starts
    (``floor_draws``) and adds ``random-floor``.

    A probe at margin m that finds counterexamples raises the lower end to the largest LP margin among
    them (each is ≥ m); one that finds none lowers the upper end to m. The answer is a bracket: a
    verified counterexample at ``found`` and none found at ``none_found_above`` (the lowest empty probe
    above it) in ``budget_forward_equivalents`` × ``seeds`` per method, a search result and not a bound.
    Returns the bracket, every probe's summary and every counterexample (with the margin probed)."""
    if not low < high:
        raise ValueError(f"frontier: low must be below high, got [{low}, {high}]")
    typed = fault_type_spec(spec, fault_type)
    record = {"label": flight.label, "fault_type": fault_type, "probes": [], "counterexamples": []}

    def probe(margin):
        log(f"{flight.label} / {fault_type}: probe at margin ≥ {margin:+.4f}")
        r = run_falsification(flight, typed, seeds, starts, descent, refine, iterations, margin, pool=pool,
                              cost_ratio=record.get("cost_ratio"), first_seed=len(record["probes"]) * seeds,
                              charge=False, log=lambda *_: None)
        record["cost_ratio"], record["budget_forward_equivalents"] = r["cost_ratio"], r["budget_forward_equivalents"]
        found = [{"method": method, "probe_margin": margin, **c} for method, runs in r["runs"].items()
                 for run in runs for c in run["counterexamples"]]
        record["counterexamples"] += found
        best = max((c["budget_margin"] for c in found), default=None)
        record["probes"].append({"margin": margin, "summary": r["summary"], "largest_margin_found": best})
        log(f"  {len(found)} counterexamples" + ("" if best is None else f", the largest margin {best:+.4f}"))
        return best

    record["cost_ratio"] = cost_ratio
    lo = probe(low)
    hi = None
    if lo is not None:
        found_high = probe(high) if high > lo else lo
        if found_high is None:
            hi = high
            while len(record["probes"]) < probes and hi - lo > tolerance:
                margin = 0.5 * (lo + hi)
                best = probe(margin)
                if best is None:
                    hi = margin
                else:
                    lo = max(lo, best)
            hi = hi if hi > lo else None  # a later probe found one above an earlier empty probe
        else:
            lo = max(lo, found_high)
    record.update({"found": lo, "none_found_above": hi if lo is not None else low, "seeds": seeds,
                   "starts": starts, "descent": descent, "refine": refine, "iterations": iterations, "pool": pool})
    return record


def cross_flights(records, flights, spec: SamplerSpec):
    """Every counterexample of ``records`` (frontier records of any flight) flown by every flight on the
    same draw: {label: (n,) kept} and the pairs' McNemar tables (``analysis.statistics.paired``)."""
    from ..analysis.statistics import paired

    draws = [c["draw"] for r in records for c in r["counterexamples"]]
    if not draws:
        return {"n": 0, "kept": {}, "pairs": {}}
    params = {k: np.asarray([d[k] for d in draws]) for k in draws[0]}
    kept = {f.label: np.asarray(fly_draws(f, spec, params).success) for f in flights}
    labels = [f.label for f in flights]
    pairs = {f"{a} vs {b}": paired(kept[a], kept[b]) for i, a in enumerate(labels) for b in labels[i + 1:]}
    return {"n": len(draws), "kept": {k: v.tolist() for k, v in kept.items()}, "pairs": pairs}


def run_frontier(flights, spec: SamplerSpec, fault_types=FAULT_TYPES[1:], low=-0.4, high=0.1, probes=5,
                 tolerance=0.02, seeds=1, starts=64, descent=3, refine=8, iterations=2, pool=1, log=print):
    """``frontier`` for every flight and fault type (one cost ratio, measured on the first search, for
    all), then every counterexample flown by every flight (``cross_flights``)."""
    records, ratio = [], None
    for flight in flights:
        for fault_type in fault_types:
            r = frontier(flight, spec, fault_type, low, high, probes, tolerance, seeds, starts, descent, refine,
                         iterations, pool, cost_ratio=ratio, log=log)
            ratio = r["cost_ratio"]
            records.append(r)
    traces = {}
    for flight in flights:
        for r in records:
            if r["label"] == flight.label and r["counterexamples"]:
                best = max(r["counterexamples"], key=lambda c: c["budget_margin"])
                traces[(flight.label, r["fault_type"])] = counterexample_trace(flight, spec, best["draw"])
    return {"spec": spec.to_dict(), "low": low, "high": high, "probes": probes, "tolerance": tolerance,
            "pool": pool, "cost_ratio": ratio, "frontiers": records, "cross": cross_flights(records, flights, spec),
            "traces": traces}


def counterexample_trace(flight: Flight, spec: SamplerSpec, draw: dict, save_every=10) -> dict:
    """The recorded errors of one counterexample's rollout (host arrays: t, e, rho, the band's lo and hi
    of (4), alive), for its figure."""
    from ..control.envelope import band
    from ..sim.rollout import simulate

    params = {k: jnp.asarray(v) for k, v in draw.items()}
    sc = flight.scenarios(scenario_of_draw(params, spec, controller=flight.controller))
    trace = jax.device_get(simulate(sc, flight.gains, save_every=save_every).trace)
    lo, hi = (np.asarray(v) for v in band(sc.envelope, trace.e[0]))
    return {"t": np.asarray(trace.t), "e": np.asarray(trace.e), "rho": np.asarray(trace.rho), "lo": lo, "hi": hi,
            "alive": np.asarray(trace.alive)}
