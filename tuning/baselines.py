"""Tuning a baseline law (PID, sliding mode, or any ``Controller``) with the objective, the training
draws, the normalisers and the optimiser that ``uasnn tune`` uses for TSPPC (docs/controllers.md).

Every parameter of such a law is positive (or non-negative), so it is trained on the log scale: the
law is ``exp`` of the raw parameters, positive by construction. The terms of the objective that are
TSPPC's own — the dynamic parts of (26), the steady-state stiffness of its observer — are 0 and the
rollout's own stiffness estimate, respectively (``objective``).
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .objective import OBJECTIVES, objective
from .train import TuneConfig, keys, make_optimizer, training_reference


def to_log(controller):
    """The raw (log-scale) parameters of a controller."""
    return jax.tree_util.tree_map(lambda g: np.log(np.asarray(g)), controller)


def from_log(raw):
    """The controller of raw (log-scale) parameters: every parameter exp(raw) > 0."""
    return jax.tree_util.tree_map(jnp.exp, raw)


@functools.lru_cache(maxsize=8)
def _gradient_fn(weights, checkpoint_every):
    def loss(raw, scenarios, reference):
        return objective(raw, scenarios, reference, from_log, weights, checkpoint_every=checkpoint_every)
    return jax.jit(jax.value_and_grad(loss, has_aux=True))


SEARCH_SETS = 64  # gain sets of the start's random search
SEARCH_DRAWS = 32  # training draws each is flown on
SEARCH_SPAN = 10.0  # each parameter log-uniform in [default / span, default × span], one value for all axes


def search_start(default, cfg: TuneConfig, sets=SEARCH_SETS, draws=SEARCH_DRAWS, span=SEARCH_SPAN, log=print):
    """The start of a baseline's gradient tuning: the best of ``sets`` gain sets drawn log-uniformly
    around ``default`` (one value per parameter, shared by the axes), by the share of ``draws`` training
    draws kept, ties by the mean envelope ratio. A law that keeps no draw gives the objective no
    gradient towards keeping one (its envelope barrier is saturated on every rollout), so the search
    finds the basin and the gradient refines it. Returns (the start, a record of the search)."""
    from uasnn_jax import Summary, run_rollouts

    train_key, _ = keys(cfg)
    scenarios, _ = cfg.draw(jax.random.fold_in(train_key, 2**31 - 2), draws)  # a key no training batch uses
    leaves, treedef = jax.tree_util.tree_flatten(default)
    rng = np.random.default_rng(cfg.seed)
    factors = np.exp(rng.uniform(-np.log(span), np.log(span), (sets - 1, len(leaves))))
    factors = np.concatenate([np.ones((1, len(leaves))), factors])  # the default is candidate 0
    candidates = [jax.tree_util.tree_unflatten(treedef, [leaf * f for leaf, f in zip(leaves, row)]) for row in factors]
    batch = jax.tree_util.tree_map(lambda x: jnp.concatenate([x] * sets), scenarios)
    gains = jax.tree_util.tree_map(lambda *g: jnp.repeat(jnp.stack(g), draws, axis=0), *candidates)
    t0 = time.perf_counter()
    s = Summary.of(run_rollouts(batch, gains))
    kept = s.success.reshape(sets, draws).mean(axis=1)
    ratio = np.asarray(s.metrics.max_ratio).reshape(sets, draws).mean(axis=1)
    best = int(np.lexsort((ratio, -kept))[0])
    record = {"sets": sets, "draws": draws, "span": span, "seconds": time.perf_counter() - t0,
              "kept_default": float(kept[0]), "kept_best": float(kept[best]), "best_factors": factors[best].tolist()}
    log(f"start search: {sets} sets × {draws} draws in {record['seconds']:.0f} s; kept {kept[0]:.2f} at the "
        f"default, {kept[best]:.2f} at the best")
    return candidates[best], record


def train_baseline(initial, cfg: TuneConfig, weights=None, log=print):
    """Optimise a baseline law from ``initial`` on the training draws of ``cfg`` (the batches
    ``uasnn tune`` trains TSPPC on, with the same normalisers); returns (the tuned law, history).
    Reverse mode through the discrete adjoint (chunks of ``cfg.remat_steps`` steps)."""
    if cfg.tune_envelope or cfg.mode != "reverse":
        raise ValueError("train_baseline: tunes a baseline's gains in reverse mode only (no --tune-envelope, "
                         f"mode 'reverse'), got tune_envelope={cfg.tune_envelope}, mode={cfg.mode!r}")
    weights = OBJECTIVES[cfg.objective] if weights is None else weights
    train_key, _ = keys(cfg)
    raw = to_log(initial)
    opt = make_optimizer(cfg)
    opt_state = opt.init(raw)
    reference = training_reference(cfg)
    grad = _gradient_fn(weights, cfg.remat_steps)
    history, t0 = [], time.perf_counter()
    for it in range(cfg.iterations):
        scenarios, _ = cfg.draw(jax.random.fold_in(train_key, 0 if cfg.fixed_batch else it), cfg.batch)
        (value, (terms, total, metrics)), g = grad(raw, scenarios, reference)
        updates, opt_state = opt.update(g, opt_state, raw)
        raw = jax.tree_util.tree_map(np.asarray, optax.apply_updates(raw, updates))
        history.append({"iteration": it, "loss": float(value), "mean_loss": float(jnp.mean(total)),
                        **{f"term_{k}": float(jnp.mean(v)) for k, v in terms.items()},
                        "max_ratio": float(jnp.max(metrics.max_ratio)), "grad_norm": float(optax.tree.norm(g)),
                        "seconds": time.perf_counter() - t0})
        log(f"[{it + 1}/{cfg.iterations}] loss {float(value):.4f}  max ratio {history[-1]['max_ratio']:.3f}  "
            f"{history[-1]['seconds']:.0f} s")
    return from_log(raw), history


def tune_baseline_study(law: str, cfg: TuneConfig, out, force=False, resolve=256, weights=None):
    """``uasnn tune --controller pid|smc``: search a start around the law's defaults (``search_start``),
    train from it, fly the default, searched and tuned gains on the held-out draws ``uasnn tune``
    evaluates TSPPC on (the same seed), and write
    ``out``/ (tuned_gains.json, history.csv, report.md, summary.json, heldout_metrics.npz, config.json)."""
    from uasnn_jax.control import pid_gains, smc_gains
    from uasnn_jax.output import (flight_arrays, prepare_output, result_folder, run_metadata, save_gains,
                                  with_provenance, write_json, write_npz_atomic, write_text_atomic)
    from uasnn_jax.studies import Flight, run_montecarlo, study_statistics

    from .report import heldout_seed
    from .train import write_history

    defaults = {"pid": pid_gains, "smc": smc_gains}
    if law not in defaults:
        raise ValueError(f"controller: a baseline is one of {sorted(defaults)}, got {law!r}")
    weights = OBJECTIVES[cfg.objective] if weights is None else weights
    out = prepare_output(out, force=force)
    started = run_metadata("uasnn tune", controller=law)
    t0 = time.perf_counter()
    start, search = search_start(defaults[law](), cfg)
    tuned, history = train_baseline(start, cfg, weights)
    train_s = time.perf_counter() - t0
    flights = [Flight(f"{law}_default", "tsppc", defaults[law]()), Flight(f"{law}_searched", "tsppc", start),
               Flight(f"{law}_tuned", "tsppc", tuned)]
    print(f"held-out: {len(flights)} flights on {cfg.heldout} draws (seed {heldout_seed(cfg)})", flush=True)
    mc = run_montecarlo(cfg.heldout, heldout_seed(cfg), cfg.spec(), flights, within_budget=cfg.within_budget,
                        resolve=resolve)
    stats = study_statistics(mc)
    result = {"controller": law, "config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
              "start_search": search, "train_wall_seconds": train_s, "train_seconds_after_first": history[-1]["seconds"] - history[0]["seconds"],
              "iterations": len(history), "final_training_objective": history[-1]["loss"],
              "heldout": {"seed": heldout_seed(cfg), "n": cfg.heldout, "montecarlo": stats}}
    with result_folder(out) as tmp:
        save_gains(tmp / "tuned_gains.json", tuned, None, command="uasnn tune", controller=law, seed=cfg.seed,
                   git_revision=started["git_revision"], config=result["config"], objective=cfg.objective,
                   train_wall_seconds=train_s, heldout_seed=heldout_seed(cfg))
        write_history(tmp / "history.csv", history)
        write_npz_atomic(tmp / "heldout_metrics.npz", **flight_arrays(mc))
        write_json(tmp / "summary.json", result)
        write_text_atomic(tmp / "report.md", with_provenance(_report(result, flights), started))
        write_json(tmp / "config.json", started | {"config": result["config"]})
    print(f"wrote {out}/: tuned_gains.json, history.csv, report.md, summary.json in {time.perf_counter() - t0:.0f} s")
    return result


def _report(result, flights) -> str:
    st, cfg = result["heldout"]["montecarlo"], result["config"]
    iv = lambda x: f"{x['rate']:.4f} [{x['interval_95'][0]:.4f}, {x['interval_95'][1]:.4f}]"
    lines = [f"# Tuning the {result['controller']} baseline", "",
             f"{result['iterations']} iterations × batch {cfg['batch']} of {cfg['duration']:g} s rollouts, objective "
             f"`{cfg['objective']}` (the one `uasnn tune` trains TSPPC with, on the same training draws of seed "
             f"{cfg['seed']}): {result['train_wall_seconds']:.0f} s in all, "
             f"{result['train_seconds_after_first']:.0f} s after the first (compiling) iteration.", "",
             f"Start: the best of {result['start_search']['sets']} gain sets (each parameter log-uniform within "
             f"×/÷ {result['start_search']['span']:g} of the default, one value for all axes) on "
             f"{result['start_search']['draws']} training draws: kept {result['start_search']['kept_best']:.2f} of them "
             f"(the default {result['start_search']['kept_default']:.2f}), {result['start_search']['seconds']:.0f} s "
             "(included in the time above).", "",
             f"Held-out: {result['heldout']['n']} draws (seed {result['heldout']['seed']}, the held-out set of "
             "`uasnn tune`).", "", "| flight | success (95 %) | lost after a fault's onset: caused by it |", "|---|---|---|"]
    for f in flights:
        wb = st["flights"][f.label]["within_budget"]
        lines.append(f"| {f.label} | {iv(st['flights'][f.label]['success'])} | {wb['lost_after_fault_onset']} |")
    lines += ["", "Paired (exact McNemar):", ""]
    for pair, d in st["paired"].items():
        p = d["all_draws"]
        lines.append(f"- {pair}: only first {p['only_first']}, only second {p['only_second']}, p = {p['mcnemar_p']:.3g}")
    return "\n".join(lines) + "\n"
