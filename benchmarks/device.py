"""Throughput on an accelerator: the same code path as on the CPU (issue 10, item 7).

    python benchmarks/device.py [--steps 1000] [--max-batch 100000] [--out results/device.json]

Prints, for batches of 10² … 10⁵ scenarios (sampled Monte Carlo draws, metrics only), the rollout's
scenario-steps per second on the default JAX device, and the reverse-mode gradient of the tuning
objective against the forward rollout of the same batch and horizon. Run it where a GPU is
available (`jax.devices()` shows it); on a CPU it runs too, with smaller batches worth using.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

import uasnn_jax as u  # noqa: E402


def _best(run, repeats=3):
    t0 = time.perf_counter()
    jax.block_until_ready(run())
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run())
        best = min(best, time.perf_counter() - t0)
    return first, best


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", type=int, default=1000, help="steps per rollout (default 1000 = 10 s)")
    p.add_argument("--max-batch", type=int, default=100_000, help="largest batch (default 10⁵)")
    p.add_argument("--float32", action="store_true", help="float32 (default float64)")
    p.add_argument("--out", help="also write the numbers to this JSON file")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", not args.float32)
    spec = u.SamplerSpec(duration=args.steps * u.sim.DT)
    gains = u.paper_gains()
    rows = []
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), {args.steps} steps per rollout")
    batch = 100
    while batch <= args.max_batch:
        scenarios, _ = u.sample_scenarios(jax.random.PRNGKey(0), batch, spec)
        run = lambda: u.simulate_batch(scenarios, gains, metrics_only=True).metrics.max_ratio
        first, best = _best(run)
        rows.append({"batch": batch, "first_call_s": first, "run_s": best,
                     "scenario_steps_per_s": batch * args.steps / best})
        print(f"  batch {batch:>6}: {batch * args.steps / best:.3e} scenario-steps/s (first call {first:.1f} s)",
              flush=True)
        batch *= 10

    from tuning import TuneConfig, from_gains
    from tuning.objective import ObjectiveWeights
    from tuning.params import Margins
    from tuning.train import gradient_fn

    cfg = TuneConfig(batch=32, duration=args.steps * u.sim.DT, checkpoint_every=10)
    scenarios, _ = u.sample_scenarios(jax.random.PRNGKey(1), cfg.batch, cfg.spec())
    grad = gradient_fn(cfg, ObjectiveWeights(), Margins())
    raw = from_gains(gains)
    reference = {"int_epsilon2": 10.0, "int_uc2": 3e4, "int_unsettled2": 1.0}
    g_first, g_best = _best(lambda: grad(raw, scenarios, reference)[1].K2)
    f_first, f_best = _best(lambda: u.simulate_batch(scenarios, gains, metrics_only=True).metrics.max_ratio)
    gradient = {"batch": cfg.batch, "gradient_s": g_best, "forward_s": f_best, "ratio": g_best / f_best,
                "gradient_first_call_s": g_first}
    print(f"  gradient / forward (batch {cfg.batch}): {g_best / f_best:.1f} (first call {g_first:.1f} s)")
    if args.out:
        Path(args.out).write_text(json.dumps({"device": str(jax.devices()[0]), "steps": args.steps,
                                              "dtype": "float32" if args.float32 else "float64",
                                              "throughput": rows, "gradient": gradient}, indent=2))


if __name__ == "__main__":
    main()
