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
from uasnn_jax.analysis import sample_feasible
from uasnn_jax.sim import SPEC_PRESETS
from uasnn_jax.output import jsonable, write_json, write_npz_atomic

from .objective import OBJECTIVES, batch_metrics, objective, reference_values
from .params import Margins, initial_raw, to_gains


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    iterations: int = 200
    batch: int = 32
    heldout: int = 4096  # held-out draws (within the budget when within_budget)
    seed: int = 0
    learning_rate: float = 0.05
    clip: float = 1.0  # global-norm gradient clipping
    duration: float = 100.0
    checkpoint_every: int = 10  # at most this many steps per chunk (rematerialised in reverse mode when the saved steps would pass 1 GiB)
    mode: str = "reverse"  # or "forward" (jacfwd, 36 directions)
    tune_envelope: bool = False  # also train k and t_f of (5)
    save_every: int = 10  # iterations between checkpoints
    objective: str = "fault_tolerance"  # the weights of ``OBJECTIVES`` ("tracking": the earlier objective)
    spec_preset: str = "fault_tolerance"  # the sampler's ranges (``SPEC_PRESETS``)
    within_budget: bool = True  # train and evaluate on draws within the thrust budget only (margin ≥ 0)
    current_amplitude: tuple | None = None  # overrides of the preset's ranges (None: the preset's)
    initial_error: tuple | None = None
    fixed_batch: bool = False  # True: the same training batch every iteration

    def __post_init__(self):
        if self.mode not in ("reverse", "forward"):
            raise ValueError(f"mode: unknown value {self.mode!r}; choose 'reverse' or 'forward'")
        for name in ("iterations", "batch", "heldout", "checkpoint_every", "save_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be ≥ 1, got {getattr(self, name)}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective: unknown value {self.objective!r}; choose one of {sorted(OBJECTIVES)}")
        if self.spec_preset not in SPEC_PRESETS:
            raise ValueError(f"spec_preset: unknown value {self.spec_preset!r}; choose one of {sorted(SPEC_PRESETS)}")
        for name in ("learning_rate", "clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)!r}")
        self.spec()  # the horizon is a whole number of steps, the ranges are valid

    @property
    def remat_steps(self) -> int:
        """Steps per rematerialised chunk: the largest divisor of the horizon's step count that is at
        most ``checkpoint_every`` (the chunk must divide the horizon)."""
        n = self.spec().n_steps
        return max(k for k in range(1, min(self.checkpoint_every, n) + 1) if n % k == 0)

    def spec(self) -> SamplerSpec:
        overrides = {k: tuple(v) for k, v in (("current_amplitude", self.current_amplitude),
                                              ("initial_error", self.initial_error)) if v is not None}
        return dataclasses.replace(SPEC_PRESETS[self.spec_preset], duration=self.duration, **overrides)

    def draw(self, key, n):
        """n scenarios of the spec from ``key`` (within the budget when ``within_budget``) and their draws."""
        if self.within_budget:
            return sample_feasible(key, n, self.spec())
        return _sample(key, n, self.spec())


_sample = jax.jit(sample_scenarios, static_argnums=(1, 2))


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
    return _gradient_fn(cfg.mode, cfg.remat_steps, weights, margins)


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


CHECKPOINT_VERSION = 2


def _config_record(cfg: TuneConfig, weights, margins) -> dict:
    """Everything that decides a training run, as recorded in its checkpoint."""
    return {"config": dataclasses.asdict(cfg), "weights": dataclasses.asdict(weights),
            "margins": {k: float(getattr(margins, k)) for k in ("kappa1_static", "kappa3")}}


def _save_checkpoint(path, it, raw, opt_state, history, record):
    """checkpoint.npz (raw parameters and optimiser state) and checkpoint.json (iteration, history,
    the full configuration, the code revision), each written to a temporary file and renamed."""
    leaves = jax.tree_util.tree_leaves((raw, opt_state))
    write_npz_atomic(path / "checkpoint.npz", **{f"arr_{i}": np.asarray(x) for i, x in enumerate(leaves)})
    write_json(path / "checkpoint.json", {"version": CHECKPOINT_VERSION, "iteration": it, "history": history,
                                          **record})


def _differences(saved: dict, now: dict, allowed=("config.iterations",)):
    out = []
    for section in ("config", "weights", "margins"):
        a, b = saved.get(section, {}), now[section]
        for key in sorted(set(a) | set(b)):
            name = f"{section}.{key}"
            va, vb = a.get(key), jsonable(b.get(key))
            if name not in allowed and va != vb:
                out.append(f"{name}: checkpoint {va!r}, now {vb!r}")
    return out


