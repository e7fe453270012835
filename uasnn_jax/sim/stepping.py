"""How the rollout takes each step: the step policy and its one implementation (docs/model.md §8).

**Policy.** A step is one classical RK4 step of dt for the whole batch, on the step's table of time
signals. A scenario whose loop is stiff at the step's start — its controller's stiffness indicator
(``Controller.stiffness``: dt times the loop's fastest rate; TSPPC's is dt · max_i r_i max(K₁ᵢ, K₂ᵢ, λᵢ))
past a threshold of ``SUBSTEPPING`` — takes the step again from its
start as n RK4 steps of dt/n (``substep_count``: n = 8 or 64), with the time signals evaluated at the
sub-stage times and z_a held as in every step. The stiff scenarios are gathered out of the batch one at
a time (``each_stiff``), so a stiff scenario costs its own sub-steps, not the batch's, and a step with
none costs one test.

**Implementation.** ``substeps`` takes the sub-steps, each scenario with its own n, in blocks of
``BLOCK`` (n ≤ BLOCK²), with loops of fixed trip counts so that JAX's forward and reverse modes go
through it. Two steps are built from these pieces:

- ``rk4_substepped``, the forward rollout's step, which JAX differentiates (``adjoint="autodiff"``);
- ``sim.adjoint.rk4_step_adjoint``, the same step as one ``custom_vjp`` whose backward pass is the
  discrete adjoint of RK4, sub-steps included (``adjoint="discrete"``); it calls ``substeps`` to
  recompute the stage states it walks back through.

Both take the batch's RK4 step from ``rk4_stages`` (its stages in one loop, so the vector field is
compiled once). They take a vector field ``f(t, x, sig, params) -> (ẋ, aux)``, ``signals_at(t,
params)`` (the time signals at per-scenario times) and ``count_of(aux, params)`` (n per scenario from
the first stage's aux). Arrays are components first, batch last (``physics.linalg``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..backend import select_column
from ..physics.linalg import take_scenarios
from .integrator import axpy, rk4_tableau

RK4_STABILITY_LIMIT = 2.785293563405282  # RK4's stability interval on the negative real axis (docs/model.md §4)
# (threshold on the stiffness indicator, RK4 steps the step is taken as): the second level overrides the first
SUBSTEPPING = ((2.0, 8), (16.0, 64))
BLOCK = SUBSTEPPING[0][1]  # sub-steps per block: the second level is BLOCK blocks of BLOCK
assert SUBSTEPPING[1][1] == BLOCK**2, "the second level is BLOCK blocks of the first's count"
GROUP = 8  # rounds of ``each_stiff`` under one cond: a step with one stiff scenario pays one group


def _tree(fn, *trees):
    return jax.tree_util.tree_map(fn, *trees)


def _zeros(tree):
    return _tree(lambda a: jnp.zeros(a.shape, a.dtype), tree)


def stage_table(table):
    """The table (sig(t), sig(t + dt/2), sig(t + dt)) as one row per RK4 stage (leading axis 4)."""
    return _tree(lambda *xs: jnp.stack(xs), table[0], table[1], table[1], table[2])


def _row(tree, i):
    return _tree(lambda a: a[i], tree)


def rk4_stages(f, t, x, dt, rows, params, *, first=True, keep=False):
    """One RK4 step of dt for the whole batch on ``rows`` (``stage_table``): its four stages in a
    ``fori_loop`` over the tableau, so the vector field appears once in the compiled program (what
    tracing and compiling cost grows with its copies). Returns x(t + dt), the first stage's aux (taken
    where the traced flag ``first`` holds) and, with ``keep``, the four stage states (leading axis 4)
    that the discrete adjoint walks back through. The operations and their order are
    ``integrator.rk4_step``'s (stage 1 adds 0·k and 1·k to zeros, which is exact)."""
    nodes, weights = rk4_tableau(dt)
    _, aux_like = jax.eval_shape(lambda: f(t, x, _row(rows, 0), params))
    states = _tree(lambda a: jnp.zeros((4,) + a.shape, a.dtype), x) if keep else None

    def stage(i, carry):
        k, acc, aux0, states = carry
        x_i = axpy(x, nodes[i] * dt, k)
        k, aux = f(t + nodes[i] * dt, x_i, _row(rows, i), params)
        aux0 = _tree(lambda new, old: jnp.where(first & (i == 0), new, old), aux, aux0)
        if keep:
            states = _tree(lambda s, v: s.at[i].set(v), states, x_i)
        return k, axpy(acc, weights[i], k), aux0, states

    zero = _zeros(x)
    _, acc, aux, states = jax.lax.fori_loop(0, 4, stage, (zero, zero, _zeros(aux_like), states))
    x_new = _tree(lambda a, b: a + (dt / 6.0) * b, x, acc)
    return (x_new, aux, states) if keep else (x_new, aux)


def is_substepped(stiff):
    """Whether a step of this stiffness indicator is taken as sub-steps (the first level)."""
    return stiff > SUBSTEPPING[0][0]


