"""Repeated, alternating measurements of the small cases where one run of ``throughput.py`` is within
this machine's drift: float32 against float64 at one batch size, and one 100 s rollout.

    python benchmarks/repeat.py [--batch 64] [--repeats 3] [--out results/benchmarks_repeat.json]

Each repetition runs, each in a fresh process, ``throughput.py``'s batched measurement for float64
and float32 through both current paths (``simulate_batch`` on one device, ``run_rollouts`` on every
core) and its 100 s rollout; the repetitions alternate, so the machine's drift hits every variant
alike. The best of the two paths is the rate a user gets at that batch. Writes the rows with the
run's record (``records.run_metadata``: revision, versions, machine) to ``--out`` and a summary next to it (``.md``), each written atomically.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import throughput  # noqa: E402
from baseline import baseline_path  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    throughput.output_arguments(ap, "results/benchmarks_repeat.json")
    args = ap.parse_args()
    out = throughput.output_path(args)
    env = {"UASNN_BASELINE": str(baseline_path()), "XLA_FLAGS": ""}
    batched, single = [], []
    for rep in range(args.repeats):
        for dtype in ("float64", "float32"):
            for variant in ("current", "current_all_devices"):
                row = throughput._child(throughput.WORKER, variant, dtype, args.batch, args.steps, env=env)
                batched.append({**row, "repeat": rep})
        single.append({**throughput._child(throughput.SINGLE, env={"XLA_FLAGS": ""}), "repeat": rep})
        print(f"[{rep + 1}/{args.repeats}] repetitions done", flush=True)

    best = {}  # (repeat, dtype) → the better path's rate
    for r in batched:
        key = (r["repeat"], r["dtype"])
        best[key] = max(best.get(key, 0.0), r["scenario_steps_per_s"])
    ratios = [best[(k, "float32")] / best[(k, "float64")] for k in range(args.repeats)]
    from uasnn_jax.output import write_json
    from uasnn_jax.output.records import run_metadata, write_text_atomic

    command = f"python benchmarks/repeat.py --batch {args.batch} --steps {args.steps} --repeats {args.repeats}"
    result = run_metadata(command, batch=args.batch, steps=args.steps, repeats=args.repeats, batched=batched,
                          single_100s_rollout=single, float32_over_float64_best=ratios)
    write_json(out, result)
    lines = [f"# Repeated measurements (revision `{result['git_revision']}`)", "",
             f"Produced by `{command}`: "
             f"{args.repeats} alternating repetitions, each measurement a fresh process, on {os.cpu_count()} CPUs.", "",
             f"## Batch {args.batch}, {args.steps} steps: best of the two current paths, scenario-steps/s", "",
             "| repetition | float64 | float32 | float32 / float64 |", "|---|---|---|---|"]
    for k in range(args.repeats):
        lines.append(f"| {k + 1} | {best[(k, 'float64')]:.3g} | {best[(k, 'float32')]:.3g} | {ratios[k]:.2f} |")
    lines += ["", "## One 100 s rollout (`simulate`, metrics only, after compile)", "",
              "| repetition | run (s) | compile (s) |", "|---|---|---|"]
    for r in single:
        lines.append(f"| {r['repeat'] + 1} | {r['run_s']:.3f} | {r['compile_s']:.1f} |")
    write_text_atomic(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print(f"wrote {out} and {out.with_suffix('.md')}")


if __name__ == "__main__":
    main()
