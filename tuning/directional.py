"""How far the tuning objective's gradient predicts its loss on the adversary's draws.

    python -m tuning.directional --out results/minimax_directional [--force]

From the tuned gains, one round of min–max's gradient adversary (``tuning.minimax._adversary_round``,
its defaults) gives the draws of the budget's edge; on them, the ``band_tolerance`` objective L and
its gradient g at the raw parameters θ (``tuning.params``), then L at θ − h g/‖g‖ for a few step
lengths h against the first-order prediction L(θ) − h ‖g‖. Where the two part at an h far below an
optimiser's step, a gradient tuner cannot descend this loss and a smoothed direction (``--tuner es``
of ``uasnn minimax``) is needed; this is the measurement behind that default (docs/falsify.md).
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import optax

STEPS = (1e-4, 1e-3, 1e-2, 3e-2)  # h, in raw-parameter units (Adam's step is of the order of its rate, 0.02)


def directional(grad, raw, scenarios, reference, steps=STEPS) -> dict:
    """L and ‖g‖ at ``raw``, and per h: the predicted and the actual L at raw − h g/‖g‖ (``grad``: the
    compiled value and gradient of ``tuning.train.gradient_fn``), with each scenario's change."""
    (value, (_, total, _)), g = grad(raw, scenarios, reference)
    norm = float(optax.tree.norm(g))
    rows = []
    for h in steps:
        moved = jax.tree_util.tree_map(lambda x, d: x - h * d / norm, raw, g)
        (v, (_, t, _)), _ = grad(moved, scenarios, reference)
        rows.append({"h": h, "predicted": float(value) - h * norm, "actual": float(v),
                     "per_scenario_change": (np.asarray(t) - np.asarray(total)).tolist()})
    return {"value": float(value), "gradient_norm": norm, "per_scenario": np.asarray(total).tolist(), "steps": rows}


def main(argv=None) -> int:
    from uasnn_jax.output import (load_gains, prepare_output, result_folder, run_metadata, with_provenance, write_json,
                                  write_text_atomic)
    from uasnn_jax.sim import scenario_of_draw
    from uasnn_jax.studies import Flight

    from .minimax import MinimaxConfig, _adversary_round
    from .objective import OBJECTIVES
    from .params import Margins, from_gains
    from .train import TuneConfig, gradient_fn, keys, training_reference

    p = argparse.ArgumentParser(prog="python -m tuning.directional", description=__doc__.splitlines()[0])
    p.add_argument("--gains", default="results/tuning/tuned_gains.json", help="the TSPPC gains file to start from")
    p.add_argument("--out", default="results/minimax_directional")
    p.add_argument("--force", action="store_true", help="replace an existing result folder")
    args = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    out = prepare_output(args.out, args.force)
    started = run_metadata("python -m tuning.directional", gains=args.gains)
    cfg, mm = TuneConfig(objective="band_tolerance"), MinimaxConfig(hard=8, adversarial=8)
    gains, _ = load_gains(args.gains)
    train_key, _ = keys(cfg)
    spec = cfg.spec()
    hard, record, _ = _adversary_round(Flight("tuned", "tsppc", gains), spec,
                                       jax.random.fold_in(jax.random.fold_in(train_key, 7), 0), mm, None)
    scenarios = jax.vmap(lambda d: scenario_of_draw(d, spec))({k: jnp.asarray(v) for k, v in hard.items()})
    grad = gradient_fn(cfg, OBJECTIVES[cfg.objective], Margins())
    result = {"adversary": record, **directional(grad, from_gains(gains, Margins()), scenarios,
                                                 training_reference(cfg))}
    lines = ["# The tuning gradient on the adversary's draws", "",
             f"From `{args.gains}`, the `band_tolerance` objective on the {mm.hard} hardest draws of one gradient "
             f"adversary round ({record['adversary_lost_after_onset']} of them verified counterexamples): "
             f"L = {result['value']:.4f}, ‖g‖ = {result['gradient_norm']:.1f}. A step h down −g/‖g‖:", "",
             "| h | predicted L | actual L |", "|---|---|---|"]
    lines += [f"| {r['h']:g} | {r['predicted']:.4f} | {r['actual']:.4f} |" for r in result["steps"]]
    with result_folder(out) as tmp:
        write_json(tmp / "directional.json", {**result, "draws": {k: np.asarray(v).tolist() for k, v in hard.items()}})
        write_text_atomic(tmp / "report.md", with_provenance("\n".join(lines) + "\n", started))
        write_json(tmp / "config.json", started)
    print(f"wrote {args.out}/: report.md, directional.json, config.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
