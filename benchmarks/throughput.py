"""Throughput on the batches users fly, against the loop a user would write by hand (the Numba peer).

    pip install -e ".[bench]"
    python benchmarks/throughput.py [--quick] [--out results/benchmarks.json] [--force]

Workloads (``benchmarks/workloads.py``): ``paper_grid``, distinct scenarios of the paper's straight line
(fault types, currents and thrusters cycling), 1000 steps, at batches 1, 64, 1024 and 8192;
``default_spec``, draws of the Monte Carlo's default ``SamplerSpec`` over its full 100 s, at batch 1024;
and ``copied``, one scenario copied (every time signal shared), the labelled best case. Paths: the
library's ``simulate_batch`` and ``run_rollouts`` in float64 and float32 after a plain ``import
uasnn_jax`` (which sets its XLA:CPU flags), the same with ``UASNN_NO_XLA_FLAGS=1`` (XLA's defaults),
and the Numba peer (``benchmarks/numba_loop.py``, float64) on one and on two threads, its metrics
checked against ``run_rollouts`` first. Every measurement runs in a fresh process with no compilation
cache (``first_call_s`` includes compiling) and the variants alternate, so each ratio comes from one run
on one machine. Also: the tuning gradient's ratio to its forward pass, and a newcomer's first command
(``uasnn simulate``) from a fresh process with an empty and with a warm compilation cache. The numbers
go to results/benchmarks.json and, through ``benchmarks/render.py``, docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).parent.parent

# one measurement → JSON on the last line of stdout
WORKER = r"""
import json, os, resource, sys, time
sys.path.insert(0, "benchmarks")
path, workload, dtype_name, batch, steps, repeats = sys.argv[1:7]
batch, steps, repeats = int(batch), int(steps), int(repeats)
import uasnn_jax as u
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", dtype_name == "float64")
import workloads
dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
gains = u.paper_gains(dtype)
sc = workloads.build(workload, batch, steps or None, dtype)
n_steps = sc.n_steps
extra = {}
if path == "simulate_batch":
    run = lambda: jax.block_until_ready(u.simulate_batch(sc, gains, metrics_only=True).metrics.max_ratio)
elif path == "run_rollouts":
    run = lambda: u.run_rollouts(sc, gains).metrics.max_ratio
else:  # numba_<threads>
    import numba, numba_loop
    numba.set_num_threads(int(path.split("_")[1]))
    rows, gn = numba_loop.flatten(sc), numba_loop.gains_row(gains)
    run = lambda: numba_loop.rollouts(rows, gn, n_steps)
    if os.environ.get("CHECK_PEER") == "1":  # the peer's metrics against the library's, on this batch
        lib = numba_loop.metrics_of(u.run_rollouts(sc, gains))
        mine = run()
        diff = {}
        for k, name in enumerate(numba_loop.METRICS):
            a, b = lib[:, k], mine[:, k]
            same = np.isfinite(a) == np.isfinite(b)
            fin = np.isfinite(a) & np.isfinite(b)
            rel = np.abs(a - b)[fin] / np.maximum(1.0, np.abs(a[fin]))
            diff[name] = float(rel.max()) if rel.size else 0.0
            diff[name + "_inf_pattern_equal"] = bool(same.all())
        extra["peer_vs_library_max_rel"] = diff
t0 = time.perf_counter(); run(); first = time.perf_counter() - t0
runs = []
for _ in range(repeats):
    t0 = time.perf_counter(); run(); runs.append(time.perf_counter() - t0)
best = min(runs)
print(json.dumps({"path": path, "workload": workload, "dtype": dtype_name, "batch": batch, "steps": n_steps,
                  "configured": os.environ.get("UASNN_NO_XLA_FLAGS", "") in ("", "0"),
                  "first_call_s": first, "run_s": best, "runs_s": runs,
                  "scenario_steps_per_s": batch * n_steps / best, "devices": len(jax.devices()),
                  "xla_flags": os.environ.get("XLA_FLAGS", ""),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **extra}))
"""

# the gradient of the tuning objective against the forward rollout of the same batch and horizon
GRADIENT = r"""
import json, resource, sys, time
mode, batch, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
import uasnn_jax as u
import jax
jax.config.update("jax_enable_x64", True)
from tuning import TuneConfig, from_gains
from tuning.objective import ObjectiveWeights, objective
from tuning.params import Margins, to_gains
from tuning.train import gradient_fn
cfg = TuneConfig(mode="reverse", batch=batch, duration=steps * 0.01, checkpoint_every=10)
scenarios, _ = u.sample_scenarios(jax.random.PRNGKey(0), batch, cfg.spec())
reference = {"int_epsilon2": 20.0, "int_uc2": 4e4, "int_unsettled2": 1.0}
raw = from_gains(u.paper_gains())
forward = jax.jit(lambda r, s: objective(r, s, reference, to_gains, ObjectiveWeights())[0])
g = gradient_fn(cfg, ObjectiveWeights(), Margins())
def timed(call):
    t0 = time.perf_counter(); jax.block_until_ready(call()); return time.perf_counter() - t0
