"""Min–max gains: tune TSPPC against the falsifier (docs/falsify.md, "Min–max gains").

    min_gains  E_random[loss] + E_adversary[loss]

The outer minimisation is ``uasnn tune``'s: its objective (``tuning.objective``), its gradient
(``tuning.train.gradient_fn``) and its parameterisation, so the static conditions of (26) hold by
construction (``tuning.params``). The inner maximisation is the falsifier's gradient search
(``studies.falsify.gradient_search``) against the gains of the moment. Rounds alternate:

1. the adversary searches against the current gains at the required margin ``margin``;
2. its hardest draws (every verified counterexample first, then the lowest robustness reached) join a
   pool of the last ``pool`` adversarial draws;
3. the tuner takes ``steps`` optimiser steps, each on ``batch`` fresh within-budget draws of the
   training key plus the whole pool.

The batch's shape never changes (the pool is padded by repetition until it is full), so the gradient
compiles once.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from uasnn_jax.sim import scenario_of_draw
from uasnn_jax.studies import Flight, gradient_search

from .objective import OBJECTIVES
from .params import Margins, from_gains, to_gains
from .train import TuneConfig, gradient_fn, keys, training_reference


@dataclasses.dataclass(frozen=True)
class MinimaxConfig:
    rounds: int = 4
    steps: int = 10  # tuner steps per round
    learning_rate: float = 0.02
    clip: float = 1.0
    margin: float = -0.1  # the adversary's required budget margin (where the frontier says losses exist)
    starts: int = 16  # the adversary's gradient starts per round
    iterations: int = 6  # the adversary's iterations per round
    hard: int = 4  # the adversary's draws a round adds to the pool
    pool: int = 8  # adversarial draws in every tuning batch

    def __post_init__(self):
        for name in ("rounds", "steps", "starts", "iterations", "hard", "pool"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be ≥ 1, got {getattr(self, name)}")
        if self.hard > self.pool:
            raise ValueError(f"hard: must be ≤ pool ({self.pool}), got {self.hard}")
        if self.hard > self.starts:
            raise ValueError(f"hard: must be ≤ starts ({self.starts}), got {self.hard}")
        for name in ("learning_rate", "clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")


def hardest(search: dict, n: int) -> dict:
    """The ``n`` hardest draws of a gradient search (host draw dict): its verified counterexamples
    first, then its final draws by increasing robustness."""
    final = {k: np.asarray(v) for k, v in search["final_draws"].items()}
    order = list(np.argsort(np.asarray(search["final_robustness"])))
    found = [c["draw"] for c in search["counterexamples"]]
    rows = [{k: np.asarray(v) for k, v in d.items()} for d in found[:n]]
    rows += [{k: v[i] for k, v in final.items()} for i in order[: n - len(rows)]]
    return {k: np.stack([r[k] for r in rows]) for k in final}


def _pooled(pool: list, size: int) -> dict:
    """The pool's last ``size`` draws, repeated from the oldest until there are ``size``."""
    rows = pool[-size:]
    rows = [rows[i % len(rows)] for i in range(size)]
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def _concat(a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y], axis=0), a, b)


