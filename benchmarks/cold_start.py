"""Start-up: what a user waits for in a fresh process, for two source trees in one run.

    python benchmarks/cold_start.py --before /path/to/old/checkout [--after .] [--rounds 2]
        [--commands first_command reproduce] [--out results/benchmarks_cold_start.json] [--force]

Two commands, each in a fresh process (``PYTHONPATH`` set to the tree), first with an empty
compilation cache (``UASNN_COMPILATION_CACHE`` a new folder: what a fresh clone meets) and then again
with the cache that run filled (what every later run meets):

- ``first_command``: ``uasnn simulate --case straight --fault incipient``, one 100 s rollout, the
  README's first command;
- ``reproduce``: ``uasnn reproduce --force`` into a scratch folder, the paper's Section V.

Each round runs both commands for the before tree and then the after tree, so that this machine's
drift hits both alike; the best of the rounds is kept. Wall times include the interpreter's start and
JAX's import. Writes ``--out`` atomically (``benchmarks/render.py`` renders it into
docs/performance.md); an existing ``--out`` is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from revisions import started_record  # noqa: E402
from throughput import output_arguments, output_path  # noqa: E402

COMMANDS = {
    "first_command": ["simulate", "--case", "straight", "--fault", "incipient"],
    "reproduce": ["reproduce", "--force", "--out"],  # the scratch folder is appended
}


def _wall(tree: Path, which: str, cache: str, scratch: str) -> float:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")} | {
        "PYTHONPATH": str(tree), "UASNN_COMPILATION_CACHE": cache}
    args = COMMANDS[which] + ([str(Path(scratch) / "paper")] if which == "reproduce" else [])
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "uasnn_jax", *args], capture_output=True, text=True, cwd=tree, env=env,
                          timeout=1800)
    wall = time.perf_counter() - t0
    if proc.returncode:
        raise SystemExit(f"{which} in {tree} failed:\n{proc.stderr[-3000:]}")
    return wall


def measure(tree: Path, which: str) -> dict:
    """The command's wall time with an empty compilation cache, then with the one it filled."""
    with tempfile.TemporaryDirectory(prefix="uasnn-cold-") as scratch:
        cache = str(Path(scratch) / "cache")
        return {"empty_cache_s": _wall(tree, which, cache, scratch), "warm_cache_s": _wall(tree, which, cache, scratch)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--before", type=Path, required=True)
    ap.add_argument("--after", type=Path, default=Path("."))
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--commands", nargs="+", choices=list(COMMANDS), default=list(COMMANDS),
                    help="which commands to time (default both)")
    output_arguments(ap, "results/benchmarks_cold_start.json")
    args = ap.parse_args()
    out = output_path(args)
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    started = started_record(f"python benchmarks/cold_start.py --before {args.before} --rounds {args.rounds} "
                             f"--commands {' '.join(args.commands)}", trees)
    runs = {which: {side: [] for side in trees} for which in args.commands}
    for r in range(args.rounds):
        for which in args.commands:
            for side, tree in trees.items():
                runs[which][side].append(measure(tree, which))
                print(f"round {r + 1} {which} {side}: {runs[which][side][-1]}", flush=True)
    best = {which: {side: {k: min(run[k] for run in rs) for k in rs[0]} for side, rs in sides.items()}
            for which, sides in runs.items()}
    from uasnn_jax.output.records import write_json

    write_json(out, {**started, "runs": runs, "best": best})
    print(f"wrote {out} (python benchmarks/render.py → docs/performance.md)")


if __name__ == "__main__":
    main()