first = timed(lambda: g(raw, scenarios, reference))
forward_first = timed(lambda: forward(raw, scenarios))
ratios, grads, fwds = [], [], []
for _ in range(3):  # alternating in one process: the ratio is free of the drift between processes
    grads.append(timed(lambda: g(raw, scenarios, reference))); fwds.append(timed(lambda: forward(raw, scenarios)))
    ratios.append(grads[-1] / fwds[-1])
print(json.dumps({"batch": batch, "steps": steps, "first_call_s": first, "forward_first_call_s": forward_first,
                  "run_s": min(grads), "forward_s": min(fwds), "ratio_to_forward": min(ratios),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def _child(code, *args, env=None, timeout=3600):
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env={**os.environ, **(env or {})}, timeout=timeout)
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed ({args}):\n{proc.stderr[-3000:]}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    print(json.dumps(row), flush=True)
    return row


def _first_command(cache_dir) -> dict:
    """Wall time of ``uasnn simulate --case straight --fault incipient`` in a fresh process."""
    env = {**os.environ, "UASNN_COMPILATION_CACHE": str(cache_dir), "JAX_COMPILATION_CACHE_DIR": str(cache_dir)}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "uasnn_jax", "simulate", "--case", "straight", "--fault", "incipient"],
                          capture_output=True, text=True, cwd=ROOT, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"uasnn simulate failed:\n{proc.stderr[-3000:]}")
    return {"wall_s": wall}


def output_arguments(ap, default):
    """``--out`` (default ``default``) and ``--force``, shared by the benchmark scripts."""
    ap.add_argument("--out", default=default)
    ap.add_argument("--force", action="store_true", help="replace an existing --out file")


def output_path(args) -> Path:
    """``--out`` as a Path, refused before any measurement when it exists and ``--force`` is not given."""
    out = Path(args.out)
    if out.exists() and not args.force:
        raise SystemExit(f"--out: {out} exists; pass --force to replace it")
    return out


def plan(quick: bool) -> list:
    """(path, workload, dtype, batch, steps, repeats, environment) of every measurement, in the order run."""
    nocache = {"UASNN_COMPILATION_CACHE": "off"}
    default = {**nocache, "XLA_FLAGS": ""}
    unconfigured = {**default, "UASNN_NO_XLA_FLAGS": "1"}
    batches = (64, 1024) if quick else (1, 64, 1024, 8192)
    runs = []
    for batch in batches:
        repeats = 1 if batch >= 8192 else 3
        for dtype in ("float64", "float32"):
            for path in ("simulate_batch", "run_rollouts"):  # alternating: drift hits all alike
                runs.append((path, "paper_grid", dtype, batch, 1000, repeats, default))
        for threads in (1, 2):
            check = {"CHECK_PEER": "1"} if (threads, batch) == (2, 64) else {}
            runs.append((f"numba_{threads}", "paper_grid", "float64", batch, 1000, repeats, {**default, **check}))
    big = 256 if quick else 1024
    for dtype in ("float64", "float32"):
        for path in ("simulate_batch", "run_rollouts"):
            runs.append((path, "default_spec", dtype, big, 0, 2, default))
    for threads in (1, 2):
        runs.append((f"numba_{threads}", "default_spec", "float64", big, 0, 2,
                     {**default, **({"CHECK_PEER": "1"} if threads == 2 else {})}))
    for path in ("simulate_batch", "run_rollouts"):
        runs.append((path, "paper_grid", "float64", 1024, 1000, 3, unconfigured))
        runs.append((path, "copied", "float64", 1024, 1000, 3, default))
    return runs


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer and smaller batches")
    output_arguments(ap, "results/benchmarks.json")
    args = ap.parse_args()
    output_path(args)
    from uasnn_jax.output.records import git_revision

    revision = git_revision(ROOT)  # the code the children import, before any of them starts
    started = time.time()
    rows = [_child(WORKER, path, workload, dtype, batch, steps, repeats, env=env)
            for path, workload, dtype, batch, steps, repeats, env in plan(args.quick)]
    gradient = [_child(GRADIENT, "reverse", 8, 10_000, env={"UASNN_COMPILATION_CACHE": "off", "XLA_FLAGS": ""})]
    with tempfile.TemporaryDirectory(prefix="uasnn-bench-cache-") as cache:
        first_command = {"empty_cache": _first_command(cache), "warm_cache": _first_command(cache)}
    print(json.dumps(first_command), flush=True)

    from uasnn_jax.output import write_json

    result = {"command": "python benchmarks/throughput.py" + (" --quick" if args.quick else ""),
              "revision": revision, "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(started)),
              "seconds": time.time() - started, "rows": rows, "gradient": gradient, "first_command": first_command,
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}}
    write_json(args.out, result)  # written to a temporary file and renamed
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