def minimax_train(cfg: TuneConfig, mm: MinimaxConfig, start, margins=Margins(), weights=None, log=print):
    """Alternate the adversary and the tuner from the gains ``start`` (TSPPC ``Gains``); returns the
    raw parameters and the history (per round: the adversary's smallest robustness and counterexamples
    against the gains of that round, the tuner's losses)."""
    weights = OBJECTIVES[cfg.objective] if weights is None else weights
    spec = cfg.spec()
    train_key, _ = keys(cfg)
    adversary_key = jax.random.fold_in(train_key, 7)
    raw = jax.tree_util.tree_map(np.asarray, from_gains(start, margins))
    opt = optax.chain(optax.clip_by_global_norm(mm.clip), optax.adam(mm.learning_rate))
    state = opt.init(raw)
    reference = training_reference(cfg)
    grad = gradient_fn(cfg, weights, margins)
    build = jax.vmap(lambda p: scenario_of_draw(p, spec))
    pool, history, ratio, t0 = [], [], None, time.perf_counter()
    for rnd in range(mm.rounds):
        flight = Flight("minimax", "tsppc", to_gains(raw, margins))
        search = gradient_search(flight, spec, jax.random.fold_in(adversary_key, rnd), mm.starts, mm.iterations,
                                 mm.margin, cost_ratio=ratio, log=lambda *_: None)
        ratio = search["cost_ratio"]
        hard = hardest(search, mm.hard)
        pool += [{k: v[i] for k, v in hard.items()} for i in range(mm.hard)]
        adversarial = build({k: jnp.asarray(v) for k, v in _pooled(pool, mm.pool).items()})
        losses = []
        for step in range(mm.steps):
            fresh, _ = cfg.draw(jax.random.fold_in(train_key, 10_000 + rnd * mm.steps + step), cfg.batch)
            (value, _), g = grad(raw, _concat(fresh, adversarial), reference)
            updates, state = opt.update(g, state, raw)
            raw = jax.tree_util.tree_map(np.asarray, optax.apply_updates(raw, updates))
            losses.append(float(value))
        record = {"round": rnd, "adversary_min_robustness": min(h["min_robustness"] for h in search["history"]),
                  "adversary_counterexamples": len(search["counterexamples"]),
                  "loss_first": losses[0], "loss_last": losses[-1], "seconds": time.perf_counter() - t0}
        history.append(record)
        log(f"[round {rnd + 1}/{mm.rounds}] adversary: min R {record['adversary_min_robustness']:.4f}, "
            f"{record['adversary_counterexamples']} counterexamples; tuner loss {losses[0]:.4f} → {losses[-1]:.4f} "
            f"({record['seconds']:.0f} s)")
    return raw, history


def adversary_rates(flights, spec, margin, seeds, starts, iterations, first_seed, log=print):
    """The falsifier against each flight at the same budget (``run_falsification``: the gradient method
    and random search, ``seeds`` seeds from ``first_seed``, disjoint from the training rounds' keys):
    {label: its summary, the smallest robustness each gradient seed reached}."""
    from uasnn_jax.studies import run_falsification

    out, ratio = {}, None
    for f in flights:
        log(f"adversary against {f.label}: {seeds} seeds at margin ≥ {margin:+g}")
        r = run_falsification(f, spec, seeds, starts, iterations, margin, cost_ratio=ratio, first_seed=first_seed,
                              log=lambda *_: None)
        ratio = r["cost_ratio"]
        out[f.label] = {"summary": r["summary"], "budget_forward_equivalents": r["budget_forward_equivalents"],
                        "min_robustness": [min(h["min_robustness"] for h in g["history"]) for g in r["runs"]["gradient"]]}
    return out


def minimax_study(cfg: TuneConfig, mm: MinimaxConfig, out, tuned_path, eval_seeds=5, force=False, log=print):
    """Min–max gains from the tuned gains of ``tuned_path``, then the paper's, the tuned and the min–max
    gains against the same adversary budget (``adversary_rates``) and on ``cfg.heldout`` within-budget
    held-out draws (the Monte Carlo study, paired McNemar); writes ``out``."""
    from uasnn_jax import paper_gains
    from uasnn_jax.output import (load_gains, prepare_output, result_folder, run_metadata, save_gains, with_provenance,
                                  write_json, write_text_atomic)
    from uasnn_jax.studies import run_montecarlo, study_statistics

    from .report import heldout_seed
    from .train import write_history

    out = prepare_output(out, force=force)
    started = run_metadata("uasnn minimax", config=dataclasses.asdict(cfg), minimax=dataclasses.asdict(mm),
                           start=str(tuned_path), eval_seeds=eval_seeds)
    tuned, _ = load_gains(tuned_path)
    raw, history = minimax_train(cfg, mm, tuned, log=log)
    flights = [Flight("paper", "tsppc", paper_gains()), Flight("tuned", "tsppc", tuned),
               Flight("minimax", "tsppc", to_gains(raw))]
    rates = adversary_rates(flights, cfg.spec(), mm.margin, eval_seeds, mm.starts, mm.iterations,
                            first_seed=1000, log=log)
    log(f"held-out: {len(flights)} flights on {cfg.heldout} within-budget draws (seed {heldout_seed(cfg)})")
    mc = run_montecarlo(cfg.heldout, heldout_seed(cfg), cfg.spec(), flights, within_budget=True)
    stats = study_statistics(mc)
    result = {"history": history, "adversary": rates, "margin": mm.margin,
              "heldout": {"n": cfg.heldout, "seed": heldout_seed(cfg),
                          "success": {k: v["within_budget"]["success"] for k, v in stats["flights"].items()},
                          "paired": {k: v["within_budget"] for k, v in stats["paired"].items()}}}
    with result_folder(out) as tmp:
        save_gains(tmp / "minimax_gains.json", to_gains(raw), command="uasnn minimax", start=str(tuned_path))
        write_history(tmp / "history.csv", history)
        write_json(tmp / "minimax.json", result)
        write_text_atomic(tmp / "report.md", with_provenance(_markdown(result, mm, eval_seeds), started))
        write_json(tmp / "config.json", started)
    return result


