"""Time and peak memory per gradient of the tuning objective, reverse vs forward mode (issue 5).

    python benchmarks/gradient_modes.py [--batch 32] [--durations 10 100]

Each measurement runs in a fresh subprocess (peak RSS is per process). Results go to
results/gradient_modes.json; both modes in one run, on one machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CHILD = r"""
import json, resource, sys, time
import jax
jax.config.update("jax_enable_x64", True)
import uasnn_jax as u
from tuning import from_gains, TuneConfig
from tuning.objective import ObjectiveWeights
from tuning.params import Margins
from tuning.train import gradient_fn
from uasnn_jax import sample_scenarios
mode, batch, duration, remat = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
cfg = TuneConfig(mode=mode, batch=batch, duration=duration, checkpoint_every=remat)
scenarios, _ = sample_scenarios(jax.random.PRNGKey(0), batch, cfg.spec())
g = gradient_fn(cfg, {"int_epsilon2": 20.0, "int_uc2": 4e4}, ObjectiveWeights(), Margins())
raw = from_gains(u.paper_gains())
t0 = time.perf_counter(); jax.block_until_ready(g(raw, scenarios)); first = time.perf_counter() - t0
t0 = time.perf_counter(); jax.block_until_ready(g(raw, scenarios)); run = time.perf_counter() - t0
print(json.dumps({"mode": mode, "batch": batch, "duration": duration, "checkpoint_every": remat,
                  "first_call_s": first, "gradient_s": run,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--durations", type=float, nargs="+", default=[10.0])
    ap.add_argument("--out", default="results/gradient_modes.json")
    args = ap.parse_args()
    rows = []
    for duration in args.durations:
        for mode in ("reverse", "forward"):
            proc = subprocess.run([sys.executable, "-c", CHILD, mode, str(args.batch), str(duration), "100"],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                print(proc.stderr[-3000:], file=sys.stderr)
                raise SystemExit(1)
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(json.dumps(row), flush=True)
    Path(args.out).write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
