"""Two source trees on the same workloads, alternating in fresh processes in one run: does a change
slow anything down?

    python benchmarks/revisions.py --before /path/to/old/checkout [--after .] [--rounds 2]
        [--out results/benchmarks_revisions.json] [--force]

Each round runs every workload once per tree, before and after in turn, each in its own process
(``PYTHONPATH`` set to the tree), so that this machine's drift between processes hits both alike;
the best of the rounds is kept. The workloads are the ones users run, on distinct scenarios drawn
from the default ``SamplerSpec`` (its stiff draws included):

- ``run_rollouts``: 1024 draws × 1000 steps, float64, metrics only (the Monte Carlo runner);
- ``simulate_batch``: 64 draws × 1000 steps, float64, metrics only;
- ``simulate``: one 100 s rollout of the paper's straight line with the incipient fault;
- the tuning gradient: 8 draws × 10⁴ steps, reverse mode through the discrete adjoint.

Run times are the best of several calls after the first (which compiles: ``first_call_s``); the
gradient's ratio to the forward rollout of the same batch is the best of three alternations in one
process. Writes ``--out`` atomically (``benchmarks/render.py``
renders it into docs/performance.md); an existing ``--out`` is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from throughput import output_arguments, output_path  # noqa: E402

WORKLOAD = r'''
import inspect, json, sys, time, warnings
import uasnn_jax as u
if hasattr(u, "configure_cpu"):
    u.configure_cpu(warn=False)
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
warnings.simplefilter("ignore")
which = sys.argv[1]
G = u.paper_gains()

def timed(fn, calls=5):
    t0 = time.perf_counter(); jax.block_until_ready(fn()); first = time.perf_counter() - t0
    runs = []
    for _ in range(calls):
        t0 = time.perf_counter(); jax.block_until_ready(fn()); runs.append(time.perf_counter() - t0)
    return first, min(runs)

def draws(n, duration):
    return u.sample_scenarios(jax.random.PRNGKey(0), n, u.SamplerSpec(duration=duration))[0]

if which == "run_rollouts":
    sc = draws(1024, 10.0)
    first, run = timed(lambda: u.run_rollouts(sc, G).metrics.max_ratio, calls=3)
    out = {"first_call_s": first, "run_s": run, "scenario_steps_per_s": 1024 * 1000 / run}
elif which == "simulate_batch":
    sc = draws(64, 10.0)
    first, run = timed(lambda: u.simulate_batch(sc, G, metrics_only=True).metrics.max_ratio)
    out = {"first_call_s": first, "run_s": run, "scenario_steps_per_s": 64 * 1000 / run}
elif which == "simulate":
    sc = u.paper_scenario("straight", "incipient")
    first, run = timed(lambda: u.simulate(sc, G, metrics_only=True).metrics.max_ratio)
    out = {"first_call_s": first, "run_s": run, "scenario_steps_per_s": 10_000 / run}
else:
    from tuning import TuneConfig, from_gains
    from tuning.objective import ObjectiveWeights, objective
    from tuning.params import Margins, to_gains
    from tuning.train import gradient_fn
    cfg = TuneConfig(mode="reverse", batch=8, duration=100.0)
    sc = u.sample_scenarios(jax.random.PRNGKey(0), 8, cfg.spec())[0]
    raw, ref = from_gains(G), {"int_epsilon2": 20.0, "int_uc2": 4e4, "int_unsettled2": 1.0}
    grad = gradient_fn(cfg, ObjectiveWeights(), Margins())
    forward = jax.jit(lambda r, s: objective(r, s, ref, to_gains, ObjectiveWeights())[0])
    first, run = timed(lambda: grad(raw, sc, ref), calls=1)
    _, fwd = timed(lambda: forward(raw, sc), calls=1)
    runs = []
    for _ in range(3):  # alternating in one process: the ratio is free of the drift between processes
        _, g = timed(lambda: grad(raw, sc, ref), calls=1); _, f = timed(lambda: forward(raw, sc), calls=1)
        runs.append(g / f)
    out = {"first_call_s": first, "run_s": run, "forward_s": fwd, "ratio_to_forward": min(runs)}
print("RESULT " + json.dumps(out))
'''
WORKLOADS = ("run_rollouts", "simulate_batch", "simulate", "tuning_gradient")


def tree_environment(tree: Path, **extra) -> dict:
    """This process's environment for a child that imports ``tree``'s package: no XLA_FLAGS of ours (the
    tree sets its own), no compilation cache (compiling is part of what is measured), ``extra`` on top."""
    return {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {
        "PYTHONPATH": str(tree), "UASNN_COMPILATION_CACHE": "off", **extra}


def _run(tree: Path, which: str) -> dict:
    env = tree_environment(tree, JAX_ENABLE_X64="1")
    out = subprocess.run([sys.executable, "-c", WORKLOAD, which], capture_output=True, text=True, env=env,
                         cwd=tree, timeout=1800)
    lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
    if out.returncode or not lines:
        raise SystemExit(f"{which} in {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def _revision(tree: Path) -> str:
    rev = subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(["git", "-C", str(tree), "status", "--porcelain", "--", ":(top)",
                            ":(top,exclude)results"], capture_output=True, text=True)
    return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def started_record(command, trees) -> dict:
    """``run_metadata`` with each tree's revision, taken before anything runs: the trees measured, not
    the trees as they are when the run ends."""
    from uasnn_jax.output.records import run_metadata

    return run_metadata(command, revisions={side: _revision(tree) for side, tree in trees.items()})


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", type=Path, required=True)
    ap.add_argument("--after", type=Path, default=Path("."))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--only", choices=WORKLOADS, nargs="*", default=list(WORKLOADS))
    output_arguments(ap, "results/benchmarks_revisions.json")
    args = ap.parse_args()
    out = output_path(args)
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    started = started_record(f"python benchmarks/revisions.py --before {args.before} --rounds {args.rounds}", trees)
    runs = {which: {side: [] for side in trees} for which in args.only}
    for r in range(args.rounds):
        for which in args.only:
            for side, tree in trees.items():
                runs[which][side].append(_run(tree, which))
                print(f"round {r + 1} {which} {side}: {runs[which][side][-1]}", flush=True)
    best = {which: {side: min(rs, key=lambda x: x["run_s"]) for side, rs in sides.items()}
            for which, sides in runs.items()}
    from uasnn_jax.output.records import write_json

    write_json(out, {**started, "runs": runs, "best": best})
    print(f"wrote {out} (python benchmarks/render.py → docs/performance.md)")


if __name__ == "__main__":
    main()