def _markdown(r, mm: MinimaxConfig, eval_seeds) -> str:
    lines = ["# Min–max gains: TSPPC tuned against the falsifier", "",
             f"{mm.rounds} rounds; each: the gradient falsifier ({mm.starts} starts × {mm.iterations} iterations, "
             f"margin ≥ {mm.margin:+g}) against the gains of the moment, its {mm.hard} hardest draws into a pool of "
             f"{mm.pool}, then {mm.steps} tuner steps on fresh within-budget draws plus the pool. (26)'s static "
             "conditions hold by construction (tuning/params.py).", "",
             "## Rounds", "", "| round | adversary's min R | counterexamples | tuner loss (first → last) |",
             "|---|---|---|---|"]
    lines += [f"| {h['round'] + 1} | {h['adversary_min_robustness']:.4f} | {h['adversary_counterexamples']} | "
              f"{h['loss_first']:.4f} → {h['loss_last']:.4f} |" for h in r["history"]]
    budget = next(iter(r["adversary"].values()))["budget_forward_equivalents"]
    lines += ["", f"## The adversary at the same budget ({eval_seeds} new seeds × {budget:.0f} forward-equivalents "
                  f"per method, margin ≥ {r['margin']:+g})", "",
              "| gains | gradient: seeds falsified (95 % CI) | gradient counterexamples | random: seeds falsified | "
              "random counterexamples | gradient's min R per seed |", "|---|---|---|---|---|---|"]
    for label, a in r["adversary"].items():
        g, rnd = a["summary"]["gradient"], a["summary"]["random"]
        ci = lambda m: f"[{m['falsified_interval_95'][0]:.2f}, {m['falsified_interval_95'][1]:.2f}]"
        lines.append(f"| {label} | {g['falsified']}/{g['seeds']} {ci(g)} | {g['counterexamples']} | "
                     f"{rnd['falsified']}/{rnd['seeds']} | {rnd['counterexamples']} | "
                     f"{', '.join(f'{x:.4f}' for x in a['min_robustness'])} |")
    h = r["heldout"]
    lines += ["", f"## Held out: {h['n']} within-budget draws (seed {h['seed']})", "", "| gains | kept (95 % CI) |",
              "|---|---|"]
    for label, s in h["success"].items():
        lines.append(f"| {label} | {s['successes']}/{s['n']} [{s['interval_95'][0]:.4f}, {s['interval_95'][1]:.4f}] |")
    lines += ["", "| pair | both kept | only the first | only the second | neither | McNemar p |", "|---|---|---|---|---|---|"]
    lines += [f"| {k} | {p['both']} | {p['only_first']} | {p['only_second']} | {p['neither']} | {p['mcnemar_p']:.3g} |"
              for k, p in h["paired"].items()]
    return "\n".join(lines) + "\n"
