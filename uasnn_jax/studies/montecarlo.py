"""The Monte Carlo study: sampled scenarios flown by several controllers / gain sets on the same
draws (common random numbers), and its statistics (no files: ``uasnn_jax.output.montecarlo``)."""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..analysis.feasibility import feasibility, feasible_draws
from ..analysis.statistics import difference_interval, paired, percentiles, rate
from ..analysis.summary import Summary
from ..control.gains import paper_gains
from ..control.interface import Controller
from ..physics.thrusters import FAULT_TYPES, N_THRUSTERS
from ..sim.runner import CHUNK_SIZE, run_rollouts
from ..sim.sampling import SamplerSpec, sample_scenarios, scenario_of_draw
from ..sim.scenario import with_envelope


@dataclasses.dataclass(frozen=True)
class Flight:
    """One arm of the study: a label, the scenario kind (a ``CONTROLLERS`` name: a baseline law flies
    "tsppc"'s, the envelope (5) as its specification), the controller that flies it (``Gains`` for
    TSPPC/PPC, or any ``Controller``), and optionally the envelope's k and t_f of (5) (6-vectors) in
    place of the spec's preset."""

    label: str
    controller: str
    gains: Controller
    envelope: tuple | None = None  # (k, t_f)

    def scenarios(self, scenarios):
        """``scenarios`` with this flight's envelope (unchanged without one)."""
        return scenarios if self.envelope is None else with_envelope(scenarios, *self.envelope)


# what a Monte Carlo holds per draw (the batched scenario, its draws and its thrust budget, on the host
# and on the device) and per draw and flight (metrics, status, derived columns, the records written)
BYTES_PER_DRAW = 16_384
BYTES_PER_DRAW_AND_FLIGHT = 2_048
STUDY_MEMORY_SHARE = 0.5  # of the machine's memory
PLANNING_RATE = 3e5  # scenario-steps per second on a 2-core CPU, for the run-time estimate only
LONGEST_RUN_S = 7 * 86_400


def check_study_size(n, spec, flights):
    """Refuse, before any compute, a study whose arrays would not fit in ``STUDY_MEMORY_SHARE`` of the
    machine's memory or that would run for more than a week, with the estimate and the ways out."""
    from ..sim.checks import machine_memory

    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n: must be a positive integer, got {n!r}")
    need = n * (BYTES_PER_DRAW + flights * BYTES_PER_DRAW_AND_FLIGHT)
    limit = STUDY_MEMORY_SHARE * machine_memory()
    hours = n * spec.n_steps * flights * 1.1 / PLANNING_RATE / 3600  # the dt/5 reruns add about a tenth
    ways = ("run it as several studies of smaller --n with different --seed values, or over several machines "
            "(--coordinator, --num-processes)")
    if limit and need > limit:
        raise ValueError(f"--n {n}: the study would hold about {need / 2**30:.1f} GiB, above "
                         f"{STUDY_MEMORY_SHARE:.0%} of this machine's {machine_memory() / 2**30:.1f} GiB "
                         f"(and run for about {hours:.3g} h); {ways}")
    if hours * 3600 > LONGEST_RUN_S:
        raise ValueError(f"--n {n}: the study would run for about {hours / 24:.3g} days at "
                         f"{PLANNING_RATE:.0e} scenario-steps/s; {ways}")


LABEL_CHARACTERS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.@-+")


def check_flight_labels(flights):
    """Every flight's label unique, non-empty and free of "/" (the separator of ``metrics.npz``'s
    per-flight arrays): results are keyed by label, so two flights with one label would overwrite
    each other."""
    seen = set()
    for f in flights:
        if not f.label or not set(f.label) <= LABEL_CHARACTERS:
            raise ValueError(f"flights: label {f.label!r} must be non-empty letters, digits and _ . @ - +")
        if f.label in seen:
            raise ValueError(f"flights: two flights are labelled {f.label!r}; every flight needs its own label")
        seen.add(f.label)


def default_flights(gains=None):
    gains = gains if gains is not None else paper_gains()
    return (Flight("tsppc", "tsppc", gains), Flight("ppc", "ppc", gains))


# outcome codes 0–5; "after_fault": lost after a fault's onset within the budget while the same draw without
# its faults (the fault-free twin) is kept, so the fault caused the loss; "lost_regardless": the twin is lost too
TAXONOMY = ("kept", "beyond_budget", "before_fault", "after_fault", "unresolved", "lost_regardless")
BOUNDARY_RATIO = 0.95  # a kept rollout with max |e|/ρ above this is a boundary draw
RESOLVE_FACTOR = 5  # the verdict check reruns at dt / RESOLVE_FACTOR
SEVERITY_BANDS = (0.0, 0.25, 0.5, 0.75, 1.0 + 1e-9)


