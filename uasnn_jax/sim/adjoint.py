"""The step a reverse-mode gradient goes through with ``adjoint="discrete"``: the step of
``sim.stepping``, with a hand-written discrete adjoint (docs/model.md §8).

JAX's own reverse mode of the forward step puts many copies of the vector field in the compiled
program: each of RK4's four stages linearised and transposed, and the sub-steps' loops run,
rematerialised and transposed. ``rk4_step_adjoint`` is one ``custom_vjp`` over the whole step, sub-steps
included. Its forward pass is the forward step's (one RK4 step for the batch on the table of time
signals, then ``stepping.each_stiff`` over ``stepping.substeps``), keeping the RK4 step's four stage
states; its backward pass runs the discrete adjoint of RK4 stage by stage, with one vjp of the vector
field, first for the whole batch's RK4 step, then for each sub-stepped scenario, gathered, with the stage
states recomputed by ``stepping.substeps``. So the vector field appears a fixed number of times in a
gradient's program whatever the sub-stepping, and the gradient is the exact derivative of the numbers
the forward pass computes (to round-off: tests compare it with JAX's reverse mode of the forward step).
The backward pass differentiates only the inputs that carry a tangent (``symbolic_zeros``): a gradient
with respect to the gains never forms the scenario's cotangents.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import CustomVJPPrimal, SymbolicZero

from .._pytree import pytree_dataclass
from ..physics.linalg import carries_batch
from .integrator import rk4_tableau
from ..backend import outside_small_loop_kernels, select_column
from .stepping import BLOCK, each_stiff, rk4_stages, stage_table, substeps


def _tree(fn, *trees, is_leaf=None):
    return jax.tree_util.tree_map(fn, *trees, is_leaf=is_leaf)


def _row(tree, i):
    return _tree(lambda a: a[i], tree)


def _rows(tree, start, size):
    return _tree(lambda a: jax.lax.dynamic_slice_in_dim(a, start, size), tree)


def _zeros(tree):
    """Zeros shaped like ``tree``'s leaves (arrays or shape-dtype structs)."""
    return _tree(lambda a: jnp.zeros(a.shape, a.dtype), tree)


def _dot(a, b, like):
    """Σ a·b per scenario: over every axis but ``like``'s (the batch axes, trailing)."""
    lead = lambda z: tuple(range(z.ndim - jnp.ndim(like)))
    return sum(jnp.sum(x * y, axis=lead(x)) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2))
def rk4_step_adjoint(f, signals_at, count_of, t, x, dt, table, params):
    """``stepping.rk4_substepped`` — one RK4 step of ẋ = f(t, x, sig, params) from (t, x), taken as
    n = count_of(aux, params) sub-steps of dt/n where n > 1 — with the discrete adjoint as its reverse
    mode. Returns (x(t + dt), aux at (t, x)). Reverse mode only (a ``custom_vjp``: no jvp)."""
    return _forward(f, signals_at, count_of, t, x, dt, stage_table(table), params)[:2]


def _plain_step(f, t, x, dt, rows, params):
    """One RK4 step for the whole batch on the table's rows, with its four stage states and the first
    stage's aux (``stepping.rk4_stages``), inside a while loop of one trip whose counter keeps the batch's
    loops out of XLA:CPU's small-loop kernels (``backend.outside_small_loop_kernels``)."""
    _, aux_like = jax.eval_shape(lambda: f(t, x, _row(rows, 0), params))

    def body(carry):
        j = outside_small_loop_kernels(carry[0])
        x_new, aux, states = rk4_stages(f, t, x, dt, rows, params, first=j == 0, keep=True)
        return j + 1, x_new, aux, states

    states0 = _tree(lambda a: jnp.zeros((4,) + a.shape, a.dtype), x)
    trips = jnp.minimum(jnp.max(jnp.ones(jnp.shape(dt), jnp.int32)), 1)  # one, as a traced bound
    carry = (jnp.asarray(0, jnp.int32), x, _zeros(aux_like), states0)
    _, x_new, aux, states = jax.lax.while_loop(lambda c: c[0] < trips, body, carry)
    return x_new, aux, states


