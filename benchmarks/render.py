"""results/*.json → docs/performance.md, the one page where the project's measured numbers live
(``python benchmarks/render.py``). Every table names the workload, the machine, the date, the
revision and the command that produced it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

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


def montecarlo_section(b) -> list:
    wall, v = b["wall_s"], b["verdicts"]
    lines = ["## The Monte Carlo's default run, end to end", "",
             f"{_source(b)}. Before `{b['revisions']['before']}`, after `{b['revisions']['after']}`; `uasnn montecarlo` "
             "with its defaults (2 flights × 8192 draws, the dt/5 reruns and the fault-free twins) in a fresh process "
             "with no compilation cache, one tree after the other (`benchmarks/montecarlo_revisions.py`).", "",
             "| | before | after | after / before |", "|---|---|---|---|",
             f"| wall time (s) | {wall['before']:.0f} | {wall['after']:.0f} | {b['after_over_before']:.3f} |"]
    for flight in v["after"]:
        a, z = v["before"][flight], v["after"][flight]
        lines.append(f"| {flight}: successes, within budget, lost after a fault's onset | {a['successes']}, "
                     f"{a['within_budget_successes']}, {a['lost_after_fault_onset']} | {z['successes']}, "
                     f"{z['within_budget_successes']}, {z['lost_after_fault_onset']} | "
                     f"{'same' if a == z else 'differ'} |")
    exact = b["metrics"]["exact_fields_draws_differing"]
    differing = {k: n for k, n in exact.items() if n}
    name, worst = b["largest_float_difference"]
    lines += ["", f"Verdicts (every count and outcome) {'equal' if b['verdicts_equal'] else 'not equal'}; "
              f"{len(exact) - len(differing)} of {len(exact)} exact fields of metrics.npz equal on every draw"
              + (f" (differing: {', '.join(f'{k} on {n} draws' for k, n in differing.items())})" if differing else "")
              + f"; the largest relative difference of a float field: {worst['max_rel']:.2g} (`{name}`)."]
    return lines + [""]


def cold_start_section(b) -> list:
    lines = ["## Start-up: a fresh process, empty and warm compilation cache", "",
             f"{_source(b)}. Before `{b['revisions']['before']}`, after `{b['revisions']['after']}`; each command in a "
             "fresh process, first with an empty compilation cache and then with the cache it filled, the trees "
             "alternating, the best and the median of the rounds (`benchmarks/cold_start.py`). Wall times include "
             "Python's start and JAX's import.", "",
             "| command | cache | rounds | before, best (s) | after, best (s) | before, median (s) | after, median (s) "
             "| after / before (medians) |", "|---|---|---|---|---|---|---|---|"]
    names = {"first_command": "`uasnn simulate --case straight --fault incipient`", "reproduce": "`uasnn reproduce --force`"}
    for which, best in b["best"].items():
        for key, label in (("empty_cache_s", "empty"), ("warm_cache_s", "warm")):
            lo, hi = best["before"][key], best["after"][key]
            runs = b["runs"][which]
            med = {side: float(np.median([r[key] for r in runs[side]])) for side in ("before", "after")}
            lines.append(f"| {names.get(which, which)} | {label} | {len(runs['after'])} | {lo:.1f} | {hi:.1f} | "
                         f"{med['before']:.1f} | {med['after']:.1f} | {med['after'] / med['before']:.2f} |")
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


def _rate(x):
    return f"{x:.3g}" if x == x else "—"


def throughput_section(b) -> list:
    rows = b["rows"]
    find = lambda **k: next((r for r in rows if all(r.get(n) == v for n, v in k.items())), None)
    rate = lambda r: r["scenario_steps_per_s"] if r else float("nan")
    lines = ["## Throughput on distinct scenarios, against a hand-written Numba loop", "",
             f"`{b['command']}` at revision `{str(b['revision'])[:12]}`, {b['time_utc']}, {b['machine']['cpus']} CPUs, "
             f"{b['seconds'] / 60:.0f} min. Scenario-steps per second (best of the timed calls after the first, "
             "each measurement its own process with no compilation cache). **paper grid**: scenario i flies the "
             "straight line with fault type i mod 4 on thruster i mod 8 and current 0.25–0.33 m/s (i mod 5), "
             "1000 steps; **default spec**: draws of the Monte Carlo's default `SamplerSpec`, its full 100 s with "
             "its stiff draws. Library paths after a plain `import uasnn_jax`; the Numba peer "
             "(`benchmarks/numba_loop.py`: the same closed loop written by hand, float64, `prange` over scenarios) "
             "on one and two threads.", "",
             "| workload | batch | steps | `simulate_batch` f64 | `run_rollouts` f64 | `simulate_batch` f32 | "
             "`run_rollouts` f32 | Numba, 1 thread | Numba, 2 threads | best f64 / Numba 2 | best f32 / Numba 2 | "
             "`simulate_batch` / `run_rollouts`, f64 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["workload"], r["batch"], r["steps"]) for r in rows if r["workload"] != "copied"},
                  key=lambda k: (k[0] != "paper_grid", k[1]))
    for workload, batch, steps in keys:
        get = lambda path, dtype="float64": find(path=path, workload=workload, dtype=dtype, batch=batch, configured=True)
        sb64, rr64, sb32, rr32 = (get("simulate_batch"), get("run_rollouts"), get("simulate_batch", "float32"),
                                  get("run_rollouts", "float32"))
        n1, n2 = get("numba_1"), get("numba_2")
        if not any((sb64, rr64, n2)):
            continue
        best64, best32 = max(rate(sb64), rate(rr64)), max(rate(sb32), rate(rr32))
        lines.append(f"| {workload.replace('_', ' ')} | {batch} | {steps} | {_rate(rate(sb64))} | {_rate(rate(rr64))} | "
                     f"{_rate(rate(sb32))} | {_rate(rate(rr32))} | {_rate(rate(n1))} | {_rate(rate(n2))} | "
                     f"{best64 / rate(n2):.2f}× | {best32 / rate(n2):.2f}× | {rate(sb64) / rate(rr64):.2f} |")
    lines += ["", "The same paths beside them, float64, batch 1024 × 1000 steps:", "",
              "| variant | `simulate_batch` | `run_rollouts` |", "|---|---|---|"]
    for label, k in (("paper grid, plain `import uasnn_jax`", dict(workload="paper_grid", configured=True)),
                     ("paper grid, `UASNN_NO_XLA_FLAGS=1` (XLA's defaults)", dict(workload="paper_grid", configured=False)),
                     ("one scenario copied (every time signal shared: a best case)", dict(workload="copied", configured=True))):
        cells = [_rate(rate(find(path=p, dtype="float64", batch=1024, **k))) for p in ("simulate_batch", "run_rollouts")]
        lines.append(f"| {label} | {cells[0]} | {cells[1]} |")
    for r in (r for r in rows if "peer_vs_library_max_rel" in r):
        d = r["peer_vs_library_max_rel"]
        worst = {k: v for k, v in d.items() if not k.endswith("_inf_pattern_equal")}
        same = all(v for k, v in d.items() if k.endswith("_inf_pattern_equal"))
        lines += ["", f"The peer against `run_rollouts` on the {r['workload'].replace('_', ' ')} batch of {r['batch']} "
                  "(largest difference relative to max(1, |value|)): "
                  + ", ".join(f"{k} {v:.1e}" for k, v in worst.items())
                  + f"; end events and times {'identical' if same else 'DIFFERENT'}."]
    lines += ["", "First calls (s, compiling included) on the paper grid, float64:", "",
              "| batch | `simulate_batch` | `run_rollouts` | Numba (2 threads) |", "|---|---|---|---|"]
    for batch in sorted({r["batch"] for r in rows if r["workload"] == "paper_grid"}):
        cells = [find(path=p, workload="paper_grid", dtype="float64", batch=batch, configured=True)
                 for p in ("simulate_batch", "run_rollouts", "numba_2")]
        lines.append(f"| {batch} | " + " | ".join(f"{c['first_call_s']:.1f}" if c else "—" for c in cells) + " |")
    for g in b.get("gradient", []):
        lines += ["", f"Tuning gradient (discrete adjoint), batch {g['batch']} × {g['steps']} steps: "
                  f"{g['run_s']:.3f} s, {g['ratio_to_forward']:.2f}× its forward pass ({g['forward_s']:.3f} s), "
                  f"first call {g['first_call_s']:.1f} s."]
    fc = b.get("first_command")
    if fc:
        lines += ["", f"A newcomer's first command, `uasnn simulate --case straight --fault incipient` (one 100 s "
                  f"rollout) in a fresh process: {fc['empty_cache']['wall_s']:.1f} s with an empty compilation cache, "
                  f"{fc['warm_cache']['wall_s']:.1f} s with a warm one, at this run's revision (the start-up section "
                  "below measures the current one against an earlier tree)."]
    return lines + [""]


def _line(points):
    """Least-squares (intercept, slope) through (x, y) points."""
    x, y = np.array(points, float).T
    slope, intercept = np.polyfit(x, y, 1)
    return intercept, slope


def step_anatomy_section(b) -> list:
    """One block of distinct scenarios on one core: time, the work the step needs, where the samples fall."""
    lines = ["## Where a step's time goes: one block on one core", "",
             f"{_source(b)}. One structure-of-arrays block of paper-grid scenarios, 1000 steps, on one device, "
             "against XLA's count of the work of one RK4 stage's vector field compiled alone (four per step; each "
             "operation of the model once), the loop nests (kernels) the compiled program runs per step when no "
             "scenario is sub-stepped, the same program at three block sizes, one core's GEMM and L2 streaming "
             "rates as its practical peaks, perf's samples of the run and libm's calls counted by uprobes "
             "(`benchmarks/step_anatomy.py`).", "",
             "| dtype | block | ns per scenario-step | flops per scenario-step (4 stages) | transcendentals per "
             "scenario-step (4 stages) | bytes through the stage's fusions per scenario-step (4 stages) | "
             "achieved Gflop/s | one-thread GEMM Gflop/s | achieved GB/s | kernels per step (of which copies; fusions in the program) | "
             "ns per kernel and scenario | samples in libm | samples in compiled code |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    peak = b.get("core_peaks", {})
    for r in b["rows"]:
        flops, trans = 4 * r["stage_flops_per_scenario"], 4 * r["stage_transcendentals_per_scenario"]
        moved, ns = 4 * r["stage_bytes_per_scenario"], r["ns_per_scenario_step"]
        objects = r.get("samples", {}).get("by_object_percent", {})
        libm = sum(v for k, v in objects.items() if k.startswith("libm"))
        kernels = r.get("kernels_per_step", float("nan"))
        lines.append(f"| {r['dtype']} | {r['block']} | {ns:.0f} | {flops:.0f} | {trans:.0f} | {moved:.0f} | "
                     f"{flops / ns:.2f} | {peak.get(r['dtype'], float('nan')):.1f} | {moved / ns:.1f} | "
                     f"{kernels:.0f} ({r.get('copies_per_step', float('nan')):.0f}; {r.get('fusions_in_program', '—')}) | "
                     f"{ns / kernels:.1f} | {libm:.0f} % | "
                     f"{objects.get('compiled code', float('nan')):.0f} % |")
    per_dtype = {}
    for r in b["rows"]:
        points = [(q["block"], q["ns_per_scenario_step"] * q["block"]) for q in b.get("block_sizes", [])
                  if q["dtype"] == r["dtype"]] + [(r["block"], r["ns_per_scenario_step"] * r["block"])]
        if len(points) < 3 or r["dtype"] not in peak or "l2_stream_GBps" not in peak:
            continue
        fixed, per_scenario = _line(points)  # ns per block-step: fixed + per_scenario × block
        flops, moved = 4 * r["stage_flops_per_scenario"], 4 * r["stage_bytes_per_scenario"]
        sizes = ", ".join(f"{B}: {t / B:.0f}" for B, t in sorted(points))
        lines += ["", f"{r['dtype']}: ns per scenario-step at blocks of {sizes}. A block-step costs {fixed / 1e3:.1f} µs "
                  f"whatever its size ({fixed / r['kernels_per_step']:.0f} ns for each of its {r['kernels_per_step']:.0f} "
                  f"loop nests) plus {per_scenario:.0f} ns per scenario: at the default block, "
                  f"{100 * per_scenario * r['block'] / (fixed + per_scenario * r['block']):.0f} % of the time is per scenario. "
                  f"Per scenario, the step's {flops:.0f} flops run at {flops / per_scenario:.1f} Gflop/s "
                  f"({100 * flops / per_scenario / peak[r['dtype']]:.0f} % of this core's GEMM rate) and the "
                  f"{moved / 1e3:.1f} kB its loop nests load and store at {moved / per_scenario:.1f} GB/s "
                  f"({100 * moved / per_scenario / peak['l2_stream_GBps']:.0f} % of its L2 streaming rate)."]
        per_dtype[r["dtype"]] = (per_scenario, flops, moved)
    if {"float64", "float32"} <= set(per_dtype):
        (t64, f64, m64), (t32, f32, m32) = per_dtype["float64"], per_dtype["float32"]
        at_block = {r["dtype"]: r["ns_per_scenario_step"] for r in b["rows"]}
        lines += ["", f"float32 does {f32 / f64:.2f} of float64's flops per scenario and moves {m32 / m64:.2f} of its "
                  f"bytes; it took {t32 / t64:.2f} of float64's time per scenario by the lines above and "
                  f"{at_block['float32'] / at_block['float64']:.2f} at the default block. Neither the arithmetic nor "
                  "the traffic reaches the core's peak rate: the per-scenario cost is that of running the step as "
                  "hundreds of small loop nests, each storing its results for the next. Fewer, larger fusions of "
                  "the same step are what would cut it; a larger block does not (the measurements below list what "
                  "was tried)."]
    calls = [(r["dtype"], r["libm_calls_per_scenario_step"]) for r in b["rows"] if r.get("libm_calls_per_scenario_step")]
    if calls:
        lines += ["", "libm calls per scenario-step (uprobes on libm's float64 functions, which XLA:CPU calls once per "
                  "element; float32's sinf and sincosf are not probed, their share is in the samples column above):", "", "| dtype | " + " | ".join(calls[0][1]) + " | total |",
                  "|---|" + "---|" * (len(calls[0][1]) + 1)]
        lines += [f"| {d} | " + " | ".join(f"{v:.1f}" for v in c.values()) + f" | {sum(c.values()):.1f} |" for d, c in calls]
    return lines + [""]


def float32_verdicts_section(b) -> list:
    p = b["pooled"]
    lines = ["## What float32's speed buys: its verdicts against float64's", "",
             f"{_source(b)}. The draws of `uasnn falsify`'s random-floor search (the lowest-margin 1/{b['pool']} "
             f"of the `{b['spec']}` spec's faulty draws within the thrust budget, {b['budget_per_seed']} per seed) "
             "drawn in float64 and flown by TSPPC at Table 4's gains in float64 and, cast, in float32, in one "
             "process (`benchmarks/float32_verdicts.py`). \"Lost\": the rollout left the envelope at or after the "
             "first fault's onset; \"verified\": also lost at dt / 5, the numpy LP's margin ≥ 0 and the fault-free "
             "twin kept, in the same precision.", "",
             "| seed | draws | lost, float64 | lost, float32 | verified, float64 | verified, float32 | lost in float32 "
             "only | lost in float64 only | McNemar p |", "|---|---|---|---|---|---|---|---|---|"]
    for s in b["seeds"]:
        k = s["paired_kept"]
        lines.append(f"| {s['seed']} | {s['draws']} | {s['lost_after_onset']['float64']} | "
                     f"{s['lost_after_onset']['float32']} | {s['verified_counterexamples']['float64']} | "
                     f"{s['verified_counterexamples']['float32']} | {k['only_first']} | {k['only_second']} | "
                     f"{k['mcnemar_p']:.2g} |")
    lines.append(f"| all | {p['draws']} | {p['lost_after_onset']['float64']} | {p['lost_after_onset']['float32']} | "
                 f"{p['verified_counterexamples']['float64']} | {p['verified_counterexamples']['float32']} | "
                 f"{p['kept_in_float64_only']} | {p['kept_in_float32_only']} | {p['mcnemar_p']:.2g} |")
    kept = [d["robustness_where_kept"] for s in b["seeds"] for d in s["lost_in_one_only"] if d["lost_in"] == "float32"]
    if kept:
        lines += ["", f"Where float32 loses a draw that float64 keeps, float64's robustness R (docs/falsify.md) is "
                      f"{min(kept):.3f}–{max(kept):.3f} (median {float(np.median(kept)):.3f})."]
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
    if (b := _load("benchmarks.json")) is not None:
        lines += throughput_section(b)
    if (b := _load("benchmarks_revisions.json")) is not None:
        lines += revisions_section(b)
    if (b := _load("benchmarks_montecarlo.json")) is not None:
        lines += montecarlo_section(b)
    if (b := _load("benchmarks_cold_start.json")) is not None:
        lines += cold_start_section(b)
    if (b := _load("benchmarks_float32_verdicts.json")) is not None:
        lines += float32_verdicts_section(b)
    if (b := _load("benchmarks_step_anatomy.json")) is not None:
        lines += step_anatomy_section(b)
    for path in sorted(R.glob("benchmarks_gradient_parts*.json")):
        lines += gradient_parts_section(json.loads(path.read_text()))
    if (b := _load("backend_measurements.json")) is not None:
        lines += backend_section(b)
    OUT.write_text("\n".join(lines))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