@dataclasses.dataclass(frozen=True)
class Resolution:
    """The verdict check of one flight: boundary draws rerun at a finer step."""

    boundary: np.ndarray  # (n,) bool: violated, or kept with max |e|/ρ > BOUNDARY_RATIO
    rerun: np.ndarray  # (r,) indices of the draws rerun (all boundary draws, or a stratified sample)
    fine_success: np.ndarray  # (r,) bool: the verdict at dt_fine
    dt_fine: float
    twins: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, int))  # draws flown without faults
    twin_success: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))

    def unresolved(self, coarse_success) -> np.ndarray:
        """(n,) bool: rerun, and the verdict changed."""
        out = np.zeros(len(coarse_success), bool)
        out[self.rerun] = self.fine_success != np.asarray(coarse_success)[self.rerun]
        return out

    def regardless(self, n) -> np.ndarray:
        """(n,) bool: flown again without its faults (``fault_free``), and lost all the same."""
        out = np.zeros(n, bool)
        out[self.twins] = ~self.twin_success
        return out


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    n: int
    seed: int
    spec: SamplerSpec
    flights: tuple
    params: dict  # {name: (n, …) numpy array}: the draws, shared by every flight
    summaries: dict  # {label: Summary}
    wall_time_s: dict  # {label: seconds, compilation included}
    feasibility: dict  # ``analysis.feasibility`` of the draws (budget_margin, …), shared by every flight
    resolutions: dict  # {label: Resolution}


def first_onset(params) -> np.ndarray:
    """(n,) the earliest onset of a present fault (∞ for a draw without a fault)."""
    on1 = np.where(np.asarray(params["fault_type"]) > 0, np.asarray(params["fault_onset"], float), np.inf)
    on2 = np.where(np.asarray(params["second_fault_type"]) > 0, np.asarray(params["second_fault_onset"], float), np.inf)
    return np.minimum(on1, on2)


def fault_type_flown(params, horizon) -> np.ndarray:
    """(n,) each draw's fault type as flown: 0 (no fault) where no fault began within the horizon, so
    that a fault that never started is never counted as tolerated, nor in a fault penalty."""
    kind = np.asarray(params["fault_type"])
    return np.where(first_onset(params) < horizon, kind, 0)


def boundary_draws(s: Summary) -> np.ndarray:
    """Rollouts whose verdict a finer step could change: lost, or kept close to the band."""
    return ~s.success | (np.asarray(s.metrics.max_ratio) > BOUNDARY_RATIO)


def stratified_sample(rng, strata, eligible, size) -> np.ndarray:
    """Indices of ``eligible`` draws, ``size`` in all (all of them if fewer), allocated to the
    strata in proportion to their eligible counts (largest remainders), sorted."""
    idx = np.flatnonzero(eligible)
    if size >= idx.size:
        return idx
    labels, counts = np.unique(strata[idx], return_counts=True)
    quota = counts * size / idx.size
    take = np.floor(quota).astype(int)
    take[np.argsort(quota - take)[::-1][: size - take.sum()]] += 1
    picked = [rng.choice(idx[strata[idx] == lab], k, replace=False) for lab, k in zip(labels, take)]
    return np.sort(np.concatenate(picked))


def outcome(s: Summary, margin, onset, unresolved, regardless=None) -> np.ndarray:
    """(n,) the ``TAXONOMY`` code of every rollout: unresolved (the finer step changed the
    verdict) first, then kept, beyond the budget (margin < 0), lost before any fault's onset
    (initial transient, or no fault at all), lost after an onset within the budget: caused by the
    fault, or lost regardless where ``regardless`` ((n,) bool: the fault-free twin was lost too)."""
    ok = s.success
    t_end = np.asarray(s.status.t_end, float)
    code = np.where(ok, 0, np.where(margin < 0, 1, np.where(t_end < onset, 2, 3)))
    if regardless is not None:
        code = np.where((code == 3) & regardless, 5, code)
    return np.where(unresolved, 4, code)


def fault_free(params: dict, index) -> dict:
    """The draws ``index`` of ``params`` with their faults removed and everything else the same
    (current, model error, start, trajectory): the counterfactual twins of an attribution."""
    twin = {k: np.asarray(v)[index] for k, v in params.items()}
    for prefix in ("fault_", "second_fault_"):
        twin[f"{prefix}type"] = np.zeros_like(twin[f"{prefix}type"])
        twin[f"{prefix}severity"] = np.zeros_like(twin[f"{prefix}severity"])
    return twin


