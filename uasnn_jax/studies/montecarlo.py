"""The Monte Carlo study: sampled scenarios flown by several controllers / gain sets on the same
draws (common random numbers), and its statistics (no files: ``uasnn_jax.output.montecarlo``)."""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from ..analysis.statistics import paired, percentiles, rate
from ..analysis.summary import Summary
from ..control.gains import Gains, paper_gains
from ..physics.thrusters import FAULT_TYPES, N_THRUSTERS
from ..sim.runner import CHUNK_SIZE, run_rollouts
from ..sim.sampling import SamplerSpec, sample_scenarios


@dataclasses.dataclass(frozen=True)
class Flight:
    """One arm of the study: a label, the controller (a ``CONTROLLERS`` name) and its gains."""

    label: str
    controller: str
    gains: Gains


def default_flights(gains=None):
    gains = gains if gains is not None else paper_gains()
    return (Flight("tsppc", "tsppc", gains), Flight("ppc", "ppc", gains))


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    n: int
    seed: int
    spec: SamplerSpec
    flights: tuple
    params: dict  # {name: (n, …) numpy array}: the draws, shared by every flight
    summaries: dict  # {label: Summary}
    wall_time_s: dict  # {label: seconds, compilation included}


def run_montecarlo(n=4096, seed=0, spec: SamplerSpec = SamplerSpec(), flights=None, chunk_size=CHUNK_SIZE, devices=None,
                   progress=None) -> MonteCarloResult:
    """Every flight on the same n draws of ``spec`` from ``PRNGKey(seed)``.

    ``progress(label, done, total, seconds)`` is called after every chunk."""
    flights = tuple(flights or default_flights())
    key = jax.random.PRNGKey(seed)
    summaries, wall, params = {}, {}, None
    for f in flights:
        scenarios, params = sample_scenarios(key, n, spec, controller=f.controller)
        report = None if progress is None else (lambda d, t, s, label=f.label: progress(label, d, t, s))
        t0 = time.perf_counter()
        summaries[f.label] = Summary.of(run_rollouts(scenarios, f.gains, chunk_size=chunk_size, devices=devices,
                                                     progress=report))
        wall[f.label] = time.perf_counter() - t0
    return MonteCarloResult(n, seed, spec, flights, {k: np.asarray(v) for k, v in params.items()}, summaries, wall)


def flight_statistics(s: Summary, params: dict) -> dict:
    """Success rate with its interval, percentiles, failure counts by fault type and thruster."""
    ok = s.success
    kind = np.asarray(params["fault_type"])
    thr = np.asarray(params["fault_thruster"])
    return {
        "n": len(s),
        "success": rate(ok),
        "max_ratio": percentiles(s.metrics.max_ratio),
        "settling_time_max": percentiles(s.settling_time_max),
        "settled_share": float(np.isfinite(s.settling_time_max).mean()),
        "observer_relative": percentiles(s.observer_relative),
        "saturation_fraction": percentiles(s.saturation_fraction),
        "stiffness": percentiles(s.metrics.stiffness),
        "failures_by_fault_type": {t: {"failures": int((~ok & (kind == i)).sum()), "cases": int((kind == i).sum())}
                                   for i, t in enumerate(FAULT_TYPES)},
        "failures_by_thruster": {str(j + 1): {"failures": int((~ok & (thr == j) & (kind != 0)).sum()),
                                              "cases": int(((thr == j) & (kind != 0)).sum())}
                                 for j in range(N_THRUSTERS)},
        "ended": {"violated": int(np.sum(s.status.violated)), "singular": int(np.sum(s.status.singular)),
                  "diverged": int(np.sum(s.status.diverged))},
    }


def study_statistics(result: MonteCarloResult) -> dict:
    """Per-flight statistics, the worst fault class, and paired comparisons of every pair of flights."""
    stats = {label: flight_statistics(s, result.params) for label, s in result.summaries.items()}
    worst = {label: max(FAULT_TYPES, key=lambda t: st["failures_by_fault_type"][t]["failures"]
                        / max(1, st["failures_by_fault_type"][t]["cases"])) for label, st in stats.items()}
    labels = list(result.summaries)
    pairs = {f"{a} vs {b}": paired(result.summaries[a].success, result.summaries[b].success)
             for i, a in enumerate(labels) for b in labels[i + 1:]}
    return {"flights": stats, "worst_fault_type": worst, "paired": pairs}


__all__ = ["Flight", "MonteCarloResult", "default_flights", "run_montecarlo", "flight_statistics",
           "study_statistics"]
