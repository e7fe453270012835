"""Min–max gains: tune TSPPC against the falsifier (docs/falsify.md, "Min–max gains").

    min_gains  E_random[loss] + E_adversary[loss]

The outer minimisation is over ``uasnn tune``'s parameterisation, so the static conditions of (26) hold
by construction (``tuning.params``), with Adam on one of two directions (``tuner``): ``"es"``, the
antithetic evolution strategy of ``tuning.es``, the gradient of the loss smoothed at ``sigma``; or
``"gradient"``, the objective's own gradient (``tuning.train.gradient_fn``). On the adversary's draws
the loss is rough at a scale far below an optimiser's step: the gradient is right at 10⁻⁴ in the raw
parameters and a step of 10⁻³ down it raises the loss (docs/falsify.md, "Min–max gains"), which is why
the smoothed direction is the default. The inner maximisation is one of the falsifier's methods against the
gains of the moment (``adversary``): ``"gradient"``, ``uasnn falsify``'s gradient method
(``studies.falsify.gradient_search``: floor draws moved down the budget margin, flown, their nearest
misses moved up R̃), the method that finds the most counterexamples per forward-equivalent
(results/falsify_descent); or ``"random-floor"``, the sampler's faulty draws screened for the lowest
budget margin ≥ m (``studies.falsify.floor_draws``) and flown. The tuner's objective is by default
``"band_tolerance"`` (``tuning.objective``): its after-onset barrier is on the distance to the nearer
bound of the band, the falsifier's robustness R, so the minimisation and the maximisation are over the
same quantity (the ``"fault_tolerance"`` barrier, on |e|/ρ, cannot see the bound z = 0 that a third of
the counterexamples cross). Rounds alternate:

1. the adversary searches against the current gains at the required margin ``margin``;
2. its hardest draws (lowest robustness R, every loss first) join the adversarial draws, of which the
   last ``adversarial`` enter every tuning batch;
3. the tuner takes ``steps`` optimiser steps, each on ``batch`` fresh within-budget draws of the
   training key plus those adversarial draws.

The batch's shape never changes (the adversarial draws are repeated until there are enough), so the
tuner's program compiles once. The gains are then judged by the same adversary at the same budget on new
draws (``adversary_rates``: every gain set flies the same screened draws, so their counterexamples are
paired draw by draw) and on held-out random draws.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from uasnn_jax.sim import scenario_of_draw
from uasnn_jax.studies import Flight, first_onset, floor_draws, flown_verdicts, fly_draws, gradient_search

from .es import es_direction
from .objective import OBJECTIVES, objective
from .params import Margins, from_gains, to_gains
from .train import TuneConfig, gradient_fn, keys, training_reference

ADVERSARIES = ("random-floor", "gradient")
TUNERS = ("es", "gradient")
# the evaluation's draws per seed: the forward-equivalents per seed of results/falsify_floor (16 starts × 8
# iterations × its measured gradient cost ratio), so that the paper's gains there and here meet the same draws
EVAL_BUDGET = 782
OBJECTIVE = "band_tolerance"  # the tuner's objective unless told: the adversary's robustness (module docstring)
EVAL_KEY = 3  # the evaluation seed's fold, ``run_falsification``'s for random-floor (the same draws)


@dataclasses.dataclass(frozen=True)
class MinimaxConfig:
    rounds: int = 8
    steps: int = 10  # tuner steps per round
    tuner: str = "es"  # one of TUNERS: the direction of a tuner step (module docstring)
    population: int = 8  # es: antithetic perturbations per step
    sigma: float = 0.1  # es: perturbation scale in raw-parameter units, the scale the loss is smoothed at
    learning_rate: float = 0.02
    clip: float = 1.0
    adversary: str = "gradient"  # one of ADVERSARIES
    margin: float = 0.0  # the adversary's required budget margin
    pool: int = 16  # the floor screening: the lowest-margin draws of pool × as many faulty draws
    draws: int = 256  # random-floor: screened draws flown per round
    starts: int = 256  # gradient: starts per round, each moved down the margin and flown
    descent: int = 3  # gradient: line searches down the margin per start
    refine: int = 16  # gradient: nearest misses moved up R̃
    iterations: int = 4  # gradient: ascent iterations per round
    hard: int = 4  # the adversary's draws a round adds
    adversarial: int = 8  # adversarial draws in every tuning batch (the last ones added)

    def __post_init__(self):
        if self.adversary not in ADVERSARIES:
            raise ValueError(f"adversary: must be one of {', '.join(ADVERSARIES)}, got {self.adversary!r}")
        if self.tuner not in TUNERS:
            raise ValueError(f"tuner: must be one of {', '.join(TUNERS)}, got {self.tuner!r}")
        if self.population < 2 or self.population % 2:
            raise ValueError(f"population: must be an even number ≥ 2, got {self.population}")
        for name in ("rounds", "steps", "pool", "draws", "starts", "descent", "refine", "iterations", "hard",
                     "adversarial"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be ≥ 1, got {getattr(self, name)}")
        if self.hard > self.adversarial:
            raise ValueError(f"hard: must be ≤ adversarial ({self.adversarial}), got {self.hard}")
        searched = self.draws if self.adversary == "random-floor" else self.refine
        if self.hard > searched:
            raise ValueError(f"hard: must be ≤ the adversary's {'draws' if self.adversary == 'random-floor' else 'refine'}"
                             f" ({searched}), got {self.hard}")
        if self.refine > self.starts:
            raise ValueError(f"refine: must be ≤ starts ({self.starts}), got {self.refine}")
        for name in ("learning_rate", "clip", "sigma"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")


def hardest(search: dict, n: int) -> dict:
    """The ``n`` hardest draws of a gradient search (host draw dict): its verified counterexamples
    first, then its ascent's final draws by increasing robustness."""
    final = {k: np.asarray(v) for k, v in search["final_draws"].items()}
    order = list(np.argsort(np.asarray(search["final_robustness"])))
    found = [c["draw"] for c in search["counterexamples"]]
    rows = [{k: np.asarray(v) for k, v in d.items()} for d in found[:n]]
    rows += [{k: v[i] for k, v in final.items()} for i in order[: n - len(rows)]]
    return {k: np.stack([r[k] for r in rows]) for k in final}


