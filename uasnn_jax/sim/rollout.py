"""``simulate`` and ``simulate_batch``: the closed loop of a scenario under gains, as a pure function
that ``jit``, ``vmap`` and ``grad`` go through (docs/model.md §4, §8).

Concrete inputs are validated before anything is traced (one ``ValueError`` naming the field and the
bound); the rollout itself is ``scan.rollout``, compiled once per options and shapes. The first step
whose result leaves the open band, reaches the Euler singularity or is non-finite ends the rollout:
later steps hold the last valid state (``events``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .._pytree import is_concrete
from ..backend import UNOPTIMISED
from ..control.lyapunov import MU2
from ..program_store import stored_jit
from .batch import batch_mesh, rollout_batch_on
from .checks import check_batching, check_step_size, check_trace_memory
from .closed_loop import loop_constants
from .metrics import OBSERVER_T0, SETTLE_BY, SETTLE_TOL, MetricsConfig
from .scan import ADJOINTS, Rollout, RolloutOptions, rollout
from .signals import Sharing
from .validation import check_gains, check_scenario


def _positive_divisor(name, k, n):
    if not isinstance(k, int) or isinstance(k, bool) or k < 1 or n % k:
        raise ValueError(f"{name}: must be a positive integer dividing n_steps = {n}, got {k!r}")


def rollout_options(scenario, *, save_every, metrics_only, adjoint, checkpoint_every) -> RolloutOptions:
    """Validate the static options together: every option that would do nothing in this combination
    is refused, not dropped."""
    n = scenario.n_steps
    if adjoint not in ADJOINTS:
        raise ValueError(f"adjoint: must be one of {', '.join(map(repr, ADJOINTS))}, got {adjoint!r}")
    _positive_divisor("save_every", save_every, n)
    if metrics_only and save_every != 1:
        raise ValueError(f"save_every: {save_every} records nothing with metrics_only=True (leave it at 1)")
    if adjoint == "discrete" and not metrics_only:
        raise ValueError("adjoint: 'discrete' rematerialises every step and records no trace; pass "
                         "metrics_only=True with it")
    if checkpoint_every is not None:
        if adjoint != "discrete":
            raise ValueError("checkpoint_every: sets the rematerialised chunk of adjoint='discrete' and does "
                             f"nothing with adjoint={adjoint!r}")
        _positive_divisor("checkpoint_every", checkpoint_every, n)
    return RolloutOptions(save_every=save_every, metrics_only=bool(metrics_only), adjoint=adjoint,
                          checkpoint_every=checkpoint_every)


def metrics_config(scenario, mu2=MU2, settle_tol=SETTLE_TOL, observer_t0=OBSERVER_T0, settle_by=SETTLE_BY):
    dtype = jnp.asarray(scenario.dt).dtype
    return MetricsConfig(*(jnp.asarray(v, dtype) for v in (mu2, settle_tol, observer_t0, settle_by)))


def _rollout_one(sc, gains, cfg, options):
    return rollout(sc, gains, loop_constants(sc), cfg, options)


# compiled once per options and shapes; a fresh process loads the traced program (``program_store``)
_rollout_jit = stored_jit(_rollout_one, static_argnames=("options",))
_rollout_quick_jit = stored_jit(_rollout_one, static_argnames=("options",), compiler_options=UNOPTIMISED)
_rollout_batch_jit = stored_jit(rollout_batch_on, static_argnames=("options", "sharing", "mesh"),
                                mesh_of=lambda mesh, **_: mesh)


def simulate(scenario, gains, *, save_every=1, metrics_only=False, adjoint="autodiff", checkpoint_every=None,
             optimise=True, mu2=MU2, settle_tol=SETTLE_TOL, observer_t0=OBSERVER_T0, settle_by=SETTLE_BY) -> Rollout:
    """Roll out the closed loop of one ``scenario`` under ``gains`` (pure; jit/vmap/grad-able).

    save_every: record every k-th step (k must divide n_steps).
    metrics_only: record nothing along time; keep only running reductions (flat memory).
    adjoint: how reverse mode differentiates it: ``"autodiff"`` (JAX's own, through the forward steps;
        forward mode works too) or ``"discrete"`` (the discrete RK4 adjoint, every step rematerialised:
        memory bounded in the horizon; needs ``metrics_only``; reverse mode only). docs/model.md §8.
    checkpoint_every: with ``"discrete"``, the steps per rematerialised chunk (must divide n_steps).
    optimise: False compiles this call's program at XLA's backend level 0 (``backend.UNOPTIMISED``): about
        half the compilation for a run several times slower, for a one-off rollout whose compilation is
        what the user waits for (``uasnn simulate``). Its numbers equal the optimised program's to
        round-off. Refused inside a trace, where the enclosing program is what is compiled.
    mu2, settle_tol, observer_t0, settle_by: the μ₂ of κ₂, the settling threshold, the start of the
        observer's window, the time by which the error should have settled (``int_unsettled2``).
    """
    if not isinstance(optimise, bool):
        raise ValueError(f"optimise: must be True or False, got {optimise!r}")
    if not optimise and not is_concrete((scenario, gains)):
        raise ValueError("optimise: False sets how this call's own program is compiled; inside a trace (jit, vmap, "
                         "grad) the enclosing program is compiled instead (leave it True)")
    check_batching(scenario, gains, batched=False)
    check_scenario(scenario)
    check_gains(gains)
    options = rollout_options(scenario, save_every=save_every, metrics_only=metrics_only, adjoint=adjoint,
                              checkpoint_every=checkpoint_every)
    cfg = metrics_config(scenario, mu2, settle_tol, observer_t0, settle_by)
    check_trace_memory(scenario, gains, save_every, metrics_only)
    program = _rollout_jit if optimise else _rollout_quick_jit
    program.prepare(scenario, gains, cfg, options=options)  # compiled while the start is linearised
    check_step_size(scenario, gains)
    return program(scenario, gains, cfg, options=options)


def simulate_batch(scenarios, gains, *, save_every=1, metrics_only=False, adjoint="autodiff",
                   checkpoint_every=None, mu2=MU2, settle_tol=SETTLE_TOL, observer_t0=OBSERVER_T0,
                   settle_by=SETTLE_BY, devices=None) -> Rollout:
    """``simulate`` over a batched Scenario (leading axis, ``stack_scenarios``): with one gain set
    shared by the batch (every field (6,)) or one per scenario (every field (B, 6), e.g. ``stack_gains``).

    Equal to ``jax.vmap(simulate)`` (a test checks it), as one structure-of-arrays scan (``sim.batch``).
    Outputs have the batch axis first. The whole batch is validated once.

    devices: the batch is split evenly over these (``shard_map``); by default over every local device
    once the batch holds ``batch.SPREAD_MIN_WORK`` scenario-steps. A batch that does not split evenly
    runs on one device, as does ``devices=jax.devices()[:1]``. For large batches ``run_rollouts`` cuts
    the batch into chunks and sends them to every device.
    """
    check_batching(scenarios, gains, batched=True)
    check_scenario(scenarios)
    check_gains(gains, batch=np.shape(scenarios.dt)[0])
    options = rollout_options(scenarios, save_every=save_every, metrics_only=metrics_only, adjoint=adjoint,
                              checkpoint_every=checkpoint_every)
    cfg = metrics_config(scenarios, mu2, settle_tol, observer_t0, settle_by)
    check_trace_memory(scenarios, gains, save_every, metrics_only)
    static = dict(options=options, sharing=Sharing.detect(scenarios),
                  mesh=batch_mesh(np.shape(scenarios.dt)[0], scenarios.n_steps, devices))
    _rollout_batch_jit.prepare(scenarios, gains, cfg, **static)  # compiled while the start is linearised
    check_step_size(scenarios, gains)
    return _rollout_batch_jit(scenarios, gains, cfg, **static)


def rollout_batch_unchecked(scenarios, gains, *, sharing=Sharing(), mesh=None, mu2=MU2, settle_tol=SETTLE_TOL,
                            observer_t0=OBSERVER_T0, settle_by=SETTLE_BY) -> Rollout:
    """The metrics-only rollout of a batch without the eager checks, split evenly over the devices of
    ``mesh`` (None: the batch's device), for callers that validated the whole batch once (the chunked
    runner): it only dispatches the compiled rollout, so the caller can queue the next chunk meanwhile."""
    cfg = metrics_config(scenarios, mu2, settle_tol, observer_t0, settle_by)
    return _rollout_batch_jit(scenarios, gains, cfg, options=RolloutOptions(metrics_only=True), sharing=sharing,
                              mesh=mesh)
