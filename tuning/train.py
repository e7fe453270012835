"""The training loop: optax Adam with clipping and a schedule, checkpoints, resume, evaluation."""

from __future__ import annotations

import csv
import functools
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from uasnn_jax import SamplerSpec, paper_gains, sample_scenarios

from .objective import ObjectiveWeights, batch_metrics, objective, reference_values, with_envelope
from .params import Margins, RawParams, initial_raw, to_gains


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    iterations: int = 200
    batch: int = 32
    heldout: int = 256
    seed: int = 0
    learning_rate: float = 0.05
    clip: float = 1.0  # global-norm gradient clipping
    duration: float = 100.0
    checkpoint_every: int = 100  # steps per rematerialised chunk in reverse mode
    mode: str = "reverse"  # or "forward" (jacfwd, 36 directions)
    tune_envelope: bool = False  # also train k and t_f of (5)
    save_every: int = 10  # iterations between checkpoints
    current_amplitude: tuple = (0.0, 0.6)  # training/held-out currents (feasible range)
    initial_error: tuple = (0.3, 0.85)  # |e(0)|/ρ₀: clear of the band's edge, where r (and stiffness) explodes
    fixed_batch: bool = False  # True: the same training batch every iteration

    def __post_init__(self):
        if self.mode not in ("reverse", "forward"):
            raise ValueError(f"mode: unknown value {self.mode!r}; choose 'reverse' or 'forward'")
        for name in ("iterations", "batch", "heldout", "checkpoint_every", "save_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be ≥ 1, got {getattr(self, name)}")
        if not self.learning_rate > 0 or not self.clip > 0 or not self.duration > 0:
            raise ValueError("learning_rate, clip and duration must be > 0")

    def spec(self) -> SamplerSpec:
        return SamplerSpec(duration=self.duration, current_amplitude=self.current_amplitude,
                           initial_error=self.initial_error)


def keys(cfg: TuneConfig):
    """Disjoint keys: training batches fold in the iteration; the held-out set has its own."""
    root = jax.random.PRNGKey(cfg.seed)
    return jax.random.fold_in(root, 0), jax.random.fold_in(root, 1)


def make_optimizer(cfg: TuneConfig):
    warmup = max(1, cfg.iterations // 20)
    schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.learning_rate, warmup,
                                                  max(cfg.iterations, warmup + 1), cfg.learning_rate * 0.05)
    return optax.chain(optax.clip_by_global_norm(cfg.clip), optax.adam(schedule))


def gradient_fn(cfg: TuneConfig, weights, margins):
    """jit-compiled ``f(raw, scenarios, reference) -> ((value, aux), gradient)`` of the objective.
    Cached on what changes the program (mode, remat chunk, weights, margins): a resume, a test
    and a notebook with the same settings share one compilation; the reference normalisers
    are an argument, not a constant."""
    return _gradient_fn(cfg.mode, cfg.checkpoint_every, weights, margins)


@functools.lru_cache(maxsize=8)
def _gradient_fn(mode, checkpoint_every, weights, margins):
    gains_of = lambda raw: to_gains(raw, margins)

    def loss(raw, scenarios, reference):
        return objective(raw, scenarios, reference, gains_of, weights,
                         checkpoint_every=checkpoint_every if mode == "reverse" else None)

    if mode == "reverse":
        return jax.jit(jax.value_and_grad(loss, has_aux=True))

    # forward mode: 36 jvp directions; the value comes with the aux of the same pass
    def forward_value_and_grad(raw, scenarios, reference):
        def with_value(r):
            value, aux = loss(r, scenarios, reference)
            return value, (value, aux)
        grads, (value, aux) = jax.jacfwd(with_value, has_aux=True)(raw)
        return (value, aux), grads
    return jax.jit(forward_value_and_grad)


def _save_checkpoint(path, it, raw, opt_state, history):
    leaves = jax.tree_util.tree_leaves((raw, opt_state))
    np.savez(path / "checkpoint.npz", *[np.asarray(x) for x in leaves])
    (path / "checkpoint.json").write_text(json.dumps({"iteration": it, "history": history}))