def floor_round(flight: Flight, spec, key, mm: MinimaxConfig) -> dict:
    """One random-floor adversary round: ``mm.draws`` screened draws (``floor_draws``) flown by
    ``flight``; returns the ``mm.hard`` of lowest robustness among those whose fault began (the ones
    lost after the onset first: their R ≤ the envelope's), the smallest R and how many were lost after
    the onset (not verified: the round only chooses training draws)."""
    params, _, _, _ = floor_draws(key, mm.draws, spec, mm.margin, mm.pool)
    s = fly_draws(flight, spec, params)
    onset = first_onset(params)
    lost, robustness = flown_verdicts(s, onset, spec.duration)
    order = np.lexsort((robustness, ~lost))[: mm.hard]  # lost first, then by R
    return {"hard": {k: np.asarray(v)[order] for k, v in params.items()}, "min_robustness": float(np.min(robustness)),
            "lost_after_onset": int(lost.sum())}


def _adversary_round(flight: Flight, spec, key, mm: MinimaxConfig, ratio):
    """(the round's hardest draws, its record, the gradient's cost ratio) for ``mm.adversary``."""
    if mm.adversary == "random-floor":
        r = floor_round(flight, spec, key, mm)
        return r["hard"], {"adversary_min_robustness": r["min_robustness"],
                           "adversary_lost_after_onset": r["lost_after_onset"]}, ratio
    search = gradient_search(flight, spec, key, mm.starts, mm.descent, mm.refine, mm.iterations, mm.margin,
                             pool=mm.pool, cost_ratio=ratio, log=lambda *_: None)
    return hardest(search, mm.hard), {"adversary_min_robustness": min(h["min_robustness"] for h in search["history"]),
                                      "adversary_lost_after_onset": len(search["counterexamples"])}, search["cost_ratio"]


