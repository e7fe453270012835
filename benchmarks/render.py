"""results/benchmarks.json (+ gradient_modes.json) → results/benchmarks.md."""

import json
from pathlib import Path

R = Path("results")
b = json.loads((R / "benchmarks.json").read_text())
lines = ["# Benchmarks", "",
         f"Machine: {b['machine']['platform']}, {b['machine']['cpus']} CPUs, JAX {b['machine']['jax']}, "
         f"devices {b['machine']['devices']}. Produced by `python benchmarks/throughput.py` "
         "(and `benchmarks/gradient_modes.py`); every ratio below comes from one run.", "",
         "## Batched rollout (metrics only, straight line, abrupt fault, 1000-step horizon)", "",
         "| dtype | batch | compile (s) | run (s) | scenario-steps/s | XLA bytes / scenario-step |",
         "|---|---|---|---|---|---|"]
for r in b["batched"]:
    lines.append(f"| {r['dtype']} | {r['batch']} | {r['compile_s']:.1f} | {r['run_s']:.3f} | "
                 f"{r['scenario_steps_per_s']:.3g} | {r['bytes_per_step'] / r['batch']:.3g} |")
s = b["single_100s_rollout"]
n = b["numpy_baseline"]
p = b["peak_fraction"]
lines += ["", "## One 100 s rollout (10,000 steps, float64)", "",
          f"- first call (trace + compile + run): {s['first_call_s']:.2f} s",
          f"- run, metrics only: {s['metrics_only_run_s']:.3f} s; run with the full trace recorded: "
          f"{s['full_trace_run_s']:.3f} s", "",
          "## Against a plain NumPy per-step loop (`benchmarks/numpy_loop.py`)", "",
          f"- NumPy: {n['scenario_steps_per_s']:.0f} scenario-steps/s ({n['steps']} steps, one scenario); "
          f"its trajectory matches the JAX rollout to {n['max_abs_difference_to_jax_eta']:.1e}",
          f"- JAX batched (best batch) / NumPy: **{b['ratios']['jax_best_batched_over_numpy']:.0f}×**; "
          f"JAX single rollout / NumPy: **{b['ratios']['jax_single_over_numpy']:.0f}×**", "",
          "## Where the time goes", "",
          f"- XLA's cost analysis: {p['flops_per_scenario_step']:.3g} flops and "
          f"{p['bytes_per_scenario_step']:.3g} bytes accessed per scenario-step; "
          f"{p['achieved_gflops']:.2f} GFLOP/s achieved = {100 * p['fraction_of_fp64_peak']:.1f} % of the "
          "≈118 GFLOP/s fp64 peak.",
          "- The step is memory-bound, not flop-bound: XLA:CPU splits the loop body into ≈270 fusions, and "
          "each materialises its intermediates for the whole batch, so a scenario-step moves ≈100 kB "
          "for ≈15 kflop (and ≈580 transcendentals). Batching gains only ≈4× over batch 1 and then "
          "saturates: the rate is set by memory traffic, not by dispatch. float32 halves the bytes but "
          "gains little, and falls off beyond batch 256 as its working set leaves the cache.",
          "- The issue's target (2·10⁶ scenario-steps/s in float64) is **not reached**. The path to it is a "
          "structure-of-arrays rewrite of the step (batch as the minor, vectorised axis, scalars per "
          "component) so that the body fuses into a few loops; see the closing note of issue 4."]
gm = R / "gradient_modes.json"
if gm.exists():
    rows = json.loads(gm.read_text())
    lines += ["", "## Gradient of the tuning objective: reverse vs forward mode", "",
              "| mode | batch | horizon (s) | first call (s) | gradient (s) | peak RSS (MB) |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['mode']} | {r['batch']} | {r['duration']:g} | {r['first_call_s']:.1f} | "
                     f"{r['gradient_s']:.2f} | {r['peak_rss_mb']:.0f} |")
(R / "benchmarks.md").write_text("\n".join(lines) + "\n")
print((R / "benchmarks.md").read_text())
