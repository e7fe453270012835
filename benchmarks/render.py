"""results/benchmarks.json → results/benchmarks.md (``python benchmarks/render.py``)."""

import json
from pathlib import Path

R = Path("results")
b = json.loads((R / "benchmarks.json").read_text())
rows = b["batched"]
by = {(r["variant"], r["dtype"], r["batch"]): r for r in rows}
batches = sorted({r["batch"] for r in rows})
rate = lambda v, d, n: by[(v, d, n)]["scenario_steps_per_s"] if (v, d, n) in by else float("nan")
flags = next(r["xla_flags"] for r in rows if r["variant"] == "current")

lines = ["# Benchmarks", "",
         f"Machine: {b['machine']['platform']}, {b['machine']['cpus']} CPUs. Produced by "
         "`python benchmarks/throughput.py` then `python benchmarks/render.py`. Every number comes from one "
         "run; each measurement is a fresh process, and the variants alternate so that the machine's drift "
         "(this is a shared virtual machine) hits them alike: read the ratios, not the absolute rates.", "",
         f"- **baseline**: the package as shipped at commit `{b['baseline_commit']}` (before this work), default "
         "settings: one CPU device, no XLA flags (`benchmarks/baseline.py` extracts it from git).",
         "- **current, one device**: `simulate_batch` of this tree after `uasnn_jax.configure_cpu()` "
         f"(`XLA_FLAGS={flags}`).",
         "- **current, all devices**: `run_rollouts` (chunks of ≤ 128 scenarios round-robin over both cores).", "",
         f"## Batched rollout, metrics only ({b['steps']} steps, straight line, abrupt fault), scenario-steps/s", "",
         "| dtype | batch | baseline | current, one device | current, all devices | best / baseline |",
         "|---|---|---|---|---|---|"]
for dtype in ("float64", "float32"):
    for n in batches:
        if ("baseline", dtype, n) not in by:
            continue
        base, one, alld = rate("baseline", dtype, n), rate("current", dtype, n), rate("current_all_devices", dtype, n)
        lines.append(f"| {dtype} | {n} | {base:.3g} | {one:.3g} | {alld:.3g} | **{max(one, alld) / base:.2f}×** |")
lines += ["", "Compile (first call, s):", "", "| dtype | batch | baseline | current |", "|---|---|---|---|"]
for dtype in ("float64", "float32"):
    for n in batches:
        if ("current", dtype, n) not in by:
            continue
        lines.append(f"| {dtype} | {n} | {by[('baseline', dtype, n)]['first_call_s']:.1f} | "
                     f"{by[('current', dtype, n)]['first_call_s']:.1f} |")
if b.get("batched_rows_from"):
    lines += ["", f"The batched rows above come from an earlier run's log (`--rows-from {b['batched_rows_from']}`), "
              "with the XLA flags of that run (named above); the rest of this page is from revision "
              f"`{b.get('revision')}`, with `configure_cpu`'s flags of that revision."]
for batch, steps in sorted({(r["batch"], r["steps"]) for r in b["gradient"]}, key=lambda k: (-k[0], k[1])):
    g = {r["mode"]: r for r in b["gradient"] if (r["batch"], r["steps"]) == (batch, steps)}
    fwd = g["forward_rollout"]["run_s"]
    devices = g["reverse"].get("devices", 1)
    where = "one device" if devices == 1 else f"split over {devices} devices by simulate_batch"
    lines += ["", f"## Gradient of the tuning objective (batch {batch}, {steps} steps, {where})", "",
              "Reverse mode rematerialises every step, and chunks of 10 steps as well only when the saved steps "
              "would pass 1 GiB (not at these sizes; docs/model.md §8). Each row is its own process, and this "
              "machine's speed drifts between processes: a ratio measured by alternating forward and reverse in "
              "one process is in docs/model.md §8.", "",
              "| pass | run (s) | / forward rollout | first call (s) | peak RSS (MB) |", "|---|---|---|---|---|"]
    for mode, label in (("forward_rollout", "forward rollout (the objective's value)"),
                        ("reverse", "reverse-mode gradient"),
                        ("reverse_warm_cache", "reverse-mode gradient, warm compilation cache (a later process)"),
                        ("forward", "forward-mode gradient (36 jvps)")):
        if mode not in g:
            continue
        r = g[mode]
        lines.append(f"| {label} | {r['run_s']:.3f} | {r['run_s'] / fwd:.1f} | {r['first_call_s']:.1f} | "
                     f"{r['peak_rss_mb']:.0f} |")
s = b["single_100s_rollout"]
n = b["numpy_loop"]
best64 = max(r["scenario_steps_per_s"] for r in rows if r["dtype"] == "float64" and r["variant"] != "baseline")
lines += ["", "## One 100 s rollout (10,000 steps, float64, metrics only)", "",
          f"- run {s['run_s']:.3f} s; compile {s['compile_s']:.1f} s; first call (trace, compile, run) "
          f"{s['first_call_s']:.1f} s", "",
          "## Against a plain NumPy per-step loop (`benchmarks/numpy_loop.py`)", "",
          f"- NumPy: {n['scenario_steps_per_s']:.0f} scenario-steps/s (one scenario, {n['steps']} steps); its "
          f"trajectory matches the JAX rollout to {n['max_abs_difference_to_jax_eta']:.1e}",
          f"- best JAX float64 rate / NumPy: **{best64 / n['scenario_steps_per_s']:.0f}×**", ""]
repeats = sorted(p.name for p in R.glob("benchmarks_repeat*.md"))  # benchmarks/repeat.py, one file per --out
if repeats:
    lines += ["Repeated, alternating measurements of float32 against float64 at a small batch and of the 100 s "
              "rollout (where one run's difference is within this machine's drift): "
              + ", ".join(f"[{name}]({name})" for name in repeats) + " (`python benchmarks/repeat.py`).", ""]
(R / "benchmarks.md").write_text("\n".join(lines) + "\n")
print("wrote results/benchmarks.md")