def _tuner_step(cfg: TuneConfig, mm: MinimaxConfig, weights, margins):
    """``f(raw, scenarios, reference, key) -> (value, terms, direction)``: the objective on the batch, its
    terms, and the direction Adam takes — its gradient (``"gradient"``), or the antithetic evolution
    strategy's estimate of the gradient of the loss smoothed at ``mm.sigma`` (``"es"``, ``tuning.es``'s
    estimator: ``mm.population`` perturbations, centred ranks)."""
    if mm.tuner == "gradient":
        grad = gradient_fn(cfg, weights, margins)

        def gradient_step(raw, scenarios, reference, key):
            (value, (terms, _, _)), g = grad(raw, scenarios, reference)
            return value, terms, g
        return gradient_step
    value_fn = _value_and_terms(weights, margins)

    def es_step(raw, scenarios, reference, key):
        flat, unravel = ravel_pytree(raw)
        value, terms = value_fn(raw, scenarios, reference)
        direction, _ = es_direction(lambda x: float(value_fn(unravel(x), scenarios, reference)[0]), flat, key,
                                    mm.population, mm.sigma)
        return value, terms, unravel(direction)
    return es_step


@functools.lru_cache(maxsize=4)
def _value_and_terms(weights, margins):
    """The objective and its per-scenario terms, forward only (compiled once per weights and margins)."""
    gains_of = lambda raw: to_gains(raw, margins)

    def value(raw, scenarios, reference):
        v, (terms, _, _) = objective(raw, scenarios, reference, gains_of, weights)
        return v, terms
    return jax.jit(value)


def _weighted_terms(terms: dict, weights, fresh: int) -> dict:
    """The objective's weighted terms (``scenario_losses``), each averaged over the batch's adversarial
    rows (those after the first ``fresh``): what the tuner's loss on the adversary's draws is made of."""
    return {k: float(getattr(weights, k) * np.mean(np.asarray(v)[fresh:])) for k, v in terms.items()
            if getattr(weights, k) != 0.0}


def _repeated(rows: list, size: int) -> dict:
    """The last ``size`` rows, repeated from the oldest until there are ``size``."""
    rows = rows[-size:]
    rows = [rows[i % len(rows)] for i in range(size)]
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}


def _concat(a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y], axis=0), a, b)


