"""Throughput of the batched rollout against the baseline code, gradients, one 100 s rollout.

    python benchmarks/throughput.py [--quick] [--out results/benchmarks.json]

The baseline is the simulator as shipped at commit ``BASELINE`` (before the layer move, the
tabulated time signals, the shared trigonometry and the CPU settings), with default settings:
``benchmarks/baseline.py`` extracts that commit's package from git into a temporary folder. Every
measurement runs in a fresh subprocess (XLA flags are per process; peak RSS is per process) and
the variants alternate, so each ratio comes from one run on one machine. The numbers go to
results/benchmarks.json and, through ``benchmarks/render.py``, docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from baseline import BASELINE, baseline_path  # noqa: E402

ROOT = Path(__file__).parent.parent

# one measurement: variant, dtype, batch, steps → JSON on the last line of stdout
WORKER = r"""
import json, os, re, resource, sys, time
variant, dtype_name, batch, steps = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
if variant.startswith("current"):
    import uasnn_jax as u
    u.configure_cpu()
else:
    sys.path.insert(0, os.environ["UASNN_BASELINE"])
    import uasnn_jax as u
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", dtype_name == "float64")
dtype = jnp.float64 if dtype_name == "float64" else jnp.float32
gains = u.paper_gains(dtype)
sc = u.paper_scenario("straight", "abrupt", current_amplitude=0.25, duration=steps * 0.01, dtype=dtype)
batch_sc = u.stack_scenarios([sc] * batch)
if variant == "current_all_devices":  # the chunked runner: chunks round-robin over every core
    run = lambda: u.run_rollouts(batch_sc, gains, chunk_size=min(batch, 128)).metrics.max_ratio
else:  # simulate_batch, one device (the current code would split the batch over every device by default)
    one = {"devices": jax.devices()[:1]} if variant.startswith("current") else {}
    run = lambda: jax.block_until_ready(u.simulate_batch(batch_sc, gains, metrics_only=True, **one).metrics.max_ratio)
t0 = time.perf_counter(); run(); first = time.perf_counter() - t0
best = float("inf")
for _ in range(3):
    t0 = time.perf_counter(); run(); best = min(best, time.perf_counter() - t0)
