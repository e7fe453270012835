"""float32's verdicts against float64's on the draws a falsifier hunts: the same draws in both.

    python benchmarks/float32_verdicts.py [--seeds 3] [--budget 782] [--pool 16]
        [--out results/benchmarks_float32_verdicts.json] [--force]

float32 runs faster (docs/performance.md); a speed is worth what its answers are. Per seed, the
draws of ``uasnn falsify``'s random-floor search (``floor_draws``: the lowest-margin 1/``pool`` of
the sampler's faulty draws within the thrust budget, seed s from ``fold_in(PRNGKey(s), 3)`` as
``run_falsification`` folds it, chunks of 512) are drawn in float64, then flown by TSPPC at
Table 4's gains twice in one process: as drawn, and cast to float32 (a scenario's dtype follows its
draws). Per draw the verdict "lost at or after the first fault's onset" in each precision, paired
(McNemar's exact test), and each precision's losses verified as ``uasnn falsify`` verifies them (the
numpy LP's margin, the fault-free twin kept, the verdict at dt / 5), in that precision. Every draw
lost in one precision only is listed with its robustness in the other (the falsifier's R, 1 −
``Metrics.max_band_ratio_after_onset``). Writes ``--out`` atomically (``benchmarks/render.py`` renders
it into docs/performance.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from revisions import started_record  # noqa: E402
from throughput import output_arguments, output_path  # noqa: E402

CHUNK = 512  # random_search's chunk: the same draws as uasnn falsify's random-floor at the same seed
RANDOM_FLOOR_KEY = 3  # run_falsification's fold of the seed's key for random-floor


def _cast(params, dtype):
    return {k: (np.asarray(v).astype(dtype) if np.asarray(v).dtype.kind == "f" else np.asarray(v))
            for k, v in params.items()}


def seed_verdicts(seed, budget, pool, spec):
    """Both precisions' verdicts on one seed's random-floor draws."""
    from uasnn_jax import paper_gains
    from uasnn_jax.analysis.statistics import paired
    from uasnn_jax.studies.falsify import _verify, floor_draws, fly_draws
    from uasnn_jax.studies.montecarlo import Flight, first_onset

    flights = {"float64": Flight("tsppc", "tsppc", paper_gains(jnp.float64)),
               "float32": Flight("tsppc", "tsppc", paper_gains(jnp.float32))}
    key = jax.random.fold_in(jax.random.PRNGKey(seed), RANDOM_FLOOR_KEY)
    lost = {k: [] for k in flights}
    robustness = {k: [] for k in flights}
    verified = {k: 0 for k in flights}
    draws, done, part = [], 0, 0
    while done < budget:
        n = min(CHUNK, budget - done)
        params, _, _, _ = floor_draws(jax.random.fold_in(key, part), n, spec, 0.0, pool)
        onset = first_onset(params)
        for name, flight in flights.items():
            cast = _cast(params, np.float64 if name == "float64" else np.float32)
            s = fly_draws(flight, spec, cast)
            out = ~np.asarray(s.success) & (np.asarray(s.status.t_end, float) >= onset)
            lost[name].append(out)
            robustness[name].append(1.0 - np.asarray(s.metrics.max_band_ratio_after_onset, float))
            verified[name] += len(_verify(cast, flight, spec, 0.0, np.flatnonzero(out)))
        draws.append(params)
        done, part = done + n, part + 1
    lost = {k: np.concatenate(v) for k, v in lost.items()}
    robustness = {k: np.concatenate(v) for k, v in robustness.items()}
    both = {k: np.concatenate([d[k] for d in draws]) for k in draws[0]}
    one_only = []
    for i in np.flatnonzero(lost["float64"] != lost["float32"]):
        lost_in = "float64" if lost["float64"][i] else "float32"
        kept_in = "float32" if lost_in == "float64" else "float64"
        one_only.append({"draw_index": int(i), "lost_in": lost_in, "robustness_where_kept": float(robustness[kept_in][i]),
                         "fault_type": int(both["fault_type"][i]), "fault_severity": float(both["fault_severity"][i]),
                         "current_amplitude": float(both["current_amplitude"][i])})
    return {"seed": seed, "draws": int(done), "lost_after_onset": {k: int(v.sum()) for k, v in lost.items()},
            "verified_counterexamples": verified, "paired_kept": paired(~lost["float64"], ~lost["float32"]),
            "lost_in_one_only": one_only}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budget", type=int, default=782, help="draws per seed (uasnn falsify's cost at its defaults)")
    ap.add_argument("--pool", type=int, default=16)
    output_arguments(ap, "results/benchmarks_float32_verdicts.json")
    args = ap.parse_args()
    out = output_path(args)
    from uasnn_jax.analysis.statistics import mcnemar_exact
    from uasnn_jax.output.records import write_json
    from uasnn_jax.sim.sampling import SPEC_PRESETS

    spec = SPEC_PRESETS["fault_tolerance"]
    started = started_record(f"python benchmarks/float32_verdicts.py --seeds {args.seeds} --budget {args.budget} "
                             f"--pool {args.pool}", {"after": Path(".").resolve()})
    t0, seeds = time.perf_counter(), []
    for seed in range(args.seeds):
        seeds.append(seed_verdicts(seed, args.budget, args.pool, spec))
        print(f"seed {seed}: {seeds[-1]['lost_after_onset']}, verified {seeds[-1]['verified_counterexamples']}, "
              f"paired {seeds[-1]['paired_kept']}", flush=True)
    total = lambda f: {k: sum(s[f][k] for s in seeds) for k in ("float64", "float32")}
    a = sum(s["paired_kept"]["only_first"] for s in seeds)  # kept in float64 only
    b = sum(s["paired_kept"]["only_second"] for s in seeds)
    pooled = {"draws": sum(s["draws"] for s in seeds), "lost_after_onset": total("lost_after_onset"),
              "verified_counterexamples": total("verified_counterexamples"),
              "kept_in_float64_only": a, "kept_in_float32_only": b, "mcnemar_p": mcnemar_exact(a, b)}
    write_json(out, {**started, "spec": "fault_tolerance", "gains": "Table 4", "pool": args.pool,
                     "budget_per_seed": args.budget, "seconds": time.perf_counter() - t0, "seeds": seeds,
                     "pooled": pooled})
    print(f"pooled: {pooled}\nwrote {out} (python benchmarks/render.py → docs/performance.md)")


if __name__ == "__main__":
    main()