def minimax_train(cfg: TuneConfig, mm: MinimaxConfig, start, margins=Margins(), weights=None, log=print):
    """Alternate the adversary and the tuner from the gains ``start`` (TSPPC ``Gains``); returns the
    raw parameters and the history (per round: the adversary's smallest robustness and its losses
    against the gains of that round, the tuner's losses)."""
    weights = OBJECTIVES[cfg.objective] if weights is None else weights
    spec = cfg.spec()
    train_key, _ = keys(cfg)
    adversary_key, noise_key = jax.random.fold_in(train_key, 7), jax.random.fold_in(train_key, 8)
    raw = jax.tree_util.tree_map(np.asarray, from_gains(start, margins))
    opt = optax.chain(optax.clip_by_global_norm(mm.clip), optax.adam(mm.learning_rate))
    state = opt.init(raw)
    reference = training_reference(cfg)
    step = _tuner_step(cfg, mm, weights, margins)
    build = jax.vmap(lambda p: scenario_of_draw(p, spec))
    found, history, ratio, t0 = [], [], None, time.perf_counter()
    for rnd in range(mm.rounds):
        flight = Flight("minimax", "tsppc", to_gains(raw, margins))
        hard, record, ratio = _adversary_round(flight, spec, jax.random.fold_in(adversary_key, rnd), mm, ratio)
        found += [{k: v[i] for k, v in hard.items()} for i in range(mm.hard)]
        adversarial = build({k: jnp.asarray(v) for k, v in _repeated(found, mm.adversarial).items()})
        losses, parts = [], []
        for step_index in range(mm.steps):
            fresh, _ = cfg.draw(jax.random.fold_in(train_key, 10_000 + rnd * mm.steps + step_index), cfg.batch)
            value, terms, g = step(raw, _concat(fresh, adversarial), reference,
                                   jax.random.fold_in(noise_key, rnd * mm.steps + step_index))
            updates, state = opt.update(g, state, raw)
            raw = jax.tree_util.tree_map(np.asarray, optax.apply_updates(raw, updates))
            losses.append(float(value))
            parts.append(_weighted_terms(terms, weights, cfg.batch))
        record = {"round": rnd, **record, "loss_first": losses[0], "loss_last": losses[-1],
                  **{f"adversarial_{k}_{when}": parts[i][k] for when, i in (("first", 0), ("last", -1))
                     for k in parts[i]},
                  "seconds": time.perf_counter() - t0}
        history.append(record)
        log(f"[round {rnd + 1}/{mm.rounds}] adversary: min R {record['adversary_min_robustness']:.4f}, "
            f"{record['adversary_lost_after_onset']} lost after onset; tuner loss {losses[0]:.4f} → {losses[-1]:.4f} "
            f"({record['seconds']:.0f} s); on the adversarial draws, first → last step: "
            + ", ".join(f"{k} {parts[0][k]:.3g} → {parts[-1][k]:.3g}" for k in parts[0]))
    return raw, history


def adversary_rates(flights, spec, margin, pool, seeds, budget=EVAL_BUDGET, first_seed=0, log=print):
    """Random-floor search against every flight on the same draws (``random_search_paired``): ``seeds``
    seeds of ``budget`` screened draws each, seed s from ``fold_in(PRNGKey(s), EVAL_KEY)`` (keys disjoint
    from the training rounds'). Returns per label the summary over seeds (``summarise``: seeds
    falsified with its interval, counterexamples, distinct ones), the counterexamples per draw with
    their Wilson interval, and every pair's McNemar table on the draws (a draw "kept" where it is not a
    verified counterexample)."""
    from uasnn_jax.analysis import paired, rate
    from uasnn_jax.studies import random_search_paired, summarise

    labels = [f.label for f in flights]
    runs, falsified, screening = {k: [] for k in labels}, {k: [] for k in labels}, 0.0
    for seed in range(first_seed, first_seed + seeds):
        key = jax.random.fold_in(jax.random.PRNGKey(seed), EVAL_KEY)
        r = random_search_paired(flights, spec, key, budget, margin, pool, log=lambda *_: None)
        for k in labels:
            runs[k].append(r["runs"][k])
            falsified[k].append(r["falsified"][k])
        screening += r["runs"][labels[0]]["screening_seconds"]
        log(f"adversary seed {seed}: " + ", ".join(f"{k} {len(r['runs'][k]['counterexamples'])}" for k in labels))
    summary = summarise(runs, budget)
    hit = {k: np.concatenate(v) for k, v in falsified.items()}
    for k in labels:
        summary[k]["per_draw"] = rate(hit[k])
    pairs = {f"{a} vs {b}": paired(~hit[a], ~hit[b]) for i, a in enumerate(labels) for b in labels[i + 1:]}
    return {"method": "random-floor", "margin": margin, "pool": pool, "seeds": seeds, "first_seed": first_seed,
            "budget_per_seed": budget, "screening_seconds": screening, "summary": summary, "pairs": pairs,
            "counterexamples": {k: [c for run in runs[k] for c in run["counterexamples"]] for k in labels}}