def _forward(f, signals_at, count_of, t, x, dt, table4, params):
    """The step (``stepping.rk4_substepped``'s numbers), keeping what the backward pass needs: returns
    x(t + dt), the first stage's aux, n and the stage states of the batch's RK4 step."""
    x_new, aux, plain_states = _plain_step(f, t, x, dt, table4, params)
    n = count_of(aux, params)
    run = lambda g: substeps(f, signals_at, g(t), g(x), g(dt), g(params), g(n))
    return each_stiff(n > 1, run, select_column, x_new), aux, n, plain_states


def _values(tree):
    return _tree(lambda p: p.value, tree, is_leaf=lambda p: isinstance(p, CustomVJPPrimal))


def _perturbed(tree):
    return _tree(lambda p: p.perturbed, tree, is_leaf=lambda p: isinstance(p, CustomVJPPrimal))


@pytree_dataclass
class _Marks:
    """Which inputs carry a tangent: a leaf (a zero-size placeholder) where one does, None elsewhere.
    They travel as the residuals' structure, so the backward pass differentiates only those."""

    t: object
    dt: object
    table: object  # one mark per signal (any of the table's three rows)
    params: object


@pytree_dataclass
class _Residuals:
    t: jnp.ndarray
    x: object
    dt: jnp.ndarray
    table4: object
    params: object
    n: jnp.ndarray
    plain_states: object
    marks: _Marks


def _fwd(f, signals_at, count_of, t, x, dt, table, params):
    on = _perturbed((t, x, dt, table, params))
    t, x, dt, table, params = _values((t, x, dt, table, params))
    table4 = stage_table(table)
    x_new, aux, n, plain_states = _forward(f, signals_at, count_of, t, x, dt, table4, params)
    t_on, _, dt_on, table_on, params_on = on
    table_on = _tree(lambda a, b, c: a or b or c, *table_on)
    mark = lambda tree: _tree(lambda o: jnp.zeros((), bool) if o else None, tree)
    marks = _Marks(t=mark(t_on), dt=mark(dt_on), table=mark(table_on), params=mark(params_on))
    return (x_new, aux), _Residuals(t, x, dt, table4, params, n, plain_states, marks)


def _split(tree, marks):
    """The leaves of ``tree`` marked as carrying a tangent, a function that rebuilds the tree from new
    values of those leaves, and one that builds the cotangent tree (None where unmarked)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    on = [m is not None for m in treedef.flatten_up_to(marks)]  # a None of ``tree`` (no leaves) stays out
    chosen = [a for a, o in zip(leaves, on) if o]

    def rebuild(values):
        it = iter(values)
        return jax.tree_util.tree_unflatten(treedef, [next(it) if o else a for a, o in zip(leaves, on)])

    def cotangent(values):
        it = iter(values)
        return jax.tree_util.tree_unflatten(treedef, [next(it) if o else None for o in on])

    return chosen, rebuild, cotangent


def _instantiate(ct, like):
    return _tree(lambda c, a: jnp.zeros_like(a) if isinstance(c, SymbolicZero) else c, ct, like,
                 is_leaf=lambda c: isinstance(c, SymbolicZero))


@pytree_dataclass
class _Cotangents:
    """The backward pass's carry through the stages, last to first: x̄ at the current sub-step's end,
    what the stages walked so far owe the sub-step's start and the earlier stages, and the
    accumulated cotangents of the marked inputs."""

    x_end: object  # x̄ at the end of the current sub-step
    x_sum: object  # Σ x̄_i over its stages walked so far (x̄_j = x̄_{j+1} + Σ_i x̄_i)
    k_extra: object  # c_i h x̄_i: stage i's share of the cotangent of k_{i−1} (x_i = x_j + c_i h k_{i−1})
    pending: object  # c_i x̄_i: the same stage's share of h's cotangent, once k_{i−1} is known
    t: jnp.ndarray
    dt: jnp.ndarray
    table: list  # per marked signal, (4, …): the four stage rows' cotangents
    params: list  # per marked parameter


@dataclasses.dataclass(frozen=True)
class _Walk:
    """How the backward pass walks one step back: the vector field, where a stage's signals come from
    (``signals_at`` None: the table's rows, as in the batch's RK4 step; otherwise at the stage times,
    as in the sub-steps), the block size, and whether its loops run outside XLA:CPU's small-loop
    kernels (the batch-wide walk)."""

    f: object
    signals_at: object
    block: int
    protect: bool


@pytree_dataclass
class _Step:
    """The arrays of the step walked back: its start, size, sub-step counts, table and parameters,
    the marks of the inputs that carry a tangent, and aux's cotangent (None: none)."""

    t: jnp.ndarray
    dt: jnp.ndarray
    n: jnp.ndarray
    table4: object
    params: object
    marks: _Marks
    aux_bar: object


