"""results/benchmarks.json (+ gradient_modes.json) → results/benchmarks.md."""

import json
from pathlib import Path

R = Path("results")
b = json.loads((R / "benchmarks.json").read_text())
lines = ["# Benchmarks", "",
         f"Machine: {b['machine']['platform']}, {b['machine']['cpus']} CPUs, JAX {b['machine']['jax']}, "
         f"devices {b['machine']['devices']}. Produced by `python benchmarks/throughput.py`, "
         "`benchmarks/profile_step.py` and `benchmarks/gradient_modes.py`; every ratio below comes from one run "
         "of one script. This is a shared virtual machine: the same code measured 20–35 % faster or slower "
         "at other times of the same day (the NumPy baseline below ranged from 494 to 656 steps/s), so compare "
         "ratios within a table, not absolute rates across tables or days.", "",
         "## Batched rollout (`simulate_batch`, metrics only, straight line, abrupt fault, 1000-step horizon)", "",
         "| dtype | batch | compile (s) | run (s) | scenario-steps/s | XLA bytes / scenario-step | loop-body fusions |",
         "|---|---|---|---|---|---|---|"]
for r in b["batched"]:
    lines.append(f"| {r['dtype']} | {r['batch']} | {r['compile_s']:.1f} | {r['run_s']:.3f} | "
                 f"{r['scenario_steps_per_s']:.3g} | {r['bytes_per_step'] / r['batch']:.3g} | {r['loop_body_fusions']} |")
soa = {r["batch"]: r for r in b["batched"] if r["dtype"] == "float64"}
lines += ["", "## Batch layout: structure of arrays vs `vmap` (float64, same run)", "",
          "`simulate_batch` runs the scan with the batch as the last, contiguous axis; `jax.vmap(simulate)` puts it "
          "first, leaving 3-, 6- and 8-long minor axes.", "",
          "| batch | vmap (scenario-steps/s) | structure of arrays | ratio |", "|---|---|---|---|"]
for r in b.get("layout_vmap", []):
    new = soa[r["batch"]]["scenario_steps_per_s"]
    lines.append(f"| {r['batch']} | {r['scenario_steps_per_s']:.3g} | {new:.3g} | {new / r['scenario_steps_per_s']:.2f} |")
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
          "≈118 GFLOP/s fp64 peak."]
prof = R / "profile_step.json"
if prof.exists():
    q = json.loads(prof.read_text())
    e = q["elementwise_ns_per_element"]
    piece = {r["piece"]: r for r in q["pieces"]}
    lines += [f"- Each piece of the vector field alone (`benchmarks/profile_step.py`, batch {q['batch']}, "
              "ns per scenario per evaluation):", "",
              "| piece | ns / scenario | fusions |", "|---|---|---|"]
    lines += [f"| {r['piece']} | {r['ns_per_scenario']:.0f} | {r['fusions']} |" for r in q["pieces"]]
    lines += [f"| the whole rollout step (RK4, z_a update, metrics, checks) | {q['full_step_ns_per_scenario']:.0f} | |",
              "",
              f"- Transcendentals are a large share, and they are recomputed. On this CPU XLA's float64 sin and cos cost "
              f"{e['sin']:.1f} and {e['cos']:.1f} ns per element against {e['multiply-add']:.2f} ns for a "
              f"multiply-add and {e['exp']:.2f} ns for exp (sin/cos are not vectorised). The pieces that "
              "build R(Θ) and T(Θ) are the expensive ones: J(η)ν "
              f"{piece['J(η) ν']['ns_per_scenario']:.0f} ns against {piece['vehicle acceleration ν̇']['ns_per_scenario']:.0f} ns "
              "for the whole rigid-body and hydrodynamic model. XLA fuses each sin/cos into every consumer "
              "element instead of computing it once: writing J(η)ν out from six shared sin/cos (the probe "
              f"in profile_step.py) makes it slower, {q['probe_explicit_kinematics_ns_per_scenario']:.0f} ns, "
              "because each of the six output rows re-evaluates the sin/cos it reads.",
              "- The rest is many small loop fusions (see the fusion counts) that each read their operands "
              "from memory; the structure-of-arrays layout makes their loops contiguous (the layout table) "
              "but does not merge them."]
lines += ["- The issue's target (2·10⁶ scenario-steps/s in float64 on this 2-core CPU) is **not reached**; "
          "see the closing note of issue 4 for what was tried and what is left."]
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
