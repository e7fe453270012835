"""A gradient-free baseline with the gradient run's budget: an antithetic evolution strategy.

OpenAI-ES (Salimans et al. 2017): per iteration, ``population`` perturbations ±σε of the raw
parameters (``tuning.params``: the static parts of (26) hold for every one of them), each scored
by the *same* objective (``tuning.objective.objective``) on the *same* training draws as the
gradient run's iteration, centred-rank fitness shaping, and the estimate
ĝ = Σ_j shaped_j ε_j / (population σ) fed to optax Adam (the gradient run's peak rate, clipping). The budget is the
gradient run's training wall time after its first iteration (which compiles); both runs report
rollouts and seconds spent, so the objective can be read against either.

Why not ``evosax``: version 0.3.2 (the one available) requires flax, which pulls about fifty
packages (orbax, tensorstore, Google Cloud Storage clients, grpc) into a project whose
dependencies are jax, optax, numpy and matplotlib; the strategy itself is the thirty lines below,
on top of optax.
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

from uasnn_jax import paper_gains

from .objective import ObjectiveWeights, objective
from .params import Margins, initial_raw, to_gains
from .train import TuneConfig, keys


@dataclasses.dataclass(frozen=True)
class ESConfig:
    population: int = 8  # perturbations per iteration (population / 2 antithetic pairs)
    sigma: float = 0.1  # perturbation scale in raw-parameter units (≈ 10 % of a gain)
    seed: int = 0


@functools.lru_cache(maxsize=4)
def _value_fn(weights, margins):
    gains_of = lambda raw: to_gains(raw, margins)
    return jax.jit(lambda raw, scenarios, reference: objective(raw, scenarios, reference, gains_of, weights)[0])


def centred_ranks(values):
    """Fitness shaping: ranks mapped linearly to [−½, ½] (lower objective → lower rank)."""
    ranks = np.empty(len(values))
    ranks[np.argsort(values)] = np.arange(len(values))
    return ranks / (len(values) - 1) - 0.5


def es_direction(score, flat, key, population, sigma):
    """The antithetic estimate ĝ = Σ_j shaped_j ε_j / (population σ) of the gradient of the loss smoothed at
    σ, from ``population`` perturbations ±σε of the flat parameters ``flat`` scored by ``score`` (a host
    float per flat vector) and shaped by ``centred_ranks``. Returns (ĝ, the scores)."""
    half = jax.random.normal(key, (population // 2, flat.size), flat.dtype)
    eps = jnp.concatenate([half, -half])
    scores = np.array([score(flat + sigma * e) for e in eps])
    return jnp.asarray(centred_ranks(scores)) @ eps / (population * sigma), scores


def es_train(cfg: TuneConfig, reference, budget_seconds, es: ESConfig = ESConfig(), weights=ObjectiveWeights(),
             margins=Margins(), log=print):
    """ES from the paper gains until ``budget_seconds`` of wall time are spent after its first
    (compiling) iteration; returns (raw params, history). ``reference``: the gradient run's
    normalisers."""
    if es.population < 2 or es.population % 2:
        raise ValueError(f"population: must be an even number ≥ 2, got {es.population}")
    raw = initial_raw(paper_gains(), margins)
    flat, unravel = ravel_pytree(raw)
    opt = optax.chain(optax.clip_by_global_norm(cfg.clip), optax.adam(cfg.learning_rate))
    state = opt.init(flat)
    value = _value_fn(weights, margins)
    train_key, _ = keys(cfg)
    noise_key = jax.random.PRNGKey(es.seed + 7919)
    history, t0, rollouts, it = [], time.perf_counter(), 0, 0
    clock = None  # seconds are counted from the end of the first (compiling) iteration, as for the gradient run
    while clock is None or time.perf_counter() - clock < budget_seconds:
        scenarios, _ = cfg.draw(jax.random.fold_in(train_key, 0 if cfg.fixed_batch else it), cfg.batch)
        centre = float(value(unravel(flat), scenarios, reference))  # the objective the gradient run logs
        grad, scores = es_direction(lambda x: float(value(unravel(x), scenarios, reference)), flat,
                                    jax.random.fold_in(noise_key, it), es.population, es.sigma)
        rollouts += (es.population + 1) * cfg.batch
        updates, state = opt.update(grad, state, flat)
        flat = flat + updates
        clock = time.perf_counter() if clock is None else clock
        history.append({"iteration": it, "loss": centre, "best_perturbed": float(np.min(scores)),
                        "rollouts": rollouts, "seconds": time.perf_counter() - clock,
                        "wall_seconds": time.perf_counter() - t0})
        log(f"[ES {it + 1}] objective {centre:.4f}  {rollouts} rollouts  "
            f"{history[-1]['seconds']:.0f}/{budget_seconds:.0f} s")
        it += 1
    return unravel(flat), history