def _time_on(marks: _Marks) -> bool:
    return (marks.t is not None) or (marks.dt is not None)


def _walk_stage(walk: _Walk, step: _Step, j, i, x_i, acc: _Cotangents) -> _Cotangents:
    """The adjoint of stage i of sub-step j at stage state ``x_i`` (RK4's tableau: x_i = x_j + c_i h
    k_{i−1}, k_i = f(t_j + c_i h, x_i), x_{j+1} = x_j + (h/6) Σ w_i k_i)."""
    nodes, weights = rk4_tableau(step.dt)
    dtype = nodes.dtype
    h = step.dt / step.n.astype(dtype)
    c, w = nodes[i], weights[i]
    t_q = (step.t + j.astype(dtype) * h) + c * h
    active = j < step.n
    p_on, rebuild_params, _ = _split(step.params, step.marks.params)
    row_on, rebuild_row, _ = _split(_row(step.table4, i), step.marks.table)

    def stage(t_q, x_i, row, p):
        params = rebuild_params(p)
        sig = rebuild_row(row) if walk.signals_at is None else walk.signals_at(t_q, params)
        return walk.f(t_q, x_i, sig, params)

    k_bar = _tree(lambda xe, ke: jnp.where(active, (w * h / 6.0) * xe + ke, 0.0), acc.x_end, acc.k_extra)
    time_on = _time_on(step.marks)
    if time_on:
        (k, aux), vjp = jax.vjp(stage, t_q, x_i, row_on, p_on)
    else:
        (k, aux), vjp = jax.vjp(lambda xi, row, p: stage(t_q, xi, row, p), x_i, row_on, p_on)
    first = (j == 0) & (i == 0)
    a_bar = _zeros(aux) if step.aux_bar is None else _tree(lambda a: a * first.astype(a.dtype), step.aux_bar)
    bars = vjp((k_bar, a_bar))
    tq_bar, (xi_bar, row_bar, p_bar) = (bars[0], bars[1:]) if time_on else (None, bars)
    t_bar, dt_bar, pending = acc.t, acc.dt, acc.pending
    if time_on:
        # h = dt/n enters t_q = t + (j + c) h, x_i (through the next stage's k, below) and x_{j+1}
        h_bar = ((j.astype(dtype) + c) * tq_bar + _dot(acc.pending, k, step.dt)
                 + jnp.where(active, (w / 6.0) * _dot(acc.x_end, k, step.dt), 0.0))
        dt_bar = dt_bar + h_bar / step.n.astype(dtype)
        t_bar = t_bar + tq_bar
        pending = _tree(lambda g: c * g, xi_bar)
    return _Cotangents(
        x_end=acc.x_end, x_sum=_tree(jnp.add, acc.x_sum, xi_bar), k_extra=_tree(lambda g: (c * h) * g, xi_bar),
        pending=pending, t=t_bar, dt=dt_bar, table=[a.at[i].add(g) for a, g in zip(acc.table, row_bar)],
        params=[a + g for a, g in zip(acc.params, p_bar)])


