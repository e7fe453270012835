"""Where the tuning gradient's time goes: the reverse-mode gradient of the tuning objective against
the forward rollout of the same batch and horizon, and the parts of the gradient, in one process.

    python benchmarks/gradient_parts.py [--batch 8] [--steps 10000] [--rounds 5] [--out results/benchmarks_gradient_parts.json]

Four programs, compiled ahead of time and then called in turn, round after round (this machine's
speed drifts between processes, not within a few seconds), best of ``--rounds``:

- **forward rollout**: the objective's value through the forward rollout (what the ratio divides by);
- **gradient's forward pass**: the objective's value through the rollout a gradient goes through
  (``adjoint="discrete"``: every step taken by ``sim.adjoint.rk4_step_adjoint``), without its gradient;
- **gradient**: ``tuning.train.gradient_fn`` as shipped (reverse mode);
- **gradient, free step adjoint**: the same program with the step's backward pass
  (``sim.adjoint``'s discrete RK4 adjoint) replaced by the identity on the state's cotangent and
  zeros elsewhere, so it costs nothing: what the gradient would cost with a free adjoint of the RK4
  step (its forward pass, the step's rerun, JAX's reverse mode of the z_a update, metrics and status).

The split follows by difference: the step adjoint's backward = gradient − free-adjoint gradient; the
rest of the backward pass = free-adjoint gradient − gradient's forward pass. The split is of marginal
costs: in the shipped gradient the step's rerun and the adjoint's linearisations of the vector field at
the same stage states are one program, which XLA may share (``jax.checkpoint(prevent_cse=False)``), so
the adjoint's part is what it adds to the rerun, not what it would cost alone. Writes the timings and
the run's record (``records.run_metadata``) to ``--out``, atomically (``benchmarks/render.py`` renders
it into docs/performance.md); an existing ``--out`` is replaced only with ``--force``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from throughput import output_arguments, output_path  # noqa: E402

import uasnn_jax as u  # noqa: E402  (sets XLA's flags before JAX starts)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from uasnn_jax.sim import adjoint, scan  # noqa: E402
from tuning import TuneConfig, from_gains  # noqa: E402
from tuning.train import _gradient_fn  # noqa: E402
from tuning.objective import ObjectiveWeights, objective  # noqa: E402
from tuning.params import Margins, to_gains  # noqa: E402

REFERENCE = {"int_epsilon2": 20.0, "int_uc2": 4e4, "int_unsettled2": 1.0}  # fixed normalisers (no reference run)


def _free_step_adjoint():
    """``rk4_step_adjoint`` with the same forward pass and a backward pass that costs nothing:
    x̄ passed through, every other cotangent zero."""
    step = jax.custom_vjp(adjoint.rk4_step_adjoint.fun, nondiff_argnums=(0, 1, 2))

    def bwd(f, signals_at, count_of, res, cotangents):
        return None, adjoint._instantiate(cotangents[0], res.x), None, None, None

    step.defvjp(adjoint._fwd, bwd, symbolic_zeros=True)
    return step


def _compiled(fn, *args):
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--rounds", type=int, default=5)
    output_arguments(ap, "results/benchmarks_gradient_parts.json")
    args = ap.parse_args()
    out = output_path(args)

    cfg = TuneConfig(mode="reverse", batch=args.batch, duration=args.steps * 0.01)
    scenarios, _ = u.sample_scenarios(jax.random.PRNGKey(0), args.batch, cfg.spec())
    raw = from_gains(u.paper_gains())
    weights, k = ObjectiveWeights(), cfg.remat_steps
    gradient = _gradient_fn.__wrapped__  # uncached: each variant is traced anew
    programs, compile_s = {}, {}
    programs["forward rollout"], compile_s["forward rollout"] = _compiled(
        lambda r, s: objective(r, s, REFERENCE, to_gains, weights)[0], raw, scenarios)
    programs["gradient's forward pass"], compile_s["gradient's forward pass"] = _compiled(
        lambda r, s: objective(r, s, REFERENCE, to_gains, weights, checkpoint_every=k)[0], raw, scenarios)
    programs["gradient"], compile_s["gradient"] = _compiled(
        lambda r, s: gradient("reverse", k, weights, Margins())(r, s, REFERENCE), raw, scenarios)
    shipped = scan.rk4_step_adjoint
    scan.rk4_step_adjoint = _free_step_adjoint()
    try:
        jax.clear_caches()  # the rollout's jit would otherwise reuse the shipped step's trace
        programs["gradient, free step adjoint"], compile_s["gradient, free step adjoint"] = _compiled(
            lambda r, s: gradient("reverse", k, weights, Margins())(r, s, REFERENCE), raw, scenarios)
    finally:
        scan.rk4_step_adjoint = shipped
        jax.clear_caches()

    outputs = {name: jax.block_until_ready(p(raw, scenarios)) for name, p in programs.items()}
    # the same objective from every program (the free adjoint changes the backward pass only)
    values = [float(outputs["forward rollout"]), float(outputs["gradient's forward pass"]),
              float(outputs["gradient"][0][0]), float(outputs["gradient, free step adjoint"][0][0])]
    if max(values) - min(values) > 1e-9 * abs(values[0]):
        raise SystemExit(f"the programs disagree on the objective: {values}")
    runs = {name: [] for name in programs}
    start = time.perf_counter()
    for r in range(args.rounds):
        for name, p in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(p(raw, scenarios))
            runs[name].append(time.perf_counter() - t0)
        done = time.perf_counter() - start
        print(f"[{r + 1}/{args.rounds}] rounds done, ETA {done / (r + 1) * (args.rounds - r - 1):.0f} s", flush=True)
    best = {name: min(v) for name, v in runs.items()}
    fwd = best["forward rollout"]
    parts = {
        "gradient's forward pass": best["gradient's forward pass"],
        "rest of the backward pass (step rerun, reverse mode of z_a, metrics, status)":
            best["gradient, free step adjoint"] - best["gradient's forward pass"],
        "step adjoint's backward pass (sim.adjoint)": best["gradient"] - best["gradient, free step adjoint"],
    }

    from uasnn_jax.output import write_json
    from uasnn_jax.output.records import run_metadata

    mesh = u.sim.batch_mesh(args.batch, args.steps)
    devices = 1 if mesh is None else mesh.devices.size
    command = f"python benchmarks/gradient_parts.py --batch {args.batch} --steps {args.steps} --rounds {args.rounds}"
    result = run_metadata(command, batch=args.batch, steps=args.steps, rounds=args.rounds, devices=devices,
                          checkpoint_every=k, runs_s=runs, best_s=best, compile_s=compile_s, parts_s=parts,
                          gradient_over_forward=best["gradient"] / fwd,
                          free_adjoint_gradient_over_forward=best["gradient, free step adjoint"] / fwd)
    write_json(out, result)
    print(f"wrote {out} (python benchmarks/render.py → docs/performance.md)")


if __name__ == "__main__":
    main()