def _attribute(s, params, feasible, resolution, spec, flight, run):
    """Fly every draw the flight lost after a fault's onset within the budget again without its
    faults (``fault_free``); returns the resolution with the twins' verdicts."""
    code = outcome(s, feasible["budget_margin"], first_onset(params), resolution.unresolved(s.success))
    twins = np.flatnonzero(code == 3)
    if not twins.size:
        return resolution
    build = functools.partial(scenario_of_draw, spec=spec, controller=flight.controller)
    part = flight.scenarios(jax.vmap(build)({k: jnp.asarray(v) for k, v in fault_free(params, twins).items()}))
    return dataclasses.replace(resolution, twins=twins, twin_success=run(part))


def run_montecarlo(n=4096, seed=0, spec: SamplerSpec = SamplerSpec(), flights=None, chunk_size=CHUNK_SIZE, devices=None,
                   progress=None, resolve=1024, within_budget=False) -> MonteCarloResult:
    """Every flight on the same n draws of ``spec`` from ``PRNGKey(seed)``, the feasibility margin of
    every draw, and the verdict check: up to ``resolve`` boundary draws per flight (all of them if
    there are fewer; else a sample stratified by verdict and fault type) rerun at dt / 5.
    ``within_budget``: n draws within the thrust budget (``analysis.sample_feasible``) instead.

    ``progress(label, done, total, seconds)`` is called after every chunk."""
    flights = tuple(flights or default_flights())
    check_flight_labels(flights)
    check_study_size(n, spec, len(flights))
    key = jax.random.PRNGKey(seed)
    fine_spec = dataclasses.replace(spec, dt=spec.dt / RESOLVE_FACTOR)
    summaries, wall, resolutions, drawn, feasible = {}, {}, {}, {}, None
    rng = np.random.default_rng(seed)
    for f in flights:
        if f.controller not in drawn:  # the same draws for every flight: drawn (and screened) once per controller
            if within_budget:
                drawn[f.controller] = feasible_draws(key, n, spec, controller=f.controller)
            else:
                sc, p = sample_scenarios(key, n, spec, controller=f.controller)
                drawn[f.controller] = sc, p, None
        scenarios, params, screened = drawn[f.controller]
        if feasible is None:
            feasible = feasibility(scenarios) if screened is None else screened
        scenarios = f.scenarios(scenarios)
        report = None if progress is None else (lambda d, t, s, label=f.label: progress(label, d, t, s))
        t0 = time.perf_counter()
        s = Summary.of(run_rollouts(scenarios, f.gains, chunk_size=chunk_size, devices=devices, progress=report))
        summaries[f.label] = s
        boundary = boundary_draws(s)
        strata = np.asarray(params["fault_type"]) * 2 + s.success
        rerun = stratified_sample(rng, strata, boundary, resolve)
        fine_success = np.zeros(0, bool)
        if rerun.size:  # the same draws, rebuilt at dt / RESOLVE_FACTOR
            build = functools.partial(scenario_of_draw, spec=fine_spec, controller=f.controller)
            part = f.scenarios(jax.vmap(build)({k: jnp.asarray(np.asarray(v)[rerun]) for k, v in params.items()}))
            report = None if progress is None else (lambda d, t, s, label=f"{f.label} at dt/{RESOLVE_FACTOR}":
                                                    progress(label, d, t, s))
            fine_success = Summary.of(run_rollouts(part, f.gains, chunk_size=chunk_size, devices=devices,
                                                   progress=report)).success
        run = lambda part, label=f"{f.label} without faults": Summary.of(run_rollouts(
            part, f.gains, chunk_size=chunk_size, devices=devices,
            progress=None if progress is None else (lambda d, t, s_: progress(label, d, t, s_)))).success
        resolutions[f.label] = _attribute(s, params, feasible, Resolution(boundary, rerun, fine_success, fine_spec.dt),
                                          spec, f, run)
        wall[f.label] = time.perf_counter() - t0
    return MonteCarloResult(n, seed, spec, flights, {k: np.asarray(v) for k, v in params.items()}, summaries, wall,
                            feasible, resolutions)


def _band_of(severity):
    return np.clip(np.searchsorted(SEVERITY_BANDS, severity, side="right") - 1, 0, len(SEVERITY_BANDS) - 2)


def _counts(code, mask):
    return {name: int((mask & (code == i)).sum()) for i, name in enumerate(TAXONOMY)}