def judge(flights, cfg: TuneConfig, margin, pool, seeds, budget=EVAL_BUDGET, first_seed=0, log=print):
    """Gain sets (``flights``) judged side by side: by the random-floor adversary on the same draws
    (``adversary_rates``, seeds ``first_seed`` … ``first_seed + seeds − 1``) and on ``cfg.heldout``
    within-budget held-out draws (the Monte Carlo study, paired McNemar)."""
    from uasnn_jax.studies import run_montecarlo, study_statistics

    from .report import heldout_seed

    log(f"adversary: random-floor against {len(flights)} gain sets, {seeds} seeds × {budget} draws")
    rates = adversary_rates(flights, cfg.spec(), margin, pool, seeds, budget, first_seed=first_seed, log=log)
    log(f"held-out: {len(flights)} flights on {cfg.heldout} within-budget draws (seed {heldout_seed(cfg)})")
    stats = study_statistics(run_montecarlo(cfg.heldout, heldout_seed(cfg), cfg.spec(), flights, within_budget=True))
    return {"adversary": rates,
            "heldout": {"n": cfg.heldout, "seed": heldout_seed(cfg),
                        "success": {k: v["within_budget"]["success"] for k, v in stats["flights"].items()},
                        "paired": {k: v["within_budget"] for k, v in stats["paired"].items()}}}


def minimax_study(cfg: TuneConfig, mm: MinimaxConfig, out, tuned_path, eval_seeds=10, eval_budget=EVAL_BUDGET,
                  force=False, log=print):
    """Min–max gains from the tuned gains of ``tuned_path``, then the paper's, the tuned and the min–max
    gains against the same adversary on the same draws (``adversary_rates``, seeds 0 … eval_seeds − 1)
    and on ``cfg.heldout`` within-budget held-out draws (the Monte Carlo study, paired McNemar); writes
    ``out``."""
    from uasnn_jax import paper_gains
    from uasnn_jax.output import (load_gains, prepare_output, result_folder, run_metadata, save_gains, with_provenance,
                                  write_json, write_text_atomic)

    from .train import write_history

    out = prepare_output(out, force=force)
    started = run_metadata("uasnn minimax", config=dataclasses.asdict(cfg), minimax=dataclasses.asdict(mm),
                           start=str(tuned_path), eval_seeds=eval_seeds, eval_budget=eval_budget)
    tuned, _ = load_gains(tuned_path)
    raw, history = minimax_train(cfg, mm, tuned, log=log)
    flights = [Flight("paper", "tsppc", paper_gains()), Flight("tuned", "tsppc", tuned),
               Flight("minimax", "tsppc", to_gains(raw))]
    result = {"history": history, "margin": mm.margin, "objective": cfg.objective,
              **judge(flights, cfg, mm.margin, mm.pool, eval_seeds, eval_budget, log=log)}
    with result_folder(out) as tmp:
        save_gains(tmp / "minimax_gains.json", to_gains(raw), command="uasnn minimax", start=str(tuned_path))
        write_history(tmp / "history.csv", history)
        write_json(tmp / "minimax.json", result)
        write_text_atomic(tmp / "report.md", with_provenance(_markdown(result, mm), started))
        write_json(tmp / "config.json", started)
    return result


def _adversary_line(mm: MinimaxConfig) -> str:
    if mm.adversary == "random-floor":
        return (f"the random-floor adversary ({mm.draws} draws, the lowest-margin of {mm.pool}× as many faulty draws "
                f"with margin ≥ {mm.margin:+g})")
    return (f"the gradient adversary ({mm.starts} floor draws of pool {mm.pool} moved {mm.descent} times down the "
            f"margin and flown, their {mm.refine} nearest misses × {mm.iterations} ascent iterations, margin ≥ "
            f"{mm.margin:+g})")


def _tuner_line(mm: MinimaxConfig) -> str:
    if mm.tuner == "es":
        return (f"Adam {mm.learning_rate:g} on the evolution strategy's estimate, {mm.population} antithetic "
                f"perturbations of σ = {mm.sigma:g}")
    return f"Adam {mm.learning_rate:g} on the objective's gradient"


