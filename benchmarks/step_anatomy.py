"""Where a step's time goes: one block of distinct scenarios on one core, against the work it needs.

    python benchmarks/step_anatomy.py [--out results/benchmarks_step_anatomy.json] [--force]

One structure-of-arrays block (``sim.batch.BLOCK_SCENARIOS`` paper-grid scenarios, 1000 steps, the
sharing ``run_rollouts`` detects) compiled for one device and run in this process, float64 and float32:

- **time** per scenario-step (best of the runs after the first);
- **the work the step needs**, from XLA's cost analysis of one RK4 stage's vector field
  (``closed_loop_rhs``) compiled alone on the block: flops and transcendentals per scenario-stage, so
  four per step. It counts each operation of the model once, whatever the rollout's fusion repeats;
- **where the run's samples fall** (``perf record`` on this process, when perf is installed): libm's
  scalar sine, cosine and logarithm (XLA:CPU calls them for float64, one element at a time) against
  the code XLA compiled;
- **libm calls per scenario-step** (``perf stat`` on uprobes of libm, when perf may add them, as root):
  the transcendentals the compiled program evaluates, against the four stages' count above. Their
  ratio is what fusion duplicates (XLA:CPU fuses a producer into each consumer and evaluates it once
  per element the consumer reads);
- **kernels per step**: the loop nests (fusions and every other instruction that is not a tuple, a
  parameter or a constant) the compiled program executes per step when no scenario is sub-stepped,
  counted in its optimised HLO with the loops' trip counts (``kernels_executed``), and how many of them
  are copies (most of them the RK4 stage loop's zero-initialised carries, each copied into a buffer of
  its own). Each reads its operands from memory and writes its results back, whether or not XLA:CPU
  runs the loop as one small-loop kernel;
- **the block's size**: the same block program at 8 and 16 scenarios beside the default, so that a
  block-step's time splits into what is paid once per step (per loop nest, whatever the block holds)
  and what per scenario (per element the nests compute and move): a least-squares line through the
  three;
- **the core's peaks**: one-thread GEMM (numpy's OpenBLAS, ``OPENBLAS_NUM_THREADS=1``) in float64 and
  float32, the rate this core reaches on dense arithmetic, and numpy's ``a + b`` over three arrays of
  256 kB (within the core's L2 cache), the rate it streams data from its caches: what the achieved
  Gflop/s and GB/s read against.

Results go to results/benchmarks_step_anatomy.json and, through ``benchmarks/render.py``,
docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
LIBM_SYMBOLS = ("__sin_fma", "__cos_fma", "__sincos_fma", "__ieee754_log_fma", "__ieee754_exp_fma")
SIZE_SWEEP = (8, 16)  # further block sizes timed beside BLOCK_SCENARIOS
# instructions that move no data through a loop of their own
FREE_OPS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "after-all", "partition-id",
            "replica-id", "opt-barrier"}
GEMM = r"""
import sys, time
import numpy as np
n = 2048
for dtype in (np.float64, np.float32):
    a, b = (np.random.default_rng(k).standard_normal((n, n)).astype(dtype) for k in (0, 1))
    best = min((lambda t0: (a @ b, time.perf_counter() - t0)[1])(time.perf_counter()) for _ in range(5))
    print(np.dtype(dtype).name, 2 * n**3 / best / 1e9)
x, y, z = (np.ones(32768) for _ in range(3))  # 3 × 256 kB: within a core's L2 cache
for _ in range(100):
    np.add(x, y, out=z)
best = min((lambda t0: ([np.add(x, y, out=z) for _ in range(1000)], time.perf_counter() - t0)[1])(time.perf_counter())
           for _ in range(5))
