"""The Monte Carlo's default run, end to end, under two source trees: how much faster, and are the
answers the same?

    python benchmarks/montecarlo_revisions.py --before /path/to/old/checkout [--after .]
        [--out results/benchmarks_montecarlo.json] [--force]

Each tree runs ``uasnn montecarlo`` with its defaults (2 flights × 8192 draws of the default spec, the
dt/5 reruns of the boundary draws and the fault-free twins included) in a fresh process, with no
compilation cache (``UASNN_COMPILATION_CACHE=off``: compiling is part of what a user waits for), the
two trees one after the other. Recorded: each run's wall time from the process's start to its exit,
and the comparison of the two results — every success count, outcome and flag of ``metrics.npz``
equal or not (with the number of draws that differ), and each float metric's largest relative
difference over the draws where both are finite (relative to max(1, |value|)), with whether the
non-finite patterns agree. Writes ``--out`` atomically (``benchmarks/render.py`` renders it into
docs/performance.md); an existing ``--out`` is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from revisions import started_record, tree_environment  # noqa: E402
from throughput import output_arguments, output_path  # noqa: E402


def _montecarlo(tree: Path, out: Path) -> float:
    """Wall seconds of ``uasnn montecarlo --out out`` run from ``tree`` with no compilation cache."""
    env = tree_environment(tree)
    t0 = time.perf_counter()
    run = subprocess.run([sys.executable, "-m", "uasnn_jax", "montecarlo", "--out", str(out)], env=env,
                         cwd=tree, capture_output=True, text=True, timeout=4 * 3600)
    wall = time.perf_counter() - t0
    if run.returncode:
        raise SystemExit(f"uasnn montecarlo in {tree} failed:\n{run.stderr[-3000:]}")
    return wall


def compare_metrics(before: Path, after: Path) -> dict:
    """Field by field, the two runs' metrics.npz: exact fields (bool, int) as the number of draws that
    differ; float fields as the largest relative difference where both are finite."""
    a, b = np.load(before), np.load(after)
    exact, floats = {}, {}
    for key in sorted(set(a.files) & set(b.files)):
        x, y = a[key], b[key]
        if x.dtype.kind in "biu":
            rows = (x != y).reshape(len(x), -1).any(axis=1)
            exact[key] = int(rows.sum())
            continue
        finite = np.isfinite(x) & np.isfinite(y)
        rel = np.abs(x[finite] - y[finite]) / np.maximum(1.0, np.abs(x[finite]))
        floats[key] = {"max_rel": float(rel.max()) if rel.size else 0.0,
                       "nonfinite_pattern_equal": bool((np.isfinite(x) == np.isfinite(y)).all())}
    return {"only_before": sorted(set(a.files) - set(b.files)), "only_after": sorted(set(b.files) - set(a.files)),
            "exact_fields_draws_differing": exact, "float_fields": floats}


def verdicts(summary: dict) -> dict:
    """What a Monte Carlo answers, per flight: the success counts and the outcomes that hold a draw (a
    newer tree may name an outcome that an older one had no name for, as long as no draw has it)."""
    return {name: {"successes": f["success"]["successes"],
                   "within_budget_successes": f["within_budget"]["success"]["successes"],
                   "lost_after_fault_onset": f["within_budget"]["lost_after_fault_onset"],
                   "outcomes": {k: v for k, v in f["outcomes"].items() if v}}
            for name, f in summary["flights"].items()}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", type=Path, required=True)
    ap.add_argument("--after", type=Path, default=Path("."))
    output_arguments(ap, "results/benchmarks_montecarlo.json")
    args = ap.parse_args()
    out = output_path(args)
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    started = started_record(f"python benchmarks/montecarlo_revisions.py --before {args.before}", trees)
    with tempfile.TemporaryDirectory() as scratch:
        wall, answers = {}, {}
        for side, tree in trees.items():
            wall[side] = _montecarlo(tree, Path(scratch) / side)
            answers[side] = verdicts(json.loads((Path(scratch) / side / "summary.json").read_text()))
            print(f"{side}: {wall[side]:.1f} s, {answers[side]}", flush=True)
        metrics = compare_metrics(Path(scratch) / "before" / "metrics.npz", Path(scratch) / "after" / "metrics.npz")
    floats = metrics["float_fields"]
    record = {**started, "wall_s": wall, "after_over_before": wall["after"] / wall["before"],
              "verdicts": answers, "verdicts_equal": answers["before"] == answers["after"],
              "largest_float_difference": max(floats.items(), key=lambda kv: kv[1]["max_rel"]) if floats else None,
              "metrics": metrics}
    from uasnn_jax.output.records import write_json

    write_json(out, record)
    print(f"wrote {out}: after/before {record['after_over_before']:.3f}, verdicts equal: {record['verdicts_equal']}")


if __name__ == "__main__":
    main()