print(json.dumps({"variant": variant, "dtype": dtype_name, "batch": batch, "steps": steps, "first_call_s": first,
                  "run_s": best, "scenario_steps_per_s": batch * steps / best, "devices": len(jax.devices()),
                  "xla_flags": os.environ.get("XLA_FLAGS", ""),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

# the gradient of the tuning objective against the forward rollout of the same batch and horizon
GRADIENT = r"""
import json, os, resource, sys, time
mode, batch, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
import uasnn_jax as u
u.configure_cpu()
import jax
jax.config.update("jax_enable_x64", True)
from tuning import TuneConfig, from_gains
from tuning.objective import ObjectiveWeights, objective, reference_values
from tuning.params import Margins, to_gains
from tuning.train import gradient_fn
cfg = TuneConfig(mode="forward" if mode == "forward" else "reverse", batch=batch, duration=steps * 0.01,
                 checkpoint_every=10)
scenarios, _ = u.sample_scenarios(jax.random.PRNGKey(0), batch, cfg.spec())
reference = {"int_epsilon2": 20.0, "int_uc2": 4e4, "int_unsettled2": 1.0}
raw = from_gains(u.paper_gains())
if mode == "forward_rollout":
    f = jax.jit(lambda r, s: objective(r, s, reference, to_gains, ObjectiveWeights())[0])
    call = lambda: jax.block_until_ready(f(raw, scenarios))
else:
    g = gradient_fn(cfg, ObjectiveWeights(), Margins())
    call = lambda: jax.block_until_ready(g(raw, scenarios, reference))
t0 = time.perf_counter(); call(); first = time.perf_counter() - t0
best = float("inf")
for _ in range(3):
    t0 = time.perf_counter(); call(); best = min(best, time.perf_counter() - t0)
mesh = u.sim.batch_mesh(batch, steps)  # simulate_batch's split of this batch (None: one device)
print(json.dumps({"mode": mode, "batch": batch, "steps": steps, "first_call_s": first, "run_s": best,
                  "devices": 1 if mesh is None else mesh.devices.size,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

SINGLE = r"""
import json, sys, time
import uasnn_jax as u
u.configure_cpu()
import jax
jax.config.update("jax_enable_x64", True)
sc = u.paper_scenario("straight", "incipient", duration=100.0)
g = u.paper_gains()
t0 = time.perf_counter(); jax.block_until_ready(u.simulate(sc, g, metrics_only=True)); first = time.perf_counter() - t0
best = float("inf")
for _ in range(3):
    t0 = time.perf_counter(); jax.block_until_ready(u.simulate(sc, g, metrics_only=True)); best = min(best, time.perf_counter() - t0)
lowered = jax.jit(lambda s: u.simulate(s, g, metrics_only=True).metrics.max_ratio).lower(sc)
t0 = time.perf_counter(); lowered.compile(); compile_s = time.perf_counter() - t0
print(json.dumps({"first_call_s": first, "run_s": best, "compile_s": compile_s}))
"""


def _child(code, *args, env=None):
    proc = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, env={**os.environ, **(env or {})})
    if proc.returncode != 0:
        raise SystemExit(f"benchmark child failed ({args}):\n{proc.stderr[-3000:]}")
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    print(json.dumps(row), flush=True)
    return row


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


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer batch sizes")
    ap.add_argument("--rows-from", help="reuse the batched rows of an earlier run's log (JSON lines)")
    output_arguments(ap, "results/benchmarks.json")
    args = ap.parse_args()
    output_path(args)
    batches = (64, 1024) if args.quick else (1, 64, 256, 1024, 4096)
    steps = 1000
    env = {"UASNN_BASELINE": str(baseline_path()), "XLA_FLAGS": ""}
    rows = []
    if args.rows_from:
        rows = [json.loads(line) for line in Path(args.rows_from).read_text().splitlines()
                if line.startswith("{") and '"variant"' in line]
    else:
        for dtype in ("float64", "float32"):
            for batch in batches:
                for variant in ("baseline", "current", "current_all_devices"):  # alternating: drift hits all alike
                    rows.append(_child(WORKER, variant, dtype, batch, steps, env=env))
    # batch 32 (the CLI's default) with forward mode too, batch 8, and batch 8 over the tuning's 10⁴ steps
    # (large enough for simulate_batch to split it over the devices). Every child compiles from scratch;
    # the batch-32 reverse-mode child also fills a persistent compilation cache
    # (runtime.configure_compilation_cache), and a last child runs that gradient again from it
    with tempfile.TemporaryDirectory(prefix="uasnn-bench-cache-") as cache:
        cold = {"XLA_FLAGS": "", "JAX_COMPILATION_CACHE_DIR": ""}
        cached = {**cold, "JAX_COMPILATION_CACHE_DIR": cache}
        runs = [(mode, 32, steps) for mode in ("forward_rollout", "reverse", "forward")] + \
               [(mode, 8, n) for n in (steps, 10 * steps) for mode in ("forward_rollout", "reverse")]
        gradient = [_child(GRADIENT, mode, batch, n, env=cached if (mode, batch, n) == ("reverse", 32, steps) else cold)
                    for mode, batch, n in runs]
        gradient.append(_child(GRADIENT, "reverse_warm_cache", 32, steps, env=cached))
    single = _child(SINGLE, env={"XLA_FLAGS": ""})
    import numpy_loop

    numpy_rate = numpy_loop.benchmark()
    from uasnn_jax.output.records import git_revision

    result = {"baseline_commit": BASELINE, "revision": git_revision(ROOT), "steps": steps,
              "batched_rows_from": args.rows_from, "batched": rows, "gradient": gradient,
              "single_100s_rollout": single, "numpy_loop": numpy_rate,
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()}}
    from uasnn_jax.output import write_json

    write_json(args.out, result)  # written to a temporary file and renamed
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
