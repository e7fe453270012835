"""results/*.json → docs/performance.md, the one page where the project's measured numbers live
(``python benchmarks/render.py``). Every table names the workload, the machine, the date, the
revision and the command that produced it."""

from __future__ import annotations

import json
from pathlib import Path

R = Path("results")
OUT = Path("docs/performance.md")


def _load(name):
    path = R / name
    return json.loads(path.read_text()) if path.exists() else None


def _source(b) -> str:
    machine = b.get("machine", {})
    cpus = machine.get("cpu_count", machine.get("cpus", "?"))
    rev = str(b.get("git_revision", b.get("revision", "?")))
    return (f"`{b.get('command', '?')}` at revision `{rev[:12]}{'+dirty' if rev.endswith('+dirty') else ''}`, "
            f"{b.get('time_utc', '?')}, {cpus} CPUs")


def revisions_section(b) -> list:
    lines = ["## Two revisions on the same workloads", "",
             f"{_source(b)}. Before `{b['revisions']['before']}`, after `{b['revisions']['after']}`; the workloads "
             "alternate between the two trees in fresh processes with no compilation cache, best of the rounds "
             "(`benchmarks/revisions.py` says what each is).", "",
             "| workload | measure | before | after | after / before |", "|---|---|---|---|---|"]
    for which, best in b["best"].items():
        keys = (("ratio_to_forward", "gradient / forward"), ("run_s", "run (s)"), ("first_call_s", "first call (s)")) \
            if which == "tuning_gradient" else (("run_s", "run (s)"), ("first_call_s", "first call (s)"))
        for key, label in keys:
            lo, hi = best["before"][key], best["after"][key]
            lines.append(f"| {which} | {label} | {lo:.4g} | {hi:.4g} | {hi / lo:.3f} |")
    return lines + [""]


def gradient_parts_section(b) -> list:
    best, compile_s = b["best_s"], b["compile_s"]
    fwd = best["forward rollout"]
    lines = [f"## Where the tuning gradient's time goes: batch {b['batch']} × {b['steps']} steps, "
             f"{b['devices']} device(s)", "", f"{_source(b)}. Four programs compiled ahead of time and called in "
             "turn in one process; best of the rounds.", "",
             "| program | run (s) | / forward rollout | trace and compile (s) |", "|---|---|---|---|"]
    for name, v in best.items():
        lines.append(f"| {name} | {v:.3f} | {v / fwd:.2f} | {compile_s[name]:.1f} |")
    lines += ["", "| part of the gradient (by difference) | s | / forward rollout |", "|---|---|---|"]
    lines += [f"| {name} | {v:.3f} | {v / fwd:.2f} |" for name, v in b["parts_s"].items()]
    return lines + [""]


def throughput_section(b) -> list:
    rows = b["batched"]
    by = {(r["variant"], r["dtype"], r["batch"]): r for r in rows}
    batches = sorted({r["batch"] for r in rows})
    rate = lambda v, d, n: by[(v, d, n)]["scenario_steps_per_s"] if (v, d, n) in by else float("nan")
    lines = ["## Throughput against batch size: one scenario copied (a best case)", "",
             f"`python benchmarks/throughput.py` at revision `{b.get('revision')}`, {b['machine']['cpus']} CPUs. "
             f"**Every batch is one scenario (straight line, abrupt fault, {b['steps']} steps) copied**, so its "
             "time signals are shared and tabulated once: an upper bound, not the Monte Carlo workload of "
             "distinct draws (the revision comparison above flies those). Baseline: the package at "
             f"`{b['baseline_commit']}` with XLA's defaults; one device: `simulate_batch`; all devices: "
             "`run_rollouts`.", "",
             "| dtype | batch | baseline | one device | all devices | best / baseline |", "|---|---|---|---|---|---|"]
    for dtype in ("float64", "float32"):
        for n in batches:
            if ("baseline", dtype, n) in by:
                base, one, alld = (rate(v, dtype, n) for v in ("baseline", "current", "current_all_devices"))
                lines.append(f"| {dtype} | {n} | {base:.3g} | {one:.3g} | {alld:.3g} | {max(one, alld) / base:.2f}× |")
    for batch, steps in sorted({(r["batch"], r["steps"]) for r in b["gradient"]}, key=lambda k: (-k[0], k[1])):
        g = {r["mode"]: r for r in b["gradient"] if (r["batch"], r["steps"]) == (batch, steps)}
        fwd = g["forward_rollout"]["run_s"]
        lines += ["", f"Gradient of the tuning objective, batch {batch} × {steps} steps (each row its own process):", "",
                  "| pass | run (s) | / forward | first call (s) | peak RSS (MB) |", "|---|---|---|---|---|"]
        for mode, r in g.items():
            lines.append(f"| {mode} | {r['run_s']:.3f} | {r['run_s'] / fwd:.1f} | {r['first_call_s']:.1f} | "
                         f"{r['peak_rss_mb']:.0f} |")
    s, n = b["single_100s_rollout"], b["numpy_loop"]
    lines += ["", f"One 100 s rollout: run {s['run_s']:.3f} s, compile {s['compile_s']:.1f} s. A plain NumPy loop "
              f"of the same model: {n['scenario_steps_per_s']:.0f} scenario-steps/s, trajectory equal to "
              f"{n['max_abs_difference_to_jax_eta']:.1e}.", ""]
    return lines


def repeat_section(b) -> list:
    lines = [f"## float32 against float64, repeated: batch {b['batch']} × {b['steps']} steps", "",
             f"{_source(b)}. Alternating processes; best float32 / float64 rate per repetition: "
             + ", ".join(f"{x:.2f}×" for x in b["float32_over_float64_best"]) + "."]
    return lines + [""]


def backend_section(b) -> list:
    lines = ["## The measurements behind each XLA:CPU setting and structural choice", "", b["about"], "",
             f"Machine: {b['machine']}.", "", "| setting | commit | workload | result |", "|---|---|---|---|"]
    lines += [f"| `{m['setting']}` | `{m['commit']}` | {m['workload']} | {m['result']} |" for m in b["measurements"]]
    return lines + [""]


def main():
    lines = ["# Performance", "",
             "Generated by `python benchmarks/render.py` from `results/*.json`; do not edit by hand. This machine "
             "is a shared 2-core virtual machine whose speed drifts by up to ±30 % between processes: compare "
             "numbers measured in one run (each table below is one), and read ratios rather than absolute rates.",
             ""]
    if (b := _load("benchmarks_revisions.json")) is not None:
        lines += revisions_section(b)
    for path in sorted(R.glob("benchmarks_gradient_parts*.json")):
        lines += gradient_parts_section(json.loads(path.read_text()))
    if (b := _load("benchmarks.json")) is not None:
        lines += throughput_section(b)
    for path in sorted(R.glob("benchmarks_repeat*.json")):
        lines += repeat_section(json.loads(path.read_text()))
    if (b := _load("backend_measurements.json")) is not None:
        lines += backend_section(b)
    OUT.write_text("\n".join(lines))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