def substep_count(stiff, alive):
    """RK4 steps per step (int32, per scenario): 1, or the count of the highest level of
    ``SUBSTEPPING`` whose threshold ``stiff`` passes while the rollout is ``alive``."""
    (t1, n1), (t2, n2) = SUBSTEPPING
    return jnp.where(alive & (stiff > t2), n2, jnp.where(alive & (stiff > t1), n1, 1)).astype(jnp.int32)


def substeps(f, signals_at, t, x, dt, params, n, *, block=BLOCK, stop=None, keep=False):
    """The state after sub-steps 0 … min(n, stop) − 1 of the step from ``x`` (n per scenario, h = dt/n,
    four RK4 stages each, the signals at the stage times; a scenario past its n holds its state).
    Blocks of ``block`` sub-steps, each block under a cond (n ≤ block²). With ``keep``, also the stage
    states of the last block run (row 4 jj + i: its sub-step jj, stage i), which the adjoint walks back
    through. The operations and their order are ``integrator.rk4_step``'s on each sub-step."""
    nodes, weights = rk4_tableau(dt)
    dtype = nodes.dtype
    h = dt / n.astype(dtype)
    m = jnp.max(n) if stop is None else jnp.minimum(jnp.max(n), stop)
    rows = lambda count: _tree(lambda a: jnp.zeros((count,) + a.shape, a.dtype), x)

    def substep(j, carry):
        x_j, kept = carry

        def stage(i, c):
            k, acc, states = c
            x_i = axpy(x_j, nodes[i] * h, k)
            t_q = (t + j.astype(dtype) * h) + nodes[i] * h
            k, _ = f(t_q, x_i, signals_at(t_q, params), params)
            if keep:
                states = _tree(lambda s, v: s.at[i].set(v), states, x_i)
            return k, axpy(acc, weights[i], k), states

        zero = _zeros(x)
        _, acc, states = jax.lax.fori_loop(0, 4, stage, (zero, zero, rows(4) if keep else None))
        active = (j < n) & (j < m)
        x_j = _tree(lambda a, b: jnp.where(active, a + (h / 6.0) * b, a), x_j, acc)
        if keep:
            at = (j % block) * 4
            kept = _tree(lambda s, v: jnp.where(j < m, jax.lax.dynamic_update_slice_in_dim(s, v, at, 0), s),
                         kept, states)
        return x_j, kept

    def one_block(b, carry):
        run = lambda: jax.lax.fori_loop(0, block, lambda jj, c: substep(b * block + jj, c), carry)
        return jax.lax.cond(b * block < m, run, lambda: carry)

    x_new, kept = jax.lax.fori_loop(0, block, one_block, (x, rows(4 * block) if keep else None))
    return (x_new, kept) if keep else x_new


def each_stiff(stiff, run, merge, init):
    """``init`` merged with ``run(take)`` for every scenario marked in ``stiff``, one at a time:
    ``take(tree)`` is that scenario's part of ``tree``, gathered out of the batch, so the sub-steps'
    loops run one scenario wide whatever the batch size; ``merge(acc, part, hit)`` puts the part back
    (``hit``: its column). Rounds of one scenario, ``GROUP`` rounds under one cond, and the whole under
    one cond: loops of fixed trip counts (JAX differentiates through them). One scenario without a batch
    axis runs under a single cond."""
    if jnp.ndim(stiff) == 0:
        return jax.lax.cond(stiff, lambda: merge(init, run(lambda tree: tree), True), lambda: init)
    size = stiff.shape[-1]
    columns = jnp.arange(size)

    def one_round(_, carry):
        def go():
            acc, todo = carry
            i = jnp.argmax(todo)[None].astype(jnp.int32)
            hit = columns == i[0]
            return merge(acc, run(lambda tree: take_scenarios(tree, i, size)), hit), todo & ~hit
        return jax.lax.cond(jnp.any(carry[1]), go, lambda: carry)

    group = min(GROUP, size)

    def one_group(_, carry):
        return jax.lax.cond(jnp.any(carry[1]), lambda: jax.lax.fori_loop(0, group, one_round, carry), lambda: carry)

    rounds = lambda: jax.lax.fori_loop(0, -(-size // group), one_group, (init, stiff))[0]
    return jax.lax.cond(jnp.any(stiff), rounds, lambda: init)


def rk4_substepped(f, signals_at, count_of, t, x, dt, table, params):
    """The forward rollout's step: one RK4 step of dt for the whole batch on ``table`` = (sig(t),
    sig(t + dt/2), sig(t + dt)) (``rk4_stages``), then each scenario with n = ``count_of(aux, params)`` > 1
    taken again from ``x`` as n sub-steps (``substeps``, rematerialised in reverse mode: a cond saves
    every branch's residuals at every step). Returns (x(t + dt), the first stage's aux)."""
    x_new, aux = rk4_stages(f, t, x, dt, stage_table(table), params)
    n = count_of(aux, params)
    sub = jax.checkpoint(lambda t_, x_, dt_, p_, n_: substeps(f, signals_at, t_, x_, dt_, p_, n_))
    return each_stiff(n > 1, lambda g: sub(g(t), g(x), g(dt), g(params), g(n)), select_column, x_new), aux