def _walk_back(walk: _Walk, step: _Step, x_bar_new, states_of):
    """The discrete adjoint of the step's sub-steps (n per scenario, in blocks of ``walk.block``), last
    to first: the accumulated cotangents from x̄(t + dt). ``states_of(b, count)``: the stage states of
    block b (``count`` sub-steps), row 4 jj + i for sub-step jj, stage i."""
    guard = outside_small_loop_kernels if walk.protect else (lambda counter: counter)
    m = jnp.max(step.n)
    n_blocks = (m + walk.block - 1) // walk.block

    def one_block(r, acc):
        b = guard(n_blocks - 1 - r)
        count = jnp.minimum(walk.block, m - b * walk.block)
        states = states_of(b, count)

        def one_substep(s, acc):
            jj = guard(count - 1 - s)
            j = b * walk.block + jj
            stage_states = _rows(states, 4 * jj, 4)
            acc = jax.lax.fori_loop(0, 4, lambda s_i, a: _walk_stage(walk, step, j, 3 - s_i,
                                                                     _row(stage_states, 3 - s_i), a), acc)
            # the sub-step's start: x̄_j = x̄_{j+1} + Σ_i x̄_i (inactive scenarios: x̄_i = 0, the identity)
            return dataclasses.replace(acc, x_end=_tree(jnp.add, acc.x_end, acc.x_sum), x_sum=_zeros(acc.x_sum))

        return jax.lax.fori_loop(0, count, one_substep, acc)

    tab_on, _, _ = _split(step.table4, step.marks.table)
    p_on, _, _ = _split(step.params, step.marks.params)
    time_zero = jnp.zeros_like(step.dt * step.t)
    zero = _zeros(x_bar_new)
    acc0 = _Cotangents(x_end=x_bar_new, x_sum=zero, k_extra=zero, pending=zero, t=time_zero, dt=time_zero,
                       table=_zeros(tab_on), params=_zeros(p_on))
    return jax.lax.fori_loop(0, n_blocks, one_block, acc0)


def _add_scenario(acc, part, hit, size):
    """``acc`` plus one gathered scenario's ``part``, leaf by leaf: in its column (``hit``) where the
    leaf carries the batch, whole where it is shared (its cotangent is the sum over the scenarios)."""
    return _tree(lambda a, g: a + jnp.where(hit, g, 0.0) if carries_batch(a, size) else a + g, acc, part)


def _bwd(f, signals_at, count_of, res: _Residuals, cotangents):
    """The batch's RK4 step walked back from the forward pass's stage states: exact where n = 1, and
    for aux's cotangent everywhere (the first stage is the same at any n), x̄(t + dt) being masked where
    n > 1. Then, one gathered scenario at a time, its sub-steps walked back from x̄(t + dt) and added:
    block b's stage states are recomputed from the step's start (``stepping.substeps``)."""
    _, aux_like = jax.eval_shape(lambda: f(res.t, res.x, _row(res.table4, 0), res.params))
    x_bar_new = _instantiate(cotangents[0], res.x)
    aux_bar = _instantiate(cotangents[1], _zeros(aux_like))
    stiff = res.n > 1
    plain = _Step(res.t, res.dt, jnp.ones_like(res.n), res.table4, res.params, res.marks, aux_bar)
    acc = _walk_back(_Walk(f, None, 1, True), plain, _tree(lambda a: jnp.where(stiff, 0.0, a), x_bar_new),
                     lambda b, count: res.plain_states)

    def substepped(g):
        step = _Step(g(res.t), g(res.dt), g(res.n), g(res.table4), g(res.params), res.marks, None)
        x = g(res.x)

        def states_of(b, count):
            return substeps(f, signals_at, step.t, x, step.dt, step.params, step.n, stop=b * BLOCK + count,
                            keep=True)[1]

        return _walk_back(_Walk(f, signals_at, BLOCK, False), step, g(x_bar_new), states_of)

    size = jnp.shape(res.dt)[-1] if jnp.ndim(res.dt) else None
    acc = each_stiff(stiff, substepped, lambda a, part, hit: _add_scenario(a, part, hit, size), acc)
    return _cotangents_of_inputs(res, acc)


def _cotangents_of_inputs(res: _Residuals, acc: _Cotangents):
    """(t̄, x̄, d̄t, tablē, params̄) from the accumulated cotangents: None for unmarked inputs, and the
    table's four stage rows folded back into its three (the two middle stages share sig(t + dt/2))."""
    marks = res.marks
    _, _, params_cotangent = _split(res.params, marks.params)
    _, _, table_cotangent = _split(res.table4, marks.table)
    tab4_bar = table_cotangent(acc.table)
    fold = (lambda a: a[0], lambda a: a[1] + a[2], lambda a: a[3])
    table_bar = tuple(_tree(lambda a: None if a is None else fn(a), tab4_bar, is_leaf=lambda a: a is None)
                      for fn in fold)
    return (None if marks.t is None else jnp.reshape(acc.t, jnp.shape(res.t)).astype(jnp.result_type(res.t)),
            acc.x_end,
            None if marks.dt is None else jnp.reshape(acc.dt, jnp.shape(res.dt)),
            table_bar, params_cotangent(acc.params))


rk4_step_adjoint.defvjp(_fwd, _bwd, symbolic_zeros=True)
