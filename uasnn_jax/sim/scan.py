"""The rollout: one ``jax.lax.scan`` of steps over the closed loop (docs/model.md §4, §8).

``rollout`` is a pure function of (scenario, controller, loop constants, metrics config) for one scenario
or a structure-of-arrays batch (every array components first, batch last: ``physics.linalg``). An
outer scan runs over chunks of steps; each chunk tabulates its time-only signals
(``signals.tabulate``) and runs an inner scan of steps over them. Each step is taken as
``sim.stepping`` decides; it records an ``Observation`` (with ``save_every = k``, only every k-th step's
is kept, written as it runs), folds it into the ``Metrics`` and checks its result (``events``). With
``adjoint="discrete"`` every step goes through the hand-written adjoint (``sim.adjoint``) and is rematerialised in reverse mode, so the gradient's memory is bounded.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name

from .._pytree import pytree_dataclass, replace, static_field
from .adjoint import rk4_step_adjoint
from .closed_loop import (LoopConstants, LoopState, StageOutput, advance_held, closed_loop_rhs, initial_state,
                          transformed_error)
from .events import Status, end_of_rollout, hold, invalid_inputs, made_safe
from .metrics import Metrics, MetricsConfig, accumulate, initial_metrics
from .signals import Sharing, signals_at, tabulate
from .stepping import rk4_substepped, substep_count

ADJOINTS = ("autodiff", "discrete")
CHUNK_STEPS = 100  # steps per tabulated chunk (the signals of a chunk stay small next to the state)
# with adjoint="discrete", reverse mode saves every step's carry and time signals up to this many bytes for
# the whole horizon; beyond it the chunks are rematerialised as well (docs/model.md §8)
STEP_REMAT_BYTES = 2**30
# the name under which reverse mode saves each step's ``alive`` flag: the backward pass needs it (the new
# carry holds the state where a rollout ended) and nothing else of the step's result, so the step's rerun
# computes only its adjoint's residuals, not the new state
STEP_ALIVE = "step_alive"


@dataclasses.dataclass(frozen=True)
class RolloutOptions:
    """The static options of a rollout (one compiled program each; ``simulate`` validates them).

    save_every: record every k-th step (1 when ``metrics_only``).
    metrics_only: record nothing along time, only the running reductions.
    adjoint: how reverse mode differentiates the rollout: ``"autodiff"`` (JAX differentiates the
        forward steps; forward mode too) or ``"discrete"`` (the discrete RK4 adjoint of ``sim.adjoint``,
        every step rematerialised; reverse mode only, metrics only).
    checkpoint_every: with ``"discrete"``, the steps per chunk, the unit rematerialised once the saved
        steps would pass ``STEP_REMAT_BYTES`` (None: ``chunk_length``'s default).
    """

    save_every: int = 1
    metrics_only: bool = False
    adjoint: str = "autodiff"
    checkpoint_every: int | None = None


@pytree_dataclass
class Observation(StageOutput):
    """What a rollout records at the start of each saved step: the first RK4 stage's outputs
    (``StageOutput``, the controller's record in ``law``), the transformed error ε of (15), and the time,
    the vehicle's state and whether the rollout is alive."""

    epsilon: jnp.ndarray  # ε = S⁻¹(z) of (15) (``closed_loop.transformed_error``)
    t: jnp.ndarray
    eta: jnp.ndarray
    nu: jnp.ndarray
    alive: jnp.ndarray  # bool


@pytree_dataclass
class Rollout:
    """A rollout: the recorded ``trace`` along time (an Observation with a leading time axis;
    None with ``metrics_only``), the running ``metrics`` and the end-of-rollout ``status``."""

    trace: Observation | None
    metrics: Metrics
    status: Status
    dt: jnp.ndarray
    save_every: int = static_field(default=1)


@pytree_dataclass
class Carry:
    """The scan's carry: the integrated state, the controller's held state (constant within a step,
    advanced once per step: TSPPC's z_a of (23)), the status and the running metrics."""

    state: LoopState
    held: object
    status: Status
    metrics: Metrics


@pytree_dataclass
class StepParams:
    """What the vector field takes besides (t, x, signals) during one step: the controller's held state,
    the scenario, the controller, the loop constants, and whether the rollout is alive (an ended rollout
    is never sub-stepped)."""

    held: object
    scenario: object
    controller: object
    const: LoopConstants
    alive: jnp.ndarray


def _field(t, x, sig, p: StepParams):
    return closed_loop_rhs(t, x, p.held, p.scenario, p.controller, p.const, sig)


def _signals(t, p: StepParams):
    return signals_at(p.scenario, t)


def _count(out, p: StepParams):
    """RK4 steps the step is taken as, per scenario: the controller's stiffness estimate through
    ``stepping.substep_count``."""
    return substep_count(p.controller.stiffness(p.scenario.dt, out.law), p.alive)


def _nbytes(tree):
    return sum(int(np.prod(x.shape)) * jnp.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree))


def saved_step_bytes(carry, sc, chunk, sharing=Sharing()):
    """Bytes that reverse mode saves per step when only the steps are rematerialised: the step's
    carry, its tabulated signals and its ``alive`` flag (``STEP_ALIVE``) (shapes only; nothing is
    computed)."""
    signals = jax.eval_shape(lambda: tabulate(sc, jnp.arange(chunk), sharing))
    return _nbytes(carry) + _nbytes(signals) / chunk + _nbytes(carry.status.alive)


def chunk_length(n_steps, save_every=1, checkpoint_every=None, target=CHUNK_STEPS):
    """Steps per chunk: ``checkpoint_every`` when given (the rematerialised unit), otherwise the
    largest multiple of ``save_every`` dividing ``n_steps`` and at most ``max(target, save_every)``."""
    if checkpoint_every:
        return checkpoint_every
    blocks = n_steps // save_every
    best = 1
    for m in range(1, blocks + 1):
        if blocks % m == 0 and m * save_every <= max(target, save_every):
            best = m
    return best * save_every


def _initial_carry(sc, controller, const, invalid) -> Carry:
    dt = sc.dt
    no = jnp.zeros(dt.shape, bool)
    status = Status(alive=~invalid, invalid=invalid, violated=no, singular=no, diverged=no,
                    t_end=jnp.where(invalid, 0.0, jnp.inf).astype(dt.dtype), axis_out=jnp.zeros((6,) + dt.shape, bool))
    state, held = initial_state(sc, controller, const)
    return Carry(state=state, held=held, status=status, metrics=initial_metrics(dt, controller))


def _step_fn(sc, controller, const, cfg: MetricsConfig, options: RolloutOptions):
    """The scan's step: (carry, (step index, its table of signals)) → (carry, Observation or None)."""
    dt = sc.dt
    discrete = options.adjoint == "discrete"
    take_step = rk4_step_adjoint if discrete else rk4_substepped

    def step(carry: Carry, xs):
        i, table = xs
        t = i.astype(dt.dtype) * dt
        params = StepParams(held=carry.held, scenario=sc, controller=controller, const=const,
                            alive=carry.status.alive)
        x_new, out = take_step(_field, _signals, _count, t, carry.state, dt, table, params)
        held_new = advance_held(controller, carry.held, sc, const, carry.state, t, out, dt)
        stage = {f.name: getattr(out, f.name) for f in dataclasses.fields(StageOutput)}
        obs = Observation(**stage, epsilon=transformed_error(out, const), t=t, eta=carry.state.eta, nu=carry.state.nu,
                          alive=carry.status.alive)
        stiff = controller.stiffness(dt, out.law)
        metrics = accumulate(carry.metrics, obs, sc, cfg, const, carry.status.alive, stiff, controller)
        status = end_of_rollout(carry.status, x_new, t + dt, table[2], sc, const)
        if discrete:  # saved, so that the step's rerun need not compute x_new (``STEP_ALIVE``)
            status = replace(status, alive=checkpoint_name(status.alive, STEP_ALIVE))
        new = Carry(state=hold(status.alive, x_new, carry.state), held=hold(status.alive, held_new, carry.held),
                    status=status, metrics=metrics)
        return new, (None if options.metrics_only else obs)

    if discrete:
        # every step is rerun for its residuals just before it is transposed: the forward pass saves only
        # each step's carry, signals and alive flag (inside a scan CSE cannot merge the reruns)
        step = jax.checkpoint(step, prevent_cse=False,
                              policy=jax.checkpoint_policies.save_only_these_names(STEP_ALIVE))
    return step


def _scan_keeping_every(step, carry, xs, k):
    """``jax.lax.scan(step, carry, xs)`` with only the outputs of steps 0, k, 2k, … kept, each written into
    a carried buffer of len(xs) / k rows as its step runs: the scan never holds the outputs it drops (a
    scan's stacked outputs would hold every step's, and a loop holding them outgrows the small-loop
    kernels, ``backend.SMALL_WHILE_LOOP``)."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    first = jax.eval_shape(step, carry, jax.tree_util.tree_map(lambda x: x[0], xs))[1]
    buffer = jax.tree_util.tree_map(lambda a: jnp.zeros((n // k,) + a.shape, a.dtype), first)

    def body(state, x_j):
        carry, buffer = state
        x, j = x_j
        carry, out = step(carry, x)
        row, kept = j // k, j % k == 0
        buffer = jax.tree_util.tree_map(lambda b, o: b.at[row].set(jnp.where(kept, o, b[row])), buffer, out)
        return (carry, buffer), None

    (carry, buffer), _ = jax.lax.scan(body, (carry, buffer), (xs, jnp.arange(n)))
    return carry, buffer


def rollout(sc, controller, const, cfg: MetricsConfig, options: RolloutOptions, sharing=Sharing()) -> Rollout:
    """The scan over one scenario (``sc.dt`` of shape ()) or a batch-last batch (``sc.dt`` (B,)) under
    ``controller`` (a ``control.interface.Controller``: ``Gains`` for TSPPC/PPC)."""
    invalid = invalid_inputs(sc, controller, const)
    sc, controller = made_safe(sc, controller, const, invalid)
    carry0 = _initial_carry(sc, controller, const, invalid)
    n = sc.n_steps
    chunk = chunk_length(n, options.save_every, options.checkpoint_every)
    step = _step_fn(sc, controller, const, cfg, options)

    def run_chunk(carry, start):
        steps = start + jnp.arange(chunk)
        xs = (steps, tabulate(sc, steps, sharing))
        if options.metrics_only or options.save_every == 1:
            return jax.lax.scan(step, carry, xs)
        return _scan_keeping_every(step, carry, xs, options.save_every)

    if options.adjoint == "discrete" and saved_step_bytes(carry0, sc, chunk, sharing) * n > STEP_REMAT_BYTES:
        run_chunk = jax.checkpoint(run_chunk)  # the forward pass saves one carry per chunk
    carry, trace = jax.lax.scan(run_chunk, carry0, jnp.arange(0, n, chunk))
    if trace is not None:  # (chunks, samples per chunk, …) → (samples, …)
        trace = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), trace)
    return Rollout(trace=trace, metrics=carry.metrics, status=carry.status, dt=sc.dt, save_every=options.save_every)