print("l2_stream_GBps", 3 * x.nbytes * 1000 / best / 1e9)
"""

WORKER = r"""
import json, os, sys, time
sys.path.insert(0, sys.argv[1])
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import uasnn_jax as u
import workloads
from uasnn_jax.sim import rollout as R
from uasnn_jax.sim.batch import BLOCK_SCENARIOS, batch_last
from uasnn_jax.sim.closed_loop import closed_loop_rhs, initial_state, loop_constants
from uasnn_jax.sim.rollout import metrics_config, rollout_batch_on
from uasnn_jax.sim.scan import RolloutOptions
from uasnn_jax.sim.signals import Sharing, signals_at

dtype = {"float64": jnp.float64, "float32": jnp.float32}[sys.argv[2]]
steps, repeats, ready, done = int(sys.argv[3]), int(sys.argv[4]), sys.argv[5], sys.argv[6]
block = int(sys.argv[8]) if len(sys.argv) > 8 else BLOCK_SCENARIOS
sc = workloads.paper_grid(block, steps, dtype)
sharing = Sharing.detect(jax.device_get(sc))
gains = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), u.make_gains())
cfg = metrics_config(sc, R.MU2, R.SETTLE_TOL, R.OBSERVER_T0, R.SETTLE_BY)
run = jax.jit(lambda s, g, c: rollout_batch_on(s, g, c, RolloutOptions(metrics_only=True), sharing, None))
compiled = run.lower(sc, gains, cfg).compile()
open(sys.argv[7], "w").write(compiled.as_text())

# one stage's vector field on the same block, batch last, compiled alone: the work of one stage
const = batch_last(jax.vmap(loop_constants)(sc))
scb = batch_last(sc)
gb = jax.tree_util.tree_map(lambda g: g[..., None], gains)
x0, held = initial_state(scb, gb, const)
field = jax.jit(lambda x, t: closed_loop_rhs(t, x, held, scb, gb, const, signals_at(scb, t)))
cost = field.lower(x0, jnp.asarray(1.0, dtype)).compile().cost_analysis()
cost = cost[0] if isinstance(cost, list) else cost

jax.block_until_ready(compiled(sc, gains, cfg))
open(ready, "w").write("1")
while os.path.exists(ready):  # until the profiler is attached
    time.sleep(0.05)
times = []
for _ in range(repeats):
    t0 = time.perf_counter(); jax.block_until_ready(compiled(sc, gains, cfg)); times.append(time.perf_counter() - t0)
open(done, "w").write("1")  # the profiler stops here, before anything but the runs is sampled
while os.path.exists(done):
    time.sleep(0.05)
print(json.dumps({"dtype": sys.argv[2], "block": block, "steps": steps, "sharing": str(sharing), "repeats": repeats,
                  "run_s": min(times), "ns_per_scenario_step": min(times) / (block * steps) * 1e9,
                  "stage_flops_per_scenario": cost.get("flops", float("nan")) / block,
                  "stage_transcendentals_per_scenario": cost.get("transcendentals", float("nan")) / block,
                  "stage_bytes_per_scenario": cost.get("bytes accessed", float("nan")) / block}))
"""


def _libm() -> str | None:
    out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True).stdout
    for line in out.splitlines():
        if line.strip().startswith("libm.so.6 ") and "x86-64" in line:
            return line.split("=>")[-1].strip()
    return None


def _probes(libm) -> list:
    """The uprobes on libm's transcendentals that perf could add (names as perf lists them)."""
    added = []
    for symbol in LIBM_SYMBOLS:
        subprocess.run(["perf", "probe", "-q", "-x", libm, symbol], capture_output=True, text=True)
        listed = subprocess.run(["perf", "probe", "-l"], capture_output=True, text=True).stdout
        if f"probe_libm:{symbol}" in listed:
            added.append(f"probe_libm:{symbol}")
    return added