def flight_statistics(s: Summary, params: dict, margin, resolution: Resolution, horizon=np.inf) -> dict:
    """One flight: its outcome taxonomy (per fault type, thruster and severity band), the success
    rate per fault type on the within-budget draws with the fault penalty (no-fault rate minus the
    type's rate, Newcombe interval), the verdict check, and percentiles of the continuous metrics.
    A draw whose faults all begin at or after ``horizon`` (s) counts as a no-fault draw everywhere
    (``fault_type_flown``); ``faults_never_started`` says how many there were."""
    ok = s.success
    kind = fault_type_flown(params, horizon)
    never = int(np.sum((np.asarray(params["fault_type"]) > 0) & (kind == 0)))
    thr = np.asarray(params["fault_thruster"])
    band = _band_of(np.asarray(params["fault_severity"], float))
    within = margin >= 0
    unresolved = resolution.unresolved(ok)
    code = outcome(s, margin, first_onset(params), unresolved, resolution.regardless(len(ok)))
    rerun_ok = ok[resolution.rerun]
    agree, by_type, penalty, base = resolution.fine_success == rerun_ok, {}, {}, ok[within & (kind == 0)]
    for i, t in enumerate(FAULT_TYPES):
        sel = within & (kind == i)
        by_type[t] = rate(ok[sel])
        if i:
            penalty[t] = difference_interval(int(base.sum()), base.size, int(ok[sel].sum()), int(sel.sum()))
    faulty = kind > 0
    lo_hi = lambda j: f"[{SEVERITY_BANDS[j]:g}, {min(SEVERITY_BANDS[j + 1], 1.0):g}]"
    return {
        "n": len(s),
        "faults_never_started": never,
        "success": rate(ok),
        "within_budget": {
            "n": int(within.sum()),
            "success": rate(ok[within]),
            "success_by_fault_type": by_type,
            "fault_penalty": penalty,
            "lost_after_fault_onset": int((code == 3).sum()),  # caused by the fault: the twin is kept
            "lost_after_onset_regardless": int(((code == 5) & within).sum()),  # the twin is lost too
        },
        "outcomes": _counts(code, np.ones_like(ok)),
        "outcomes_by_fault_type": {t: _counts(code, kind == i) for i, t in enumerate(FAULT_TYPES)},
        "outcomes_by_thruster": {str(j + 1): _counts(code, faulty & (thr == j)) for j in range(N_THRUSTERS)},
        "outcomes_by_severity_band": {lo_hi(j): _counts(code, faulty & (band == j))
                                      for j in range(len(SEVERITY_BANDS) - 1)},
        "verdict_check": {
            "dt": float(np.max(s.dt)), "dt_fine": resolution.dt_fine, "boundary_draws": int(resolution.boundary.sum()),
            "rerun": int(resolution.rerun.size), "agree": int(agree.sum()),
            "agreement": float(agree.mean()) if agree.size else float("nan"),
            "kept_at_dt_lost_at_fine": int((rerun_ok & ~resolution.fine_success).sum()),
            "lost_at_dt_kept_at_fine": int((~rerun_ok & resolution.fine_success).sum()),
        },
        "max_ratio": percentiles(s.metrics.max_ratio),
        # ∫‖e‖² dt and ∫‖u_c‖² dt over the draws kept within the budget (a lost rollout's stop at its end)
        "int_e2_kept": percentiles(s.metrics.int_e2[ok & within]),
        "int_uc2_kept": percentiles(s.metrics.int_uc2[ok & within]),
        "settling_time_max": percentiles(s.settling_time_max),
        "settled_share": float(np.isfinite(s.settling_time_max).mean()),
        "observer_relative_kept": percentiles(s.observer_relative[ok]),
        "saturation_fraction": percentiles(s.saturation_fraction),
        "stiffness": percentiles(s.metrics.stiffness),
        "ended": {"violated": int(np.sum(s.status.violated)), "singular": int(np.sum(s.status.singular)),
                  "diverged": int(np.sum(s.status.diverged)), "invalid": int(np.sum(s.status.invalid))},
    }


def study_statistics(result: MonteCarloResult) -> dict:
    """Per-flight statistics, the design's within-budget share, and paired comparisons of every
    pair of flights (all draws, and the within-budget draws: paired counts and exact McNemar)."""
    margin = result.feasibility["budget_margin"]
    within = margin >= 0
    stats = {label: flight_statistics(s, result.params, margin, result.resolutions[label], result.spec.duration)
             for label, s in result.summaries.items()}
    labels = list(result.summaries)
    ok = {label: s.success for label, s in result.summaries.items()}
    pairs = {f"{a} vs {b}": {"all_draws": paired(ok[a], ok[b]), "within_budget": paired(ok[a][within], ok[b][within])}
             for i, a in enumerate(labels) for b in labels[i + 1:]}
    return {"within_budget_share": rate(within), "budget_margin": percentiles(margin),
            "flights": stats, "paired": pairs}


__all__ = ["Flight", "MonteCarloResult", "Resolution", "TAXONOMY", "default_flights", "run_montecarlo",
           "flight_statistics", "study_statistics", "first_onset", "fault_type_flown", "fault_free", "boundary_draws", "outcome", "stratified_sample"]
