"""Throughput of the batched rollout, the NumPy baseline, XLA's cost analysis (issue 4).

    python benchmarks/throughput.py [--quick]   → results/benchmarks.json and results/benchmarks.md

Ratios are measured in one run on one machine. Per-step rates use a 10 s horizon (1000
steps; the rate does not depend on the horizon); a 100 s rollout is timed on its own.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import numpy_loop  # noqa: E402
import uasnn_jax as u  # noqa: E402

PEAK_FP64_GFLOPS = 118.0  # this 2-core machine's fp64 matrix-product peak (issue 4)


def batched_fn(gains, layout="soa"):
    """The batched metrics-only rollout: ``simulate_batch`` (structure of arrays, the library's
    path) or ``jax.vmap(simulate)`` (batch axis first), for the layout comparison."""
    if layout == "vmap":
        return jax.jit(jax.vmap(lambda s: u.simulate(s, gains, metrics_only=True).metrics.max_ratio))
    return jax.jit(lambda s: u.simulate_batch(s, gains, metrics_only=True).metrics.max_ratio)


def time_batch(B, dtype, duration=10.0, repeats=2, layout="soa"):
    gains = u.paper_gains(dtype)
    sc = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=duration, dtype=dtype)
    batch = u.stack_scenarios([sc] * B)
    fn = batched_fn(gains, layout)
    t0 = time.perf_counter()
    compiled = fn.lower(batch).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(batch))
    best = min(_timed(lambda: jax.block_until_ready(compiled(batch))) for _ in range(repeats))
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return {"batch": B, "dtype": jnp.dtype(dtype).name, "layout": layout, "compile_s": compile_s, "run_s": best,
            "loop_body_fusions": _loop_body_fusions(compiled.as_text()),
            "scenario_steps_per_s": B * sc.n_steps / best,
            "flops_per_step": float(cost.get("flops", float("nan"))),  # XLA counts the loop body once
            "bytes_per_step": float(cost.get("bytes accessed", float("nan"))),
            "transcendentals_per_step": float(cost.get("transcendentals", float("nan")))}


def _loop_body_fusions(hlo):
    """Fusions in the largest while-loop body of the optimised HLO (the scan of RK4 steps)."""
    bodies = re.findall(r"body=%([\w.\-]+)", hlo)
    counts = []
    for name in bodies:
        m = re.search(r"\n%" + re.escape(name) + r" .*?\n}\n", hlo, re.S)
        if m:
            counts.append(m.group(0).count(" fusion("))
    return max(counts, default=0)


def _timed(f):
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer batch sizes (a smoke run)")
    ap.add_argument("--out", default="results")
    args = ap.parse_args()
    sizes = (1, 64, 256) if args.quick else (1, 16, 64, 256, 1024, 4096)
    rows = []
    for dtype in (jnp.float64, jnp.float32):
        for B in sizes:
            row = time_batch(B, dtype)
            rows.append(row)
            print(json.dumps(row), flush=True)
    layouts = []  # the same rollout with the batch axis first (vmap), in the same run
    for B in ((64,) if args.quick else (64, 256, 1024)):
        row = time_batch(B, jnp.float64, layout="vmap")
        layouts.append(row)
        print(json.dumps(row), flush=True)

    gains = u.paper_gains()
    sc100 = u.paper_scenario("straight", "abrupt", current_amplitude=0.25)
    t_first = _timed(lambda: jax.block_until_ready(u.simulate(sc100, gains, metrics_only=True)))
    t_run = min(_timed(lambda: jax.block_until_ready(u.simulate(sc100, gains, metrics_only=True))) for _ in range(3))
    t_trace = min(_timed(lambda: jax.block_until_ready(u.simulate(sc100, gains))) for _ in range(2))

    P = numpy_loop.make()
    n_np = 300 if args.quick else 1000
    sc_np = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=n_np * 0.01)
    t_np = _timed(lambda: numpy_loop.simulate(P, np.asarray(sc_np.eta0), np.asarray(sc_np.nu0), n_np))
    eta_np = numpy_loop.simulate(P, np.asarray(sc_np.eta0), np.asarray(sc_np.nu0), n_np)
    eta_jax = np.asarray(u.simulate(sc_np, gains).eta)
    numpy_rate = n_np / t_np

    f64 = [r for r in rows if r["dtype"] == "float64"]
    best = max(f64, key=lambda r: r["scenario_steps_per_s"])
    per_scenario_flops = best["flops_per_step"] / best["batch"]
    result = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
                    "devices": [str(d) for d in jax.devices()]},
        "batched": rows,
        "layout_vmap": layouts,
        "single_100s_rollout": {"first_call_s": t_first, "metrics_only_run_s": t_run, "full_trace_run_s": t_trace,
                                "steps": sc100.n_steps},
        "numpy_baseline": {"steps": n_np, "seconds": t_np, "scenario_steps_per_s": numpy_rate,
                           "max_abs_difference_to_jax_eta": float(np.abs(eta_np - eta_jax).max())},
        "ratios": {"jax_best_batched_over_numpy": best["scenario_steps_per_s"] / numpy_rate,
                   "jax_single_over_numpy": (sc100.n_steps / t_run) / numpy_rate},
        "peak_fraction": {"flops_per_scenario_step": per_scenario_flops,
                          "achieved_gflops": per_scenario_flops * best["scenario_steps_per_s"] / 1e9,
                          "fraction_of_fp64_peak": per_scenario_flops * best["scenario_steps_per_s"] / 1e9
                          / PEAK_FP64_GFLOPS,
                          "bytes_per_scenario_step": best["bytes_per_step"] / best["batch"]},
    }
    out = Path(args.out)
    out.mkdir(exist_ok=True)
    (out / "benchmarks.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps({k: result[k] for k in ("single_100s_rollout", "numpy_baseline", "ratios", "peak_fraction")},
                     indent=2))


if __name__ == "__main__":
    main()
