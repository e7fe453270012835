"""``uasnn montecarlo``: sampled scenarios for TSPPC and/or PPC, metrics, summary, plots."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from . import plots
from .budget import thrust_budget
from .gains import paper_gains
from .io import pytree_to_dict, run_metadata, write_json
from .montecarlo import FAULT_TYPES, SamplerSpec, run, sample_scenarios, success, summarize_runs
from .scenario import paper_scenario


def _progress(label):
    def report(done, total, seconds):
        rate = done / seconds if seconds > 0 else float("nan")
        eta = (total - done) / rate if rate > 0 else float("nan")
        print(f"  {label}: {done}/{total} scenarios, {rate:.1f} scenarios/s, ETA {eta:.0f} s", flush=True)
    return report


def montecarlo_study(n=4096, seed=0, controllers=("tsppc", "ppc"), out="results/mc", chunk_size=512,
                     spec: SamplerSpec = SamplerSpec(), devices=None):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    gains = paper_gains()
    key = jax.random.PRNGKey(seed)
    columns, params, wall = {}, None, {}
    n_steps = int(round(spec.duration / spec.dt))
    for c in controllers:
        scenarios, params = sample_scenarios(key, n, spec, controller=c)  # the same draws for each
        t0 = time.perf_counter()
        print(f"{c}: {n} scenarios × {n_steps} steps in chunks of {chunk_size}", flush=True)
        columns[c] = run(scenarios, gains, chunk_size=chunk_size, devices=devices, progress=_progress(c))
        wall[c] = time.perf_counter() - t0
        print(f"{c}: {wall[c]:.1f} s ({n * n_steps / wall[c]:.3g} scenario-steps/s incl. compile)", flush=True)
    params = {k: np.asarray(v) for k, v in params.items()}

    arrays = {f"param_{k}": v for k, v in params.items()}
    for c, cols in columns.items():
        arrays.update({f"{c}_{k}": np.asarray(v) for k, v in cols.items()})
        arrays[f"{c}_success"] = success(cols)
    np.savez_compressed(out / "metrics.npz", **arrays)

    summary = {c: summarize_runs(cols, params) for c, cols in columns.items()}
    budget = thrust_budget(paper_scenario("straight", "none", current_amplitude=1.0, duration=spec.dt * 2,
                                          dt=spec.dt))
    limits = {f"budget limit (A, {l['u_max']:g} N, k₁ = {l['k_thruster1']:g})": l["sustainable_amplitude"]
              for l in budget["limits"] if l["u_max"] == spec.u_max}
    worst = {c: max(FAULT_TYPES, key=lambda t: s["failures_by_fault_type"][t]["failures"]
                    / max(1, s["failures_by_fault_type"][t]["cases"])) for c, s in summary.items()}
    write_json(out / "summary.json", {"controllers": summary, "worst_fault_type": worst, "wall_time_s": wall,
                                      "budget_amplitude_limits": limits,
                                      "fault_type_codes": dict(enumerate(FAULT_TYPES))})
    write_json(out / "config.json", run_metadata(
        "uasnn montecarlo", n=n, seed=seed, controllers=list(controllers), chunk_size=chunk_size,
        spec={k: getattr(spec, k) for k in spec.__dataclass_fields__}, gains=pytree_to_dict(gains),
        devices=[str(d) for d in (devices or jax.devices())]))

    ok = {c: success(cols) for c, cols in columns.items()}
    faulty = params["fault_type"] != 0
    plots.mc_histograms(out / "histograms.png", columns, f"Monte Carlo, n = {n} per controller")
    plots.mc_success_map(out / "success_severity_onset.png", params["fault_onset"][faulty],
                         params["fault_severity"][faulty], {c: v[faulty] for c, v in ok.items()},
                         "fault onset (s)", "fault severity k", "Success rate against fault severity × onset")
    plots.mc_success_curve(out / "success_current.png", params["current_amplitude"], ok,
                           "current amplitude A (m/s)", "Success rate against the current amplitude", limits)
    print(f"wrote {out}/metrics.npz, summary.json, config.json and 3 figures")
    return summary