def _load_checkpoint(path, raw, opt_state, record, target_iterations):
    """The checkpoint in ``path``, refused with one line naming the file and what is wrong when it
    is missing, corrupt, truncated, from another configuration or already at the target."""
    meta_path, data_path = path / "checkpoint.json", path / "checkpoint.npz"
    if not meta_path.exists() or not data_path.exists():
        raise ValueError(f"--resume: no checkpoint in {path} (checkpoint.json and checkpoint.npz); "
                         "run without --resume to start training")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"checkpoint file {meta_path}: unreadable or not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"checkpoint file {meta_path}: format version {meta.get('version') if isinstance(meta, dict) else None!r}, "
                         f"this code resumes version {CHECKPOINT_VERSION} (it records the configuration)")
    diffs = _differences(meta, record)
    if diffs:
        raise ValueError(f"--resume: the checkpoint in {path} was written with another configuration "
                         f"({'; '.join(diffs)}); only --iterations may change")
    if meta["iteration"] > target_iterations:  # equal: training is done, the evaluation runs again
        raise ValueError(f"--resume: the checkpoint in {path} is at iteration {meta['iteration']}, past "
                         f"--iterations {target_iterations} (raise --iterations to continue)")
    try:
        with np.load(data_path) as data:
            leaves = [jnp.asarray(data[f"arr_{i}"]) for i in range(len(data.files))]
    except Exception as exc:  # zipfile.BadZipFile, OSError, KeyError, ValueError: a truncated or corrupt archive
        raise ValueError(f"checkpoint file {data_path}: truncated or corrupt ({type(exc).__name__}: {exc})") from None
    treedef = jax.tree_util.tree_structure((raw, opt_state))
    if len(leaves) != treedef.num_leaves:
        raise ValueError(f"checkpoint file {data_path}: {len(leaves)} arrays, this configuration needs "
                         f"{treedef.num_leaves}")
    raw, opt_state = jax.tree_util.tree_unflatten(treedef, leaves)
    return meta["iteration"], raw, opt_state, meta["history"]


def training_reference(cfg: TuneConfig) -> dict:
    """The objective's normalisers: the paper gains' mean ∫‖ε‖² and ∫‖u_c‖² on a batch of their own key."""
    train_key, _ = keys(cfg)
    ref_batch, _ = cfg.draw(jax.random.fold_in(train_key, 2**31 - 1), cfg.batch)
    return {k: float(jnp.mean(v)) for k, v in reference_values(batch_metrics(ref_batch, paper_gains())).items()}


def train(cfg: TuneConfig, out, *, weights=None, margins=Margins(), resume=False, stop_after=None, log=print):
    """Optimise the gains; returns (raw params, history). ``weights``: default the objective
    ``cfg.objective`` names (``OBJECTIVES``). ``stop_after`` interrupts (for tests)."""
    weights = OBJECTIVES[cfg.objective] if weights is None else weights
    out = Path(out)
    train_key, _ = keys(cfg)
    start_gains = paper_gains()
    envelope = None
    if cfg.tune_envelope:
        env = sample_scenarios(train_key, 1, cfg.spec())[0].envelope
        envelope = (env.k[0], env.tf[0])
    raw = jax.tree_util.tree_map(np.asarray, initial_raw(start_gains, margins, envelope))  # host arrays, as below
    opt = make_optimizer(cfg)
    opt_state = opt.init(raw)
    history, first = [], 0
    config_record = _config_record(cfg, weights, margins)
    if resume:  # checked before any rollout: a refusal costs nothing
        first, raw, opt_state, history = _load_checkpoint(out, raw, opt_state, config_record, cfg.iterations)
        log(f"resumed at iteration {first} of {cfg.iterations}")
    out.mkdir(parents=True, exist_ok=True)
    reference = training_reference(cfg)
    grad = gradient_fn(cfg, weights, margins)
    t0 = time.perf_counter()
    for it in range(first, cfg.iterations):
        scenarios, _ = cfg.draw(jax.random.fold_in(train_key, 0 if cfg.fixed_batch else it), cfg.batch)
        (value, (terms, total, metrics)), g = grad(raw, scenarios, reference)
        updates, opt_state = opt.update(g, opt_state, raw)
        record = {
            "iteration": it, "loss": float(value), "mean_loss": float(jnp.mean(total)),
            **{f"term_{k}": float(jnp.mean(v)) for k, v in terms.items()},
            "kappa1_min": float(jnp.min(metrics.law.kappa1_min)), "kappa2_min": float(jnp.min(metrics.law.kappa2_min)),
            "kappa3": float(metrics.law.kappa3[0]), "stiffness_max": float(jnp.max(metrics.stiffness)),
            "max_ratio": float(jnp.max(metrics.max_ratio)),
            "grad_norm": float(optax.tree.norm(g)), "seconds": time.perf_counter() - t0,
        }
        # back on the host: the gradient of a batch split over the devices comes back replicated on them,
        # and a committed input would compile the gradient a second time (46 s) at the next iteration
        raw = jax.tree_util.tree_map(np.asarray, optax.apply_updates(raw, updates))
        history.append(record)
        done = it + 1 - first
        eta = (time.perf_counter() - t0) / done * (cfg.iterations - it - 1)
        margin = min(record["kappa1_min"], record["kappa2_min"], record["kappa3"])
        log(f"[{it + 1}/{cfg.iterations}] loss {record['loss']:.4f}  min κ {margin:.4f}  "
            f"stiffness {record['stiffness_max']:.2f}  ETA {eta:.0f} s")
        if (it + 1) % cfg.save_every == 0 or it + 1 == cfg.iterations:
            _save_checkpoint(out, it + 1, raw, opt_state, history, config_record)
        if stop_after is not None and it + 1 >= stop_after:
            break
    return raw, history


def write_history(path, history):
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(history[0]))
        writer.writeheader()
        writer.writerows(history)