def _measure(dtype, steps, repeats, tool, probes=(), block=None) -> dict:
    """The worker in a fresh process; ``tool`` ('record', or 'stat' counting ``probes``, or None)
    attaches perf to it once the program is compiled and has run once."""
    with tempfile.TemporaryDirectory(prefix="uasnn-anatomy-") as tmp:
        ready, done = Path(tmp) / "ready", Path(tmp) / "done"
        env = {**os.environ, "UASNN_COMPILATION_CACHE": "off", "XLA_FLAGS": ""}
        hlo = Path(tmp) / "program.hlo"
        proc = subprocess.Popen([sys.executable, "-c", WORKER, str(ROOT / "benchmarks"), dtype, str(steps),
                                 str(repeats), str(ready), str(done), str(hlo)] + ([str(block)] if block else []),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
        while not ready.exists() and proc.poll() is None:
            time.sleep(0.2)
        perf, data = None, Path(tmp) / "perf.data"
        if tool == "record":
            perf = subprocess.Popen(["perf", "record", "-q", "-F", "499", "-p", str(proc.pid), "-o", str(data)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        elif tool == "stat":
            perf = subprocess.Popen(["perf", "stat", "-x", ",", "-o", str(Path(tmp) / "stat.csv"), "-e",
                                     ",".join(probes), "-p", str(proc.pid)],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if perf is not None:
            time.sleep(2.0)  # perf attaches to every thread before the timed runs start
        ready.unlink(missing_ok=True)
        while not done.exists() and proc.poll() is None:
            time.sleep(0.05)
        if perf is not None:  # stopped at the end of the timed runs
            perf.send_signal(2)
            perf.wait(timeout=120)
        done.unlink(missing_ok=True)
        out, err = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"step_anatomy worker failed:\n{err[-3000:]}")
        row = json.loads(out.strip().splitlines()[-1])
        text = hlo.read_text()
        kernels, fusions = kernels_executed(text)
        copies, _ = kernels_executed(text, only="copy")
        row.update(kernels_per_step=kernels / steps, copies_per_step=copies / steps, fusions_in_program=fusions)
        if tool == "record":
            row["samples"] = _shares(data)
        elif tool == "stat":
            calls = {}
            for line in (Path(tmp) / "stat.csv").read_text().splitlines():
                parts = line.split(",")
                if len(parts) > 2 and parts[2].startswith("probe_libm:") and parts[0].strip().isdigit():
                    calls[parts[2].split(":")[1]] = int(parts[0]) / (row["block"] * steps * repeats)
            row["libm_calls_per_scenario_step"] = calls
        return row


def _computations(text: str):
    """An optimised HLO module's computations: {name: [(opcode, line)]} and the entry's name."""
    computations, current, entry = {}, None, None
    for line in text.splitlines():
        head = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{\s*$", line)
        if head:
            current = head.group(2)
            computations[current] = []
            entry = current if head.group(1) else entry
        elif line.startswith("}"):
            current = None
        elif current is not None and (op := re.match(r"^\s*(?:ROOT )?%?[\w.\-]+ = .*? ([\w\-]+)\(", line)):
            computations[current].append((op.group(1), line))
    return computations, entry


def kernels_executed(text: str, only=None):
    """(loop nests the program executes, fusions it holds): every instruction but ``FREE_OPS`` counts
    one (with ``only``, only instructions of that opcode); a ``while`` its trip count (XLA's
    ``known_trip_count``) times its body and condition; a ``conditional`` one plus its cheapest branch
    (the common path: no scenario sub-stepped, no event); a ``call`` its callee. A loop without a known
    trip count is an error: the count would be wrong."""
    computations, entry = _computations(text)
    memo = {}

    def count(name):
        if name not in memo:
            total = 0
            for op, line in computations[name]:
                if op in FREE_OPS or (only is not None and op not in (only, "while", "conditional", "call")):
                    continue
                if op == "while":
                    trips = re.search(r'known_trip_count":\{"n":"(\d+)"', line)
                    if trips is None:
                        raise ValueError(f"a while loop without a known trip count: {line.strip()[:120]}")
                    body, cond = (re.search(rf"{k}=%?([\w.\-]+)", line).group(1) for k in ("body", "condition"))
                    total += int(trips.group(1)) * (count(body) + count(cond)) + count(cond)
                elif op == "conditional":
                    names = re.search(r"branch_computations=\{([^}]*)\}", line)
                    names = ([b.strip().lstrip("%") for b in names.group(1).split(",")] if names else
                             [re.search(rf"{k}_computation=%?([\w.\-]+)", line).group(1) for k in ("true", "false")])
                    total += (only is None) + min(count(b) for b in names)
                elif op == "call":
                    total += count(re.search(r"to_apply=%?([\w.\-]+)", line).group(1))
                else:
                    total += 1
            memo[name] = total
        return memo[name]

    fusions = sum(op == "fusion" for ops in computations.values() for op, _ in ops)
    return count(entry), fusions


def gemm_peak() -> dict:
    """One-thread GEMM Gflop/s of this core, float64 and float32, and its L2 streaming rate in GB/s
    (``l2_stream_GBps``; numpy, in a fresh process)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-c", GEMM], capture_output=True, text=True, env=env, check=True).stdout
    return {name: float(rate) for name, rate in (line.split() for line in out.strip().splitlines())}


def _shares(data: Path) -> dict:
    """Shares of perf's samples by shared object, and of libm's symbols."""
    report = lambda sort: subprocess.run(["perf", "report", "-i", str(data), "--no-children", "--sort", sort,
                                          "--stdio", "-q", "-g", "none"], capture_output=True, text=True).stdout
    share = lambda line: float(line.split("%")[0])
    by_object, by_symbol = {}, {}
    for line in report("dso").splitlines():
        if "%" in line:
            name = line.split("%", 1)[1].strip()
            by_object["compiled code" if name.startswith("[JIT]") else name] = share(line)
    for line in report("dso,sym").splitlines():
        if "%" in line and "libm" in line:
            by_symbol[re.split(r"\]\s+", line)[-1].strip()] = share(line)
    return {"by_object_percent": by_object, "libm_by_symbol_percent": by_symbol}


def main():
    from throughput import output_arguments, output_path

    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1000)
    output_arguments(ap, "results/benchmarks_step_anatomy.json")
    args = ap.parse_args()
    out = output_path(args)
    from revisions import started_record

    started = started_record(f"python benchmarks/step_anatomy.py --steps {args.steps}", {"measured": ROOT})
    perf = shutil.which("perf") is not None
    libm = _libm() if perf else None
    probes = _probes(libm) if libm and os.geteuid() == 0 else []
    peaks = [gemm_peak()]  # measured again after the rows, the larger of the two kept (the machine drifts)
    print(json.dumps({"peaks": peaks[0]}), flush=True)
    rows = []
    for dtype in ("float64", "float32"):
        row = _measure(dtype, args.steps, 5, None)
        if perf:
            row.update({k: v for k, v in _measure(dtype, args.steps, 30, "record").items() if k == "samples"})
        if probes:
            row.update({k: v for k, v in _measure(dtype, args.steps, 4, "stat", probes).items()
                        if k == "libm_calls_per_scenario_step"})
        print(json.dumps(row), flush=True)
        rows.append(row)
    # the time of one block-step against the block's size: what is paid per step (per loop nest) and
    # what per scenario (per element the nests compute and move)
    sizes = []
    for block in SIZE_SWEEP:
        for dtype in ("float64", "float32"):
            r = _measure(dtype, args.steps, 5, None, block=block)
            sizes.append({k: r[k] for k in ("dtype", "block", "ns_per_scenario_step", "kernels_per_step")})
            print(json.dumps(sizes[-1]), flush=True)
    from uasnn_jax.output import write_json

    peaks.append(gemm_peak())
    peak = {k: max(p[k] for p in peaks) for k in peaks[0]}
    write_json(out, {**started, "rows": rows, "perf": perf, "probes": probes, "core_peaks": peak, "block_sizes": sizes,
                     "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                                 "cpu": platform.processor() or platform.machine()}})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