def _markdown(r, mm: MinimaxConfig) -> str:
    lines = ["# Min–max gains: TSPPC tuned against the falsifier", "",
             f"{mm.rounds} rounds; each: {_adversary_line(mm)} against the gains of the moment, its {mm.hard} hardest "
             f"draws added to the adversarial draws, then {mm.steps} tuner steps ({_tuner_line(mm)}) on fresh "
             "within-budget draws plus the "
             f"last {mm.adversarial} adversarial draws, on the objective `{r['objective']}`. (26)'s static conditions "
             "hold by construction (tuning/params.py).",
             "", "## Rounds", "",
             f"| round | adversary's min R | lost after the onset ({'not verified' if mm.adversary == 'random-floor' else 'verified'}) "
             "| tuner loss (first → last) |",
             "|---|---|---|---|"]
    lines += [f"| {h['round'] + 1} | {h['adversary_min_robustness']:.4f} | {h['adversary_lost_after_onset']} | "
              f"{h['loss_first']:.4f} → {h['loss_last']:.4f} |" for h in r["history"]]
    return "\n".join(lines + [""] + comparison_lines(r)) + "\n"


def comparison_lines(r) -> list:
    """The report's tables of gain sets judged by the adversary on the same draws (``r["adversary"]``,
    ``adversary_rates``) and on held-out draws (``r["heldout"]``)."""
    a = r["adversary"]
    seeds = f"seeds {a['first_seed']}–{a['first_seed'] + a['seeds'] - 1}" if a.get("first_seed") else f"{a['seeds']} seeds"
    lines = [f"## The adversary on the same draws ({seeds} × {a['budget_per_seed']} draws, "
             f"margin ≥ {a['margin']:+g})", "",
             f"Random-floor search (the lowest-margin 1/{a['pool']} of the sampler's faulty draws within the margin; "
             "every gain set flies the same draws, seed s from `fold_in(PRNGKey(s), 3)`, the draws of "
             "`uasnn falsify`'s random-floor at the same seed and budget); every counterexample verified (LP margin, "
             "fault-free twin kept, verdict at dt/5).", "",
             "| gains | seeds falsified (95 % CI) | counterexamples | distinct | per draw (95 % CI) |",
             "|---|---|---|---|---|"]
    for label, m in a["summary"].items():
        lo, hi = m["falsified_interval_95"]
        d = m["per_draw"]
        lines.append(f"| {label} | {m['falsified']}/{m['seeds']} [{lo:.2f}, {hi:.2f}] | {m['counterexamples']} | "
                     f"{m['distinct']} | {d['rate']:.4f} [{d['interval_95'][0]:.4f}, {d['interval_95'][1]:.4f}] |")
    lines += ["", "Paired on the draws (\"kept\": not a verified counterexample):", "",
              "| pair | both kept | only the first | only the second | neither | McNemar p |", "|---|---|---|---|---|---|"]
    lines += [f"| {k} | {p['both']} | {p['only_first']} | {p['only_second']} | {p['neither']} | {p['mcnemar_p']:.3g} |"
              for k, p in a["pairs"].items()]
    h = r["heldout"]
    lines += ["", f"## Held out: {h['n']} within-budget draws (seed {h['seed']})", "", "| gains | kept (95 % CI) |",
              "|---|---|"]
    for label, s in h["success"].items():
        lines.append(f"| {label} | {s['successes']}/{s['n']} [{s['interval_95'][0]:.4f}, {s['interval_95'][1]:.4f}] |")
    lines += ["", "| pair | both kept | only the first | only the second | neither | McNemar p |", "|---|---|---|---|---|---|"]
    lines += [f"| {k} | {p['both']} | {p['only_first']} | {p['only_second']} | {p['neither']} | {p['mcnemar_p']:.3g} |"
              for k, p in h["paired"].items()]
    return lines