def _load_checkpoint(path, raw, opt_state):
    meta = json.loads((path / "checkpoint.json").read_text())
    data = np.load(path / "checkpoint.npz")
    leaves = [jnp.asarray(data[f"arr_{i}"]) for i in range(len(data.files))]
    treedef = jax.tree_util.tree_structure((raw, opt_state))
    raw, opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
    return meta["iteration"], raw, opt_state, meta["history"]


def train(cfg: TuneConfig, out, *, weights=ObjectiveWeights(), margins=Margins(), resume=False,
          stop_after=None, log=print):
    """Optimise the gains; returns (raw params, history). ``stop_after`` interrupts (for tests)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    train_key, _ = keys(cfg)
    spec = cfg.spec()
    start_gains = paper_gains()
    envelope = None
    if cfg.tune_envelope:
        env = sample_scenarios(train_key, 1, spec)[0].envelope
        envelope = (env.k[0], env.tf[0])
    raw = initial_raw(start_gains, margins, envelope)
    opt = make_optimizer(cfg)
    opt_state = opt.init(raw)
    ref_batch, _ = sample_scenarios(jax.random.fold_in(train_key, 2**31 - 1), cfg.batch, spec)
    ref_metrics = batch_metrics(ref_batch, start_gains)
    reference = {k: float(jnp.mean(v)) for k, v in reference_values(ref_metrics).items()}
    grad = gradient_fn(cfg, weights, margins)
    sample = jax.jit(sample_scenarios, static_argnums=(1, 2))
    history, first = [], 0
    if resume and (out / "checkpoint.json").exists():
        first, raw, opt_state, history = _load_checkpoint(out, raw, opt_state)
        log(f"resumed at iteration {first}")
    t0 = time.perf_counter()
    for it in range(first, cfg.iterations):
        scenarios, _ = sample(jax.random.fold_in(train_key, 0 if cfg.fixed_batch else it), cfg.batch, spec)
        (value, (terms, total, metrics)), g = grad(raw, scenarios, reference)
        updates, opt_state = opt.update(g, opt_state, raw)
        record = {
            "iteration": it, "loss": float(value), "mean_loss": float(jnp.mean(total)),
            **{f"term_{k}": float(jnp.mean(v)) for k, v in terms.items()},
            "kappa1_min": float(jnp.min(metrics.kappa1_min)), "kappa2_min": float(jnp.min(metrics.kappa2_min)),
            "kappa3": float(metrics.kappa3[0]), "stiffness_max": float(jnp.max(metrics.stiffness)),
            "max_ratio": float(jnp.max(metrics.max_ratio)),
            "grad_norm": float(optax.tree.norm(g)), "seconds": time.perf_counter() - t0,
        }
        raw = optax.apply_updates(raw, updates)
        history.append(record)
        done = it + 1 - first
        eta = (time.perf_counter() - t0) / done * (cfg.iterations - it - 1)
        margin = min(record["kappa1_min"], record["kappa2_min"], record["kappa3"])
        log(f"[{it + 1}/{cfg.iterations}] loss {record['loss']:.4f}  min κ {margin:.4f}  "
            f"stiffness {record['stiffness_max']:.2f}  ETA {eta:.0f} s")
        if (it + 1) % cfg.save_every == 0 or it + 1 == cfg.iterations:
            _save_checkpoint(out, it + 1, raw, opt_state, history)
        if stop_after is not None and it + 1 >= stop_after:
            break
    return raw, history


def write_history(path, history):
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)


def evaluate_scenarios(cfg: TuneConfig, raw: RawParams | None = None):
    """The held-out scenarios (``cfg.heldout`` of them, from the held-out key) and their parameters;
    with a trained envelope, the tuned k and t_f are applied."""
    _, held_key = keys(cfg)
    scenarios, params = sample_scenarios(held_key, cfg.heldout, cfg.spec())
    if raw is not None and raw.log_k is not None:
        scenarios = with_envelope(scenarios, raw)
    return scenarios, params
